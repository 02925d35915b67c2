"""Staging and atomic commit of episodes and products.

Everything is first written under ``.staging/<name>.<host>.<pid>.<token>/`` and
then moved into place with one ``os.rename``; see ``layout`` for why.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from sofdata.errors import StoreError
from sofdata.store import index as store_index
from sofdata.store import layout
from sofdata.store.frame_codec import (
    RAW,
    SOURCE,
    FrameCodec,
    ImageCodec,
    ShardWriter,
    chunk_path,
    decode_image,
    encode_image,
    image_format,
    make_dirs,
    parse_frame_codec,
    source_bytes,
    write_file,
)
from sofdata.store.integrity import RECORD_VERSION, chunk_record

log = logging.getLogger(__name__)

_HOST = socket.gethostname().replace(".", "_")
STALE_FOREIGN_S = 24 * 3600


# The run that owns the staging folders this task creates (``staging_owner``): a Dask run sets it around
# each task, so that what a killed worker left is reclaimed by the owner's retry or the run's end, or by
# the next run once the owning run is gone -- never by whether the worker's pid still answers.
_OWNER: ContextVar[str | None] = ContextVar("sofdata_staging_owner", default=None)
RUNS = ".writers"  # where a run registers ``run.<host>.<pid>.<run id>`` for its lifetime (see writers.py)


def _staging_name(name: str) -> str:
    owner = _OWNER.get()
    token = uuid.uuid4().hex[:8]
    return f"{name}.{_HOST}.{os.getpid()}.{f'{owner}-{token}' if owner else token}"


@contextmanager
def staging_owner(run: str, task: str = "") -> Iterator[None]:
    """Staging folders created inside the block belong to ``run`` (and its ``task``): ``reclaim_staging``
    removes them by owner. ``run`` and ``task`` are short ids without dots or dashes."""
    reset = _OWNER.set(f"{run}_{task}" if task else run)
    try:
        yield
    finally:
        _OWNER.reset(reset)


def _owner_of(entry_name: str) -> str | None:
    parts = entry_name.rsplit(".", 3)
    if len(parts) == 4 and "-" in parts[3]:
        return parts[3].split("-", 1)[0]
    return None


def reclaim_staging(root: Path, run: str, task: str | None = None) -> list[str]:
    """Remove the staging (and trash) folders owned by ``run`` -- only by its ``task`` when given: what an
    earlier attempt of that task left (its worker died), or, at the end of a run, everything its tasks left."""
    removed = []
    for base in (root / layout.STAGING, root / layout.TRASH):
        for entry in list(base.iterdir()) if base.is_dir() else []:
            owner = _owner_of(entry.name)
            if owner is None or owner.split("_", 1)[0] != run or (task is not None and owner != f"{run}_{task}"):
                continue
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry.name)
    if removed:
        log.info("reclaimed %d staging folder(s) of run %s in %s", len(removed), run, root)
    return removed


def live_runs(root: Path) -> set[str]:
    """Ids of the runs registered in ``.writers`` whose coordinator is alive."""
    from sofdata.store.writers import _alive

    out = set()
    wdir = root / RUNS
    for f in wdir.iterdir() if wdir.is_dir() else []:
        parts = f.name.split(".")
        if len(parts) == 4 and parts[0] == "run" and parts[2].isdigit() and _alive(parts[1], int(parts[2]), f):
            out.add(parts[3])
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_staging(root: Path) -> list[str]:
    """Remove staging folders whose writer is gone; returns the names removed.

    A folder owned by a run (``staging_owner``: the tasks of a Dask run) is stale when that run is no
    longer registered as live; any other folder from this host when its pid is dead, one from another
    host when it is older than a day.
    """
    removed = []
    runs: set[str] | None = None
    for base in (root / layout.STAGING, root / layout.TRASH):
        if not base.is_dir():
            continue
        for entry in base.iterdir():
            parts = entry.name.rsplit(".", 3)
            stale = True
            owner = _owner_of(entry.name)
            if owner is not None:  # owned by a run: stale once that run is over, whoever wrote it
                runs = live_runs(root) if runs is None else runs
                stale = owner.split("_", 1)[0] not in runs
            elif len(parts) == 4 and parts[2].isdigit():
                host, pid = parts[1], int(parts[2])
                if host == _HOST:
                    stale = not _pid_alive(pid)
                else:
                    stale = time.time() - entry.stat().st_mtime > STALE_FOREIGN_S
            if stale:
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry.name)
    if removed:
        log.info("removed %d stale staging folder(s) in %s", len(removed), root)
    return removed


def write_json_atomic(path: Path, payload: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:6]}.tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


def _move_into_place(staging: Path, final: Path, root: Path, overwrite: bool) -> bool:
    """Rename ``staging`` to ``final``; returns False if ``final`` exists and not overwrite."""
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():
        if not overwrite:
            shutil.rmtree(staging, ignore_errors=True)
            return False
        trash = root / layout.TRASH / _staging_name(final.name)
        trash.parent.mkdir(parents=True, exist_ok=True)
        os.rename(final, trash)
        os.rename(staging, final)
        shutil.rmtree(trash, ignore_errors=True)
        return True
    try:
        os.rename(staging, final)
    except OSError as err:
        if final.exists():  # another writer committed the same item first
            shutil.rmtree(staging, ignore_errors=True)
            return False
        raise StoreError(f"cannot commit {final}: {err}") from err
    return True


class _ArrayBuffer:
    """Appends rows to one zarr array in whole chunks (fewer rewrites of the last chunk)."""

    def __init__(self, group: zarr.Group, name: str, chunk_t: int, codec: Any) -> None:
        self.group, self.name, self.chunk_t, self.codec = group, name, chunk_t, codec
        self.array: zarr.Array | None = None
        self.pending: list[np.ndarray] = []
        self.pending_rows = 0
        self.rows = 0

    def append(self, rows: np.ndarray) -> None:
        if self.array is None:
            self.array = self.group.create_array(
                self.name,
                shape=(0, *rows.shape[1:]),
                dtype=rows.dtype,
                chunks=(self.chunk_t, *rows.shape[1:]),
                compressors=layout.checksummed(self.codec),
            )
        elif rows.shape[1:] != self.array.shape[1:]:
            raise StoreError(
                f"array {self.name!r}: row shape changed from {self.array.shape[1:]} to {rows.shape[1:]}"
            )
        self.pending.append(np.asarray(rows, dtype=self.array.dtype))
        self.pending_rows += len(rows)
        self.rows += len(rows)
        if self.pending_rows >= self.chunk_t:
            self.flush()

    def flush(self) -> None:
        if self.pending and self.array is not None:
            self.array.append(np.concatenate(self.pending), axis=0)
            self.pending, self.pending_rows = [], 0


def _group_doc(attributes: dict[str, Any]) -> bytes:
    """A zarr v3 group's zarr.json with ``attributes``: the document zarr writes (``GroupMetadata.to_buffer_dict``:
    attributes, zarr_format, node_type), as compact JSON. Made here, not by zarr: zarr's own path deep-copies
    the attributes through ``dataclasses.asdict`` first (1.6 ms a document, two per episode commit,
    profiled); compact, not with zarr's ``json_indent``: the indented form goes through json's pure-Python
    encoder (100 us for an RLDS episode's 2 kB document, 18 us compact). Any JSON reader, zarr's included,
    reads the same document; ``test_group_doc_is_zarrs`` holds it equal to zarr's once parsed."""
    return json.dumps({"attributes": attributes, "zarr_format": 3, "node_type": "group"},
                      separators=(",", ":"), allow_nan=True).encode()


class _StagedGroup:
    """A zarr group under .staging that is moved into place by ``_commit``.

    ``direct``: the group's zarr.json (at creation and with the attributes at commit) and the arrays of
    ``_write_whole`` are written as files, the bytes zarr would write, without zarr's asynchronous
    store calls (a few ms per episode, as much as the flow chunks of a short 128 px episode); the group
    is opened through zarr only when something needs it.
    """

    direct = False

    def __init__(self, root: Path, name: str) -> None:
        self.root = Path(root)  # the store's root folder
        self.path = self.root / layout.STAGING / _staging_name(name)
        self._group: zarr.Group | None = None
        # the chunk record's entries of the arrays written here as files (``_note_array``); None once zarr
        # has written into the group (then ``chunk_record`` reads the staged tree back at commit)
        self._written: dict[str, dict[str, Any]] | None = {}
        if self.direct:  # the group's zarr.json is written at commit (or when zarr opens the group)
            try:
                os.mkdir(self.path)
            except FileNotFoundError:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                os.mkdir(self.path)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._group = zarr.open_group(str(self.path), mode="w")
            self._written = None
        self._buffers: dict[str, _ArrayBuffer] = {}
        self._rows: dict[str, int] = {}  # rows of the arrays ``_write_whole`` wrote as files
        self._groups: set[str] = set()  # the sub-groups whose zarr.json is there (``_parent_groups``)
        self._done = False

    @property
    def group(self) -> zarr.Group:
        if self._group is None:
            if not (self.path / "zarr.json").exists():
                write_file(self.path / "zarr.json", _group_doc({}))
            self._group = zarr.open_group(str(self.path), mode="r+")
            self._written = None  # zarr may write any array of the group: the record is read back at commit
        return self._group

    def _note_array(self, name: str, shape: tuple[int, ...], chunks: tuple[int, ...],
                    written: set[int] | None = None) -> None:
        """Enter an array written here, chunked along axis 0 only, in the chunk record: ``num_chunks``
        chunks in its grid, those of ``written`` stored (None: all of them), the others absent. Its keys
        are ``c/<i>/0/..``, as ``integrity.chunk_record`` spells them."""
        if self._written is None:
            return
        grid = [math.ceil(s / c) if c else 0 for s, c in zip(shape, chunks, strict=True)]  # as ArrayMeta.grid
        self._written[name] = {"ndim": len(shape), "num_chunks": math.prod(grid), "written": written}

    def _chunk_record(self) -> dict[str, Any]:
        """``integrity.chunk_record`` of the staged group, made from what this writer wrote without reading
        the tree back (it re-read every zarr.json and stat'ed every chunk: ~2 ms of a tiny episode's commit)
        where every array was written as files here (each array entered by the call that wrote its chunk
        files, from the chunk indices it wrote); read back from the files where zarr wrote any.
        tests/store/test_chunk_record.py holds the two equal."""
        if self._written is None:
            return chunk_record(self.path)
        arrays = {}
        for name in sorted(self._written, key=lambda n: n.split("/")):  # os.walk's sorted depth-first order
            entry = self._written[name]
            ndim, n, written = entry["ndim"], entry["num_chunks"], entry["written"]
            tail = (0,) * (ndim - 1)
            absent = [] if written is None else \
                [layout.chunk_key((i, *tail)) for i in range(n) if i not in written]
            arrays[name] = {"chunks": n, "absent": absent}
        return {"version": RECORD_VERSION, "arrays": arrays}

    def _buffer(self, name: str, chunk_t: int, codec: Any) -> _ArrayBuffer:
        if name not in self._buffers:
            self._buffers[name] = _ArrayBuffer(self.group, name, chunk_t, codec)
        return self._buffers[name]

    def _parent_groups(self, name: str) -> None:
        """The zarr.json of each group between this group and the array ``name`` (``states`` of ``states/joint``),
        as ``create_array`` writes them: zarr 3 has no implicit groups, so without it plain zarr does not see
        ``states`` as a group (made once per group and writer)."""
        parts = name.split("/")[:-1]
        for i in range(1, len(parts) + 1):
            rel = "/".join(parts[:i])
            if rel in self._groups:
                continue
            doc = self.path.joinpath(*parts[:i], "zarr.json")
            # a group only this writer wrote into has no document it did not write itself (zarr's writes may)
            if self._written is None and doc.exists():
                self._groups.add(rel)
                continue
            write_file(doc, _group_doc({}))
            self._groups.add(rel)

    def _write_whole(self, name: str, data: np.ndarray, chunk_t: int) -> None:
        data = np.ascontiguousarray(data)
        chunks = (max(1, min(chunk_t, len(data))), *data.shape[1:]) if data.ndim else ()
        if data.ndim and data.size and data.dtype.kind in "iuf" and data.dtype.byteorder in "=<|":
            metadata, doc = _array_metadata(data.shape, data.dtype.str, chunks[0], "numeric")
            array_dir = self.path / name
            make_dirs(array_dir, self.path, fresh="/" in name)  # top down, once each (states/<key>: states first)
            self._parent_groups(name)
            write_file(array_dir / "zarr.json", doc)
            if _DirectChunks(array_dir, metadata).write(0, data):
                self._note_array(name, data.shape, chunks)
                self._rows[name] = len(data)
                return
            shutil.rmtree(array_dir)
        arr = self.group.create_array(
            name, shape=data.shape, dtype=data.dtype, chunks=chunks or None,
            compressors=layout.checksummed(layout.NUMERIC_CODEC),
        )
        arr[...] = data

    def abort(self) -> None:
        if not self._done:
            shutil.rmtree(self.path, ignore_errors=True)
            self._done = True

    def _index_record(self) -> dict[str, Any]:
        """What the episode index's intent record names (``index.note``): what, episode, kind, version."""
        raise NotImplementedError

    def _commit(self, final: Path, attrs: dict[str, Any], overwrite: bool) -> bool:
        for buf in self._buffers.values():
            buf.flush()
        # which chunks were written, so that a reader can tell a lost chunk from a fill-value one
        attrs = {**attrs, layout.INTEGRITY_KEY: self._chunk_record()}
        if self.direct:
            write_file(self.path / "zarr.json", _group_doc({layout.META_KEY: attrs}))
        else:
            self.group.attrs[layout.META_KEY] = attrs
        self._done = True
        # the episode index learns of the commit before the rename (store/index.py): behind, never wrong
        record = None
        if store_index.enabled():
            record = {**self._index_record(), "stamp": store_index._file_stamp(self.path / "zarr.json"),
                      "value": attrs,  # made JSON (as readers of the record see it) by note
                      "busy": str(self.path.relative_to(self.root))}
        if record is None or record["what"] != "episode":  # episodes: the listing's scandir sees them anyway
            store_index.note(self.root, record)
        elif record is not None:
            store_index.prepare(record)
        moved = _move_into_place(self.path, final, self.root, overwrite)
        if record is not None:
            store_index.committed(self.root, record)
        return moved

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or not self._done:
            self.abort()


class ImageFrameWriter:
    """Writes an episode's frames as JPEG/PNG chunks (see ``frame_codec``): packed into shard files
    (``frame_layout`` "packed", the default) or one file per frame ("files", schema 2's layout).

    The mode is decided by the first chunk: ``raw`` (or ``source`` with neither source bytes
    nor a lossy fallback) leaves the frames to the Blosc array (``append`` returns False);
    otherwise every frame becomes one image chunk: the source's bytes where ``source`` and
    they are there, else encoded with the requested codec (``source``: PNG, lossless).
    """

    def __init__(self, array_dir: Path, codec: FrameCodec, lossy_fallback: str | None,
                 frame_layout: str | None = None) -> None:
        self.dir, self.codec = array_dir, codec
        self.layout = frame_layout or layout.frame_layout_default()
        self._shards = ShardWriter(array_dir, layout.FRAME_SHARD_MAX) if self.layout == layout.PACKED else None
        self.fallback = parse_frame_codec(lossy_fallback) if lossy_fallback else None
        self.mode: str | None = None  # "raw" or "image" once decided
        self.encode_with = codec
        self.rows = 0
        self.formats: dict[str, int] = {}
        self.applied = str(codec)
        self.shard_t: int | None = None  # frames per shard once finished (packed)
        self.chunks_written: int | None = None  # set by finish

    def _decide(self, frames: np.ndarray, encoded: list[bytes] | None) -> None:
        if self.codec.is_image:
            self.mode = "image"
        elif self.codec.name == SOURCE and encoded is not None and _same_as_decoded(
                encoded[0], frames[0], store_decoded=getattr(frames, "store_decoded", False)):
            self.mode, self.encode_with = "image", FrameCodec("png")
        elif self.codec.name == SOURCE and self.fallback is not None:
            self.mode, self.encode_with, self.applied = "image", self.fallback, str(self.fallback)
        else:
            self.mode, self.applied = "raw", RAW

    def append(self, frames: np.ndarray) -> bool:
        """Write ``frames`` as image files; False when this episode's frames go to the raw array."""
        encoded = source_bytes(frames) if self.codec.name == SOURCE else None
        if self.mode is None:
            self._decide(frames, encoded)
        if self.mode == "raw":
            return False
        keep = self.mode == "image" and self.applied == SOURCE
        for i in range(len(frames)):
            data = encoded[i] if keep and encoded is not None else None
            fmt = image_format(data) if data is not None else None
            if fmt is None:
                data = encode_image(np.asarray(frames[i]), self.encode_with)
                fmt = self.encode_with.name
            if self._shards is not None:
                self._shards.add(data)
            else:
                path = chunk_path(self.dir, self.rows)
                make_dirs(path.parent, self.dir)
                write_file(path, data)
            self.formats[fmt] = self.formats.get(fmt, 0) + 1
            self.rows += 1
        return True

    def finish(self, shape: tuple[int, int, int]) -> dict[str, Any]:
        """Write the array's zarr.json over the chunk files; returns the episode metadata entries."""
        if self.mode != "image":
            return {"frame_codec": RAW}
        t, h, w = shape
        main = max(self.formats, key=self.formats.get) if self.formats else "png"
        shard_t = self._shards.finish() if self._shards is not None else None
        self.shard_t = shard_t
        # chunks written, from chunk 0 on: the shards closed (packed), the frame files (one file per frame)
        self.chunks_written = self._shards.shards if self._shards is not None else self.rows
        doc = _image_array_doc((t, h, w), main, self.encode_with.quality, self.applied,
                               tuple(sorted(self.formats.items())), shard_t)
        write_file(self.dir / "zarr.json", doc)
        return {"frame_codec": self.applied, "frame_formats": dict(self.formats), "frame_layout": self.layout}

    def abort(self) -> None:
        if self._shards is not None:
            self._shards.abort()


@functools.lru_cache(maxsize=64)
def _image_array_doc(shape: tuple[int, int, int], main: str, quality: int | None, applied: str,
                     formats: tuple[tuple[str, int], ...], shard_t: int | None = None) -> bytes:
    """The zarr.json of image-coded frames as ``zarr.create_array`` writes it (made in memory once per shape:
    creating it in the store through zarr's event loop cost about 13 ms per episode on a loaded machine).

    ``shard_t``: packed frames, shards of that many frames (zarr's ``sharding_indexed`` codec with inner
    chunks (1,H,W,3) coded ``sofdata.image`` then ``crc32c``, index bytes + crc32c at the end); None: one
    chunk file per frame, no checksum (schema 2's layout)."""
    from zarr.core.buffer import default_buffer_prototype

    t, h, w = shape
    packed = {"shards": (shard_t, h, w, 3), "compressors": [layout.CHECKSUM_CODEC]} if shard_t else \
        {"compressors": None}
    array = zarr.create_array(store=zarr.storage.MemoryStore(), shape=(t, h, w, 3), dtype=np.uint8,
                              chunks=(1, h, w, 3), serializer=ImageCodec(format=main, quality=quality),
                              fill_value=0, **packed,
                              attributes={layout.META_KEY: {"frame_codec": applied, "formats": dict(formats),
                                                            "frame_layout": layout.PACKED if shard_t else
                                                            layout.FILES}})
    return array.metadata.to_buffer_dict(default_buffer_prototype())["zarr.json"].to_bytes()


def _same_as_decoded(data: bytes, frame: np.ndarray, *, store_decoded: bool = False) -> bool:
    """Do the source bytes decode, as the store decodes them, to exactly the frame the reader produced?

    Checked on an episode's first frame: it catches decoders that disagree (EXIF rotation, grey or
    16-bit images), in which case the episode is stored re-encoded instead. ``store_decoded``: the reader
    made ``frame`` with the store's own decode call (``EncodedFrames.store_decoded``), so the two agree by
    construction and the frame is not decoded a second time (0.3-0.45 ms an episode of 256x256 JPEGs).
    """
    if image_format(data) is None:
        return False
    if store_decoded:
        return True
    try:
        return bool(np.array_equal(decode_image(data), frame))
    except StoreError:
        return False


class EpisodeWriter(_StagedGroup):
    """Streams one episode into staging; ``commit`` makes it visible atomically.

    Use as a context manager: leaving the block with an exception (or without
    ``commit``) discards everything written.
    """

    direct = True  # zarr opens the staged group only for raw (Blosc) frames and unusual arrays

    def __init__(self, root: Path, episode_id: str, meta: dict[str, Any], *,
                 frame_codec: str | FrameCodec = SOURCE, lossy_fallback: str | None = None) -> None:
        if not layout.is_valid_id(episode_id):
            raise StoreError(f"invalid episode id {episode_id!r}: use letters, digits, '.', '_', '-'")
        codec = parse_frame_codec(frame_codec)
        super().__init__(root, episode_id)
        self.episode_id = episode_id
        self.meta = dict(meta)
        self._frames: _ArrayBuffer | None = None  # raw frames, made on the first raw chunk
        self._images = ImageFrameWriter(self.path / layout.FRAMES, codec, lossy_fallback)
        self._timestamps: list[np.ndarray] = []
        self._shape: tuple[int, int] | None = None

    @property
    def num_frames(self) -> int:
        return (self._frames.rows if self._frames is not None else 0) + self._images.rows

    def _index_record(self) -> dict[str, Any]:
        return {"what": "episode", "episode": self.episode_id}

    def abort(self) -> None:
        self._images.abort()  # an open shard file is closed before its staging folder goes
        super().abort()

    @property
    def timestamps(self) -> np.ndarray:
        return np.concatenate(self._timestamps) if self._timestamps else np.zeros(0)

    def append_frames(self, frames: np.ndarray, timestamps: np.ndarray) -> None:
        """Add (t,H,W,3) uint8 RGB frames and their (t,) timestamps in seconds."""
        frames = np.asanyarray(frames)  # keeps EncodedFrames (the source bytes)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise StoreError(
                f"episode {self.episode_id}: frames must be (t,H,W,3) uint8 RGB, "
                f"got {frames.shape} {frames.dtype}"
            )
        timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if len(timestamps) != len(frames):
            raise StoreError(
                f"episode {self.episode_id}: {len(frames)} frames but {len(timestamps)} timestamps"
            )
        if len(frames):
            if not self._images.append(frames):
                if self._frames is None:
                    self._frames = self._buffer(layout.FRAMES, layout.FRAME_CHUNK_T, layout.IMAGE_CODEC)
                self._frames.append(np.asarray(frames))
            self._timestamps.append(timestamps)
            self._shape = frames.shape[1:3]

    def _rows_of(self, name: str) -> int | None:
        """Rows of a staged array (None when it was not written), from its zarr.json."""
        if name in self._rows:
            return self._rows[name]
        if self._written is not None and name not in self._written:
            return None  # every array of the group was written here as files, and this one was not
        try:
            doc = json.loads((self.path / name / "zarr.json").read_bytes())
        except FileNotFoundError:
            return None
        return int(doc["shape"][0])

    def set_actions(self, actions: np.ndarray, *, heldout: bool = False) -> None:
        """(T,A) float32 actions aligned to frames; ``heldout`` keeps them out of training."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim == 1:
            actions = actions[:, None]
        name = layout.HELDOUT_ACTIONS if heldout else layout.ACTIONS
        self._write_whole(name, actions, 256)
        self.meta["action_dim"] = int(actions.shape[1])
        self.meta["has_actions"] = not heldout
        self.meta["has_heldout_actions"] = heldout

    def set_state(self, key: str, values: np.ndarray) -> None:
        if not layout.is_valid_id(key):
            raise StoreError(f"invalid state key {key!r}")
        values = np.asarray(values, dtype=np.float32)
        if values.ndim == 1:
            values = values[:, None]
        self._write_whole(f"{layout.STATES}/{key}", values, 256)
        self.meta.setdefault("state_keys", []).append(key)

    def commit(self, *, overwrite: bool = False) -> bool:
        """Validate lengths, write metadata and move the episode into place.

        Returns False (and discards the staging copy) when an episode with this
        id already exists and ``overwrite`` is not set.
        """
        t = self.num_frames
        if t == 0:
            self.abort()
            raise StoreError(f"episode {self.episode_id}: no frames")
        timestamps = self.timestamps
        for name in (layout.ACTIONS, layout.HELDOUT_ACTIONS):
            n = self._rows_of(name)
            if n is not None and n not in (t, t - 1):
                self.abort()
                raise StoreError(f"episode {self.episode_id}: {t} frames but {n} {name} rows")
        self._write_whole(layout.TIMESTAMPS, timestamps, 4096)
        h, w = self._shape  # type: ignore[misc]
        frame_meta = self._images.finish((t, int(h), int(w)))
        if self._images.mode == "image":
            shard_t = self._images.shard_t or 1
            self._note_array(layout.FRAMES, (t, int(h), int(w), 3), (shard_t, int(h), int(w), 3),
                             None if self._images.chunks_written is None else set(range(self._images.chunks_written)))
        if frame_meta.get("frame_codec", RAW) != RAW:
            require_schema(self.root, layout.SCHEMA_VERSION if frame_meta.get("frame_layout") == layout.PACKED
                           else layout.FILES_SCHEMA_VERSION)
        meta = {
            "language": "",
            "fps": None,
            "has_actions": False,
            "has_heldout_actions": False,
            "state_keys": [],
            "transform": "none",
            "camera": "",
            "task": "",
            "extra": {},
            **self.meta,
            **frame_meta,
            "id": self.episode_id,
            "num_frames": t,
            "height": int(h),
            "width": int(w),
            "committed_at": time.time(),
        }
        if meta["fps"] is None and t > 1:
            span = float(timestamps[-1] - timestamps[0])
            meta["fps"] = (t - 1) / span if span > 0 else None
        final = layout.episode_dir(self.root, self.episode_id)
        return self._commit(final, meta, overwrite)


@functools.lru_cache(maxsize=64)
def _array_metadata(shape: tuple[int, ...], dtype: str, chunk_t: int, compressor: str,
                    fixed_scale: int | None = None) -> tuple[Any, bytes]:
    """(metadata, zarr.json bytes) of a chunked array as ``zarr.create_array`` makes it (built once per
    shape in memory: creating it in the store through zarr cost about 1.5 ms per episode).

    ``fixed_scale``: the metadata of the float32 array stored as int16 through FixedScaleOffset
    (only its zarr.json is used: the chunks are written by the int16 array's codecs, see ``create``).
    """
    from zarr.codecs.numcodecs import FixedScaleOffset
    from zarr.core.buffer import default_buffer_prototype

    codec = {"flow": layout.FLOW_CODEC, "flow_fixed": layout.FLOW_FIXED_CODEC, "numeric": layout.NUMERIC_CODEC}
    extra: dict[str, Any] = {}
    if fixed_scale is not None:
        dtype = "float32"
        extra["filters"] = [FixedScaleOffset(offset=0, scale=fixed_scale, dtype="<f4", astype="<i2")]
    array = zarr.create_array(
        store=zarr.storage.MemoryStore(), shape=shape, dtype=dtype, chunks=(chunk_t, *shape[1:]),
        compressors=layout.checksummed(codec[compressor]), fill_value=0, **extra)
    return array.metadata, array.metadata.to_buffer_dict(default_buffer_prototype())["zarr.json"].to_bytes()


_PLANS: dict[int, tuple[Any, tuple]] = {}  # id(metadata) -> (metadata, _DirectChunks._plan(metadata))


class _DirectChunks:
    """Writes whole chunks of a zarr v3 array (regular grid, chunked along the first axis only, bytes
    serializer then bytes-to-bytes codecs) into its folder, each encoded by the array's own codec objects
    in this thread: the same files zarr writes, byte for byte, without its asynchronous pipeline (an event
    loop thread and a thread hop per codec and per file: about 1.5 ms of a 2 ms write of 4 flow chunks).

    Each chunk's crc32c (the pipeline's last codec) is computed over the encoded bytes that, with it
    appended, are the one buffer handed to the file's ``write`` call: the checksum stored is of the bytes
    on disk. ``written`` holds the chunks written, for the commit's chunk record (``_note_array``).
    """

    def __init__(self, array_dir: Path, metadata: Any) -> None:
        self.dir, self.metadata = array_dir, metadata
        plan = _PLANS.get(id(metadata))
        if plan is None or plan[0] is not metadata:
            if len(_PLANS) > 256:
                _PLANS.clear()
            plan = _PLANS[id(metadata)] = (metadata, self._plan(metadata))
        self.supported, self.codecs, self.chunk_t, self.shape, self.dtype, self.spec, self.tail = plan[1]
        self.written: set[int] = set()  # indices (along axis 0) of the chunks written

    @staticmethod
    def _plan(metadata: Any) -> tuple:
        """What writing chunks of an array of ``metadata`` needs (made once per metadata object: the
        objects of ``_array_metadata`` are shared by every array of that shape)."""
        from zarr.abc.codec import BytesBytesCodec
        from zarr.codecs import BytesCodec
        from zarr.core.array_spec import ArrayConfig
        from zarr.core.buffer import default_buffer_prototype

        codecs = tuple(metadata.codecs)
        chunks = tuple(metadata.chunk_grid.chunk_shape)
        supported = (bool(codecs) and isinstance(codecs[0], BytesCodec)
                     and all(isinstance(c, BytesBytesCodec) for c in codecs[1:])
                     and chunks[1:] == tuple(metadata.shape[1:]))
        spec = metadata.get_chunk_spec((0,) * len(chunks), ArrayConfig(order="C", write_empty_chunks=True),
                                       default_buffer_prototype())
        return (supported, codecs, chunks[0], tuple(metadata.shape), metadata.dtype.to_native_dtype(), spec,
                (0,) * (len(chunks) - 1))

    def write(self, start: int, rows: np.ndarray) -> bool:
        """Rows ``start:start+len(rows)`` when they are whole chunks (or end the array); False otherwise."""
        stop = start + len(rows)
        if (not self.supported or start % self.chunk_t or stop > self.shape[0]
                or (stop % self.chunk_t and stop != self.shape[0]) or rows.shape[1:] != self.shape[1:]):
            return False
        rows = np.ascontiguousarray(rows, dtype=self.dtype)
        nd = self.spec.prototype.nd_buffer
        for lo in range(0, len(rows), self.chunk_t):
            block = rows[lo: lo + self.chunk_t]
            if len(block) < self.chunk_t:  # the array's last chunk: stored whole, padded with the fill value
                full = np.full((self.chunk_t, *block.shape[1:]), self.spec.fill_value, self.dtype)
                full[: len(block)] = block
                block = full
            data = self.codecs[0]._encode_sync(nd.from_ndarray_like(block), self.spec)
            for codec in self.codecs[1:]:
                data = codec._encode_sync(data, self.spec)
            path = self.dir / self.metadata.encode_chunk_key(((start + lo) // self.chunk_t, *self.tail))
            make_dirs(path.parent, self.dir, fresh=not self.written)
            write_file(path, data.to_bytes())
            self.written.add((start + lo) // self.chunk_t)
        return True


class ProductWriter(_StagedGroup):
    """Writes one product (a flow or skill version, frame proxies) of one episode, committed atomically."""

    direct = True

    def __init__(self, root: Path, episode_id: str, kind: str, version: str) -> None:
        if kind not in layout.PRODUCT_KINDS:
            raise StoreError(f"unknown product kind {kind!r}; expected one of {layout.PRODUCT_KINDS}")
        if not layout.is_valid_id(version):
            raise StoreError(f"invalid {kind} version name {version!r}")
        super().__init__(root, f"{episode_id}.{kind}.{version}")
        self.episode_id, self.kind, self.version = episode_id, kind, version
        self._created: dict[str, zarr.Array] = {}
        self._direct: dict[str, _DirectChunks] = {}
        self._final_meta: dict[str, bytes] = {}

    def append(self, name: str, rows: np.ndarray, chunk_t: int = layout.FLOW_CHUNK_T, codec: Any = None) -> None:
        """Append rows of unknown total count (resizes the array as it grows); ``codec``: NUMERIC_CODEC."""
        self._buffer(name, chunk_t, codec or layout.NUMERIC_CODEC).append(rows)

    def create(self, name: str, shape: tuple[int, ...], dtype: str, chunk_t: int = layout.FLOW_CHUNK_T,
               fixed_scale: int | None = None) -> None:
        """Preallocate an array whose row count is known: rows are then written in place, no resizing.

        ``fixed_scale``: a float32 array stored as int16 fixed point (x = stored / fixed_scale): the caller
        writes the int16 values, round(x * fixed_scale) clipped to the int16 range, and readers get float32
        back through numcodecs' FixedScaleOffset filter. The chunks are written by an int16 array of the
        same chunk encoding (bytes, then ``FLOW_FIXED_CODEC``: what the filter's own output would go
        through) and the float32 metadata, made by zarr, replaces its zarr.json at commit: zarr's filter
        path cost 2-3x the CPU of the rounding done by the caller in one vectorised pass.
        """
        # Every chunk is stored, even all-zero ones: zarr's "is this chunk empty?" test compares
        # each chunk byte by byte before writing (2% of a DIS flow run) and flow is rarely all zero;
        # the direct writes below store every chunk too.
        compressor = "flow"
        if fixed_scale is not None:
            dtype, compressor = "int16", "flow_fixed"
            self._final_meta[name] = _array_metadata(tuple(shape), "float32", chunk_t, compressor, fixed_scale)[1]
        metadata, doc = _array_metadata(tuple(shape), dtype, chunk_t, compressor)
        array_dir = self.path / name
        array_dir.mkdir(parents=True, exist_ok=True)
        self._parent_groups(name)
        write_file(array_dir / "zarr.json", doc)
        self._direct[name] = _DirectChunks(array_dir, metadata)

    def _zarr_array(self, name: str) -> zarr.Array:
        """The array opened through zarr (writes that are not whole chunks), storing every chunk."""
        if name not in self._created:
            self._written = None  # zarr writes chunks of it: the record is read back from the files
            self._created[name] = zarr.open_array(str(self.path / name), mode="r+",
                                                  config={"write_empty_chunks": True})
        return self._created[name]

    def write_rows(self, name: str, start: int, rows: np.ndarray) -> None:
        direct = self._direct.get(name)
        if direct is not None and direct.write(start, rows):
            return
        array = self._zarr_array(name) if direct is not None else self.group[name]
        array[start : start + len(rows)] = rows

    def write(self, name: str, data: np.ndarray) -> None:
        self._write_whole(name, data, 4096)

    def _index_record(self) -> dict[str, Any]:
        return {"what": "product", "episode": self.episode_id, "kind": self.kind, "version": self.version}

    def commit(self, lineage: dict[str, Any], *, overwrite: bool = False) -> bool:
        ep_dir = layout.episode_dir(self.root, self.episode_id)
        if not ep_dir.is_dir():
            self.abort()
            raise StoreError(f"episode {self.episode_id} is not in {self.root}")
        kind_dir = ep_dir / self.kind
        if not layout.is_group(kind_dir):
            zarr.open_group(str(kind_dir), mode="a")
        for name, meta in self._final_meta.items():  # fixed-point arrays: their float32 metadata
            write_file(self.path / name / "zarr.json", meta)
        for name, direct in self._direct.items():
            self._note_array(name, direct.shape, (direct.chunk_t, *direct.shape[1:]),
                             direct.written)
        final = layout.product_dir(self.root, self.episode_id, self.kind, self.version)
        return self._commit(final, {**lineage, "committed_at": time.time()}, overwrite)


# root -> ((inode, mtime_ns, size) of its zarr.json, the schema_version read from it): a commit asks once per
# episode; the document is read again only when it is another file or was rewritten
_SCHEMA_SEEN: dict[str, tuple[tuple[int, int, int], int]] = {}


def require_schema(root: Path, version: int) -> dict[str, Any] | None:
    """Raise the store's schema_version to ``version`` before writing what older readers would misread;
    returns the new store metadata (None when it was already at least ``version``).

    Episodes written under an older version stay valid (they lack ``frame_codec``: raw frames).
    """
    doc = Path(root) / layout.GROUP_META
    try:  # the common case, once per episode commit: already there (zarr's open of the root cost ~4 ms)
        st = os.stat(doc)
        stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
        seen = _SCHEMA_SEEN.get(str(root))
        if seen is not None and seen[0] == stamp and seen[1] >= version:  # the same file as last read: one stat
            return None
        current = (json.loads(doc.read_bytes()).get("attributes", {}).get(layout.META_KEY, {})
                   .get("schema_version"))
        if isinstance(current, int):
            if len(_SCHEMA_SEEN) > 64:
                _SCHEMA_SEEN.clear()
            _SCHEMA_SEEN[str(root)] = (stamp, current)
            if current >= version:
                return None
    except (OSError, ValueError, AttributeError):
        pass  # zarr reads it below and says what is wrong
    group = zarr.open_group(str(root), mode="a")
    old = dict(group.attrs.get(layout.META_KEY) or {})
    current = int(old.get("schema_version") or 1)
    if current >= version:
        return None
    meta = {**old, "schema_version": version, "upgraded_from": current}
    group.attrs[layout.META_KEY] = meta
    log.info("%s: store schema_version %d -> %d", root, current, version)
    return meta
