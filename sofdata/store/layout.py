"""The on-disk layout of a sofdata store: the one place that knows Zarr paths and codecs.

A store is a Zarr v3 hierarchy in a local directory ``NAME.zarr``::

    NAME.zarr/
      zarr.json                         root group; attrs["sofdata"] = StoreMeta (schema_version, ...)
      episodes/
        <episode_id>/                   one group per COMMITTED episode; attrs["sofdata"] = EpisodeMeta
          frames        (T,H,W,3) uint8   RGB, true image orientation. meta frame_codec says how:
                                          raw: Blosc-zstd, 16-frame chunks (the only kind in schema 1);
                                          png | jpeg:Q | source: one-frame chunks, each one JPEG/PNG
                                          file, codec "sofdata.image" (``source``: the source's own
                                          bytes); packed (schema 3, meta frame_layout "packed"): zarr 3
                                          sharding, frames/c/<k>/0/0/0 holds frames k*S.. (S = the whole
                                          episode up to FRAME_SHARD_MAX), each image + crc32c, the
                                          index at the end; older episodes: one file per frame,
                                          frames/c/<t>/0/0/0. See frame_codec.py for reading them with
                                          plain zarr or any image library.
          timestamps    (T,)      float64 seconds from the episode start
          actions       (T,A)     float32 only for action-labeled episodes
          heldout_actions (T,A)   float32 actions withheld from training (evaluation only)
          states/<key>  (T,D)     float32 low-dimensional observations
          flow/<version>/         a committed flow product; attrs["sofdata"] = lineage
            flow        (T',h,w,2) float32 pixels at (h,w), channel 0 = x: stored as int16 round(x*64)
                                  (FixedScaleOffset filter, "fixed16") or, in older versions, as float16
            index       (T',2)     int32   (frame a, frame b) of each flow field
          skills/<version>/       a committed skill product; attrs["sofdata"] = lineage
            codes       (S,n)     int16   FSQ indices
            starts      (S,)      int32   index into the flow sequence where each segment starts
          proxies/<h>x<w>/        optional working-size copy of the frames (`sofdata proxies`)
            frames      (T,h,w,3) uint8   exactly what frames(size=(h, w)) decodes (INTER_AREA), Blosc,
                                  chunks of ``proxy_chunk_t`` frames; read in its place
      products/
        flow/<version>/zarr.json        version record: estimator, parameters, weights hash
        skills/<version>/zarr.json      version record: tokenizer checkpoint hash, flow version
      sources/<key>.json                 one record per fully ingested source file (fast rerun)
      .staging/                          work in progress; never read as data
      .index/catalog-<section>.json      the episode index (index.py): every episode's attrs, product
                                         lineage and source record in one file per section, with the
                                         stamp of the document it came from; .index/pending/: the intent
                                         records of commits not folded in yet. Derived, never the truth:
                                         lost, behind or stale, it is rebuilt from the tree

Crash safety: everything an episode or a product holds is written under
``.staging/<unique>/`` and becomes visible with ONE ``os.rename`` into its final
place. A reader therefore never sees a half-written episode: either the group
is there with all its arrays, or it is not there. Stale staging folders (owner
process dead) are removed by the next writer.

Concurrency: every array belongs to exactly one episode and is written by one
process, and the only sharded arrays (packed frames) are written whole, once,
in staging by their episode's writer, so parallel writers never touch the same
chunk, shard or ``zarr.json`` (zarr 3 loses data when two processes write inner
chunks of one shard or resize one array).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec

SCHEMA_VERSION = 3
"""Bumped on any change a reader of the previous version would misread.

2: frames may be image-coded (episode meta ``frame_codec`` != raw; see ``frame_codec``).
   Version-1 stores open unchanged (their episodes have no ``frame_codec``: raw); the first
   image-coded episode written into one raises its schema_version to 2.
3: image-coded frames may be packed (zarr 3 sharding: episode meta ``frame_layout`` "packed", the
   frames array's zarr.json has the ``sharding_indexed`` codec). Older stores open unchanged (their
   episodes keep one file per frame); the first packed episode written into one raises it to 3.
"""
READABLE_SCHEMA_VERSIONS = (1, 2, 3)
FILES_SCHEMA_VERSION = 2  # what an episode of one file per frame needs

META_KEY = "sofdata"
GROUP_META = "zarr.json"
"""The metadata file of every Zarr v3 group: its presence is what makes a folder a group (a store,
a committed episode or product)."""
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

PROXIES = "proxies"

PRODUCT_KINDS = (FLOW, SKILLS, PROXIES)

# Frames are chunked along time: 16 frames per chunk keeps a chunk at ~0.8 MB
# for 128x128 (15 MB at 480x640) so a random segment read touches few chunks,
# while whole frames stay in one chunk (never split H, W or the channel axis).
FRAME_CHUNK_T = 16
# Image-coded frames are packed (zarr 3 sharding, see frame_codec.py): one shard file holds the whole
# episode up to FRAME_SHARD_MAX frames, longer episodes are cut into shards of that many frames.
FRAME_SHARD_MAX = 1024
FRAME_LAYOUT_ENV = "SOFDATA_FRAME_LAYOUT"  # "packed" (default) or "files" (one file per frame, schema 2)
PACKED, FILES = "packed", "files"


def frame_layout_default() -> str:
    """The layout new image-coded episodes are written in: packed unless SOFDATA_FRAME_LAYOUT=files."""
    import os

    value = os.environ.get(FRAME_LAYOUT_ENV, PACKED).strip().lower() or PACKED
    if value not in (PACKED, FILES):
        raise ValueError(f"{FRAME_LAYOUT_ENV}={value!r}: expected {PACKED!r} or {FILES!r}")
    return value


# Flow fields are read as segments of up to 32 steps for training.
FLOW_CHUNK_T = 8


def proxy_name(hw: tuple[int, int]) -> str:
    """The version name of the frame proxies at (h, w): '32x32'."""
    return f"{int(hw[0])}x{int(hw[1])}"


def proxy_chunk_t(hw: tuple[int, int]) -> int:
    """Frames per chunk of proxies at (h, w): about 192 KB a chunk (a random read decodes one chunk),
    16 to 256 frames, a multiple of 16: 64 at 32x32, 16 from 64x64 up."""
    per = (192 * 1024) // (int(hw[0]) * int(hw[1]) * 3)
    return int(min(256, max(16, per // 16 * 16)))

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
# Fixed-point flow ("fixed16", the default of new flow versions): float32 arrays whose chunks hold
# round(flow * FLOW_FIXED_SCALE) as int16 (numcodecs' FixedScaleOffset filter, decoded back to float32
# by any zarr reader with numcodecs), so the storage error is at most 1/(2*scale) = 0.0078 px within
# +-FLOW_FIXED_LIMIT px. On int16 DIS flow at 128x160 (8-pair chunks, one core) lz4-5 + byte shuffle gave
# 12.4 KB per pair, encode 0.071 / decode 0.029 ms per pair; zstd-1 was smaller (5.4 KB) but 2.2x slower
# to encode and 3.2x slower to decode, and float16 with FLOW_CODEC took 43.7 KB.
FLOW_FIXED_SCALE = 64
FLOW_FIXED_LIMIT = 32767 / FLOW_FIXED_SCALE
FLOW_FIXED_CODEC = BloscCodec(cname="lz4", clevel=5, shuffle=BloscShuffle.shuffle)
# zarr warns on every open of such an array that numcodecs filters are not in the v3 spec: known, documented
# (readers need zarr-python >= 3.1.3 with numcodecs, or any reader of the numcodecs.fixedscaleoffset codec).
warnings.filterwarnings("ignore", message="Numcodecs codecs are not in the Zarr version 3 specification")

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


def group_meta(path: Path) -> Path:
    return Path(path) / GROUP_META


def is_group(path: Path) -> bool:
    """Is ``path`` a Zarr group (the store root, a committed episode, a product)?"""
    return group_meta(path).exists()
# -- integrity -------------------------------------------------------------
# Every array's codec pipeline ends in a crc32c checksum of the stored (compressed) chunk bytes,
# and the metadata written at commit (episode attrs, product lineage) holds INTEGRITY_KEY: per
# array, its chunk count and the keys of the chunks zarr did not write (all fill value). A chunk
# that should be there and is not is damage, not zeros; `sofdata verify` checks both.
CHECKSUM_CODEC = Crc32cCodec()
CHECKSUM_NAME = "crc32c"
IMAGE_CODEC_NAME = "sofdata.image"  # image-coded frames (store/frame_codec.py): whole JPEG/PNG chunks
SHARDING_NAME = "sharding_indexed"  # zarr 3's sharding codec: packed frames (many inner chunks in one file)
CHECKSUM_BYTES = 4  # appended to each stored chunk
INTEGRITY_KEY = "integrity"
CHUNK_PREFIX = "c"  # zarr v3 default chunk key encoding: c/<i>/<j>/...


def checksummed(*compressors: object) -> list[object]:
    """The compressor list of a stored array: its compressors, then the chunk checksum."""
    return [*compressors, CHECKSUM_CODEC]


def chunk_key(index: tuple[int, ...]) -> str:
    """Relative path of a chunk of an array under the default v3 key encoding ("c" for 0-d arrays)."""
    return "/".join((CHUNK_PREFIX, *map(str, index)))
