"""The on-disk layout of a sofdata store: the one place that knows Zarr paths and codecs.

A store is a Zarr v3 hierarchy in a local directory ``NAME.zarr``::

    NAME.zarr/
      zarr.json                         root group; attrs["sofdata"] = StoreMeta (schema_version, ...)
      episodes/
        <episode_id>/                   one group per COMMITTED episode; attrs["sofdata"] = EpisodeMeta
          frames        (T,H,W,3) uint8   RGB, true image orientation. meta frame_codec says how:
                                          raw: Blosc-zstd, 16-frame chunks (the only kind in schema 1);
                                          png | jpeg:Q | source: one-frame chunks, each chunk file
                                          (frames/c/<t>/0/0/0) one JPEG/PNG file, codec "sofdata.image"
                                          (``source``: the source's own bytes). See frame_codec.py for
                                          reading them with plain zarr or any image library.
          timestamps    (T,)      float64 seconds from the episode start
          actions       (T,A)     float32 only for action-labeled episodes
          heldout_actions (T,A)   float32 actions withheld from training (evaluation only)
          states/<key>  (T,D)     float32 low-dimensional observations
          flow/<version>/         a committed flow product; attrs["sofdata"] = lineage
            flow        (T',h,w,2) float16 pixels at (h,w); channel 0 = x
            index       (T',2)     int32   (frame a, frame b) of each flow field
          skills/<version>/       a committed skill product; attrs["sofdata"] = lineage
            codes       (S,n)     int16   FSQ indices
            starts      (S,)      int32   index into the flow sequence where each segment starts
      products/
        flow/<version>/zarr.json        version record: estimator, parameters, weights hash
        skills/<version>/zarr.json      version record: tokenizer checkpoint hash, flow version
      sources/<key>.json                 one record per fully ingested source file (fast rerun)
      .staging/                          work in progress; never read as data

Crash safety: everything an episode or a product holds is written under
``.staging/<unique>/`` and becomes visible with ONE ``os.rename`` into its final
place. A reader therefore never sees a half-written episode: either the group
is there with all its arrays, or it is not there. Stale staging folders (owner
process dead) are removed by the next writer.

Concurrency: every array belongs to exactly one episode and is written by one
process, and no array is sharded, so parallel writers never touch the same
chunk or ``zarr.json`` (zarr 3 loses data when two processes write inner
chunks of one shard or resize one array).
"""

from __future__ import annotations

import re
from pathlib import Path

from zarr.codecs import BloscCodec, BloscShuffle

SCHEMA_VERSION = 2
"""Bumped on any change a reader of the previous version would misread.

2: frames may be image-coded (episode meta ``frame_codec`` != raw; see ``frame_codec``).
   Version-1 stores open unchanged (their episodes have no ``frame_codec``: raw); the first
   image-coded episode written into one raises its schema_version to 2.
"""
READABLE_SCHEMA_VERSIONS = (1, 2)

META_KEY = "sofdata"
EPISODES = "episodes"
PRODUCTS = "products"
SOURCES = "sources"
STAGING = ".staging"
TRASH = ".trash"

FRAMES = "frames"
TIMESTAMPS = "timestamps"
ACTIONS = "actions"
HELDOUT_ACTIONS = "heldout_actions"
STATES = "states"
FLOW = "flow"
FLOW_INDEX = "index"
SKILLS = "skills"
CODES = "codes"
STARTS = "starts"

PRODUCT_KINDS = (FLOW, SKILLS)

# Frames are chunked along time: 16 frames per chunk keeps a chunk at ~0.8 MB
# for 128x128 (15 MB at 480x640) so a random segment read touches few chunks,
# while whole frames stay in one chunk (never split H, W or the channel axis).
FRAME_CHUNK_T = 16
# Flow fields are read as segments of up to 32 steps for training.
FLOW_CHUNK_T = 8

# zstd inside Blosc: fast to decode (the training loader reads at hundreds of
# samples/s) and ~2-4x smaller than raw on rendered scenes. Byte shuffle helps
# the multi-byte dtypes (float16 flow, float32 actions); bitshuffle gains little
# on uint8 images and costs decode time.
IMAGE_CODEC = BloscCodec(cname="zstd", clevel=3, shuffle=BloscShuffle.noshuffle)
NUMERIC_CODEC = BloscCodec(cname="zstd", clevel=3, shuffle=BloscShuffle.shuffle)
# Flow is the bulk of a store, written at estimator speed and read by every
# training step. On float16 DIS flow (8-step chunks) lz4 + bitshuffle beat
# zstd-1 + byteshuffle on all three counts: MetaWorld 64 px: encode 3.2x and
# decode 2.1x faster, 2% smaller; moving texture 128 px: 2.5x / 2.0x, 9% smaller.
FLOW_CODEC = BloscCodec(cname="lz4", clevel=1, shuffle=BloscShuffle.bitshuffle)

_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$")
_UNSAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]+")


def is_valid_id(name: str) -> bool:
    """Episode ids and product names are single path components that cannot escape the store."""
    return bool(_ID_RE.match(name)) and ".." not in name


def sanitize_id(text: str) -> str:
    """Turn free text (a file stem, a task name) into a valid id component."""
    cleaned = _UNSAFE_CHARS.sub("_", text).strip("._-")
    cleaned = re.sub(r"\.{2,}", ".", cleaned)
    return (cleaned or "episode")[:160]


def episode_dir(root: Path, episode_id: str) -> Path:
    return root / EPISODES / episode_id


def product_dir(root: Path, episode_id: str, kind: str, version: str) -> Path:
    return root / EPISODES / episode_id / kind / version


def product_record_dir(root: Path, kind: str, version: str) -> Path:
    return root / PRODUCTS / kind / version
