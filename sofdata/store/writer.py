"""Staging and atomic commit of episodes and products.

Everything is first written under ``.staging/<name>.<host>.<pid>.<token>/`` and
then moved into place with one ``os.rename``; see ``layout`` for why.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import shutil
import socket
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from sofdata.errors import StoreError
from sofdata.store import layout
from sofdata.store.integrity import chunk_record

log = logging.getLogger(__name__)

_HOST = socket.gethostname().replace(".", "_")
STALE_FOREIGN_S = 24 * 3600


def _staging_name(name: str) -> str:
    return f"{name}.{_HOST}.{os.getpid()}.{uuid.uuid4().hex[:8]}"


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

    A folder from this host is stale when its pid is dead; one from another
    host (a cluster worker) when it is older than a day.
    """
    removed = []
    for base in (root / layout.STAGING, root / layout.TRASH):
        if not base.is_dir():
            continue
        for entry in base.iterdir():
            parts = entry.name.rsplit(".", 3)
            stale = True
            if len(parts) == 4 and parts[2].isdigit():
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


class _StagedGroup:
    """A zarr group under .staging that is moved into place by ``_commit``."""

    def __init__(self, root: Path, name: str) -> None:
        self.root = Path(root)  # the store's root folder
        self.path = self.root / layout.STAGING / _staging_name(name)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.group = zarr.open_group(str(self.path), mode="w")
        self._buffers: dict[str, _ArrayBuffer] = {}
        self._done = False

    def _buffer(self, name: str, chunk_t: int, codec: Any) -> _ArrayBuffer:
        if name not in self._buffers:
            self._buffers[name] = _ArrayBuffer(self.group, name, chunk_t, codec)
        return self._buffers[name]

    def _write_whole(self, name: str, data: np.ndarray, chunk_t: int) -> None:
        data = np.ascontiguousarray(data)
        chunks = (max(1, min(chunk_t, len(data))), *data.shape[1:]) if data.ndim else ()
        arr = self.group.create_array(
            name, shape=data.shape, dtype=data.dtype, chunks=chunks or None,
            compressors=layout.checksummed(layout.NUMERIC_CODEC),
        )
        arr[...] = data

    def abort(self) -> None:
        if not self._done:
            shutil.rmtree(self.path, ignore_errors=True)
            self._done = True

    def _commit(self, final: Path, attrs: dict[str, Any], overwrite: bool) -> bool:
        for buf in self._buffers.values():
            buf.flush()
        # which chunks were written, so that a reader can tell a lost chunk from a fill-value one
        attrs = {**attrs, layout.INTEGRITY_KEY: chunk_record(self.path)}
        self.group.attrs[layout.META_KEY] = attrs
        self._done = True
        return _move_into_place(self.path, final, self.root, overwrite)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or not self._done:
            self.abort()


class EpisodeWriter(_StagedGroup):
    """Streams one episode into staging; ``commit`` makes it visible atomically.

    Use as a context manager: leaving the block with an exception (or without
    ``commit``) discards everything written.
    """

    def __init__(self, root: Path, episode_id: str, meta: dict[str, Any]) -> None:
        if not layout.is_valid_id(episode_id):
            raise StoreError(f"invalid episode id {episode_id!r}: use letters, digits, '.', '_', '-'")
        super().__init__(root, episode_id)
        self.episode_id = episode_id
        self.meta = dict(meta)
        self._frames = self._buffer(layout.FRAMES, layout.FRAME_CHUNK_T, layout.IMAGE_CODEC)
        self._timestamps: list[np.ndarray] = []
        self._shape: tuple[int, int] | None = None

    @property
    def num_frames(self) -> int:
        return self._frames.rows

    @property
    def timestamps(self) -> np.ndarray:
        return np.concatenate(self._timestamps) if self._timestamps else np.zeros(0)

    def append_frames(self, frames: np.ndarray, timestamps: np.ndarray) -> None:
        """Add (t,H,W,3) uint8 RGB frames and their (t,) timestamps in seconds."""
        frames = np.asarray(frames)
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
            self._frames.append(frames)
            self._timestamps.append(timestamps)
            self._shape = frames.shape[1:3]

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
            if name in self.group and self.group[name].shape[0] not in (t, t - 1):
                n = self.group[name].shape[0]
                self.abort()
                raise StoreError(f"episode {self.episode_id}: {t} frames but {n} {name} rows")
        self._write_whole(layout.TIMESTAMPS, timestamps, 4096)
        h, w = self._shape  # type: ignore[misc]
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
def _fixed_point_metadata(shape: tuple[int, ...], chunk_t: int, scale: int) -> bytes:
    """zarr.json of a float32 array stored as int16 through FixedScaleOffset, as zarr itself writes it."""
    from zarr.codecs.numcodecs import FixedScaleOffset
    from zarr.core.buffer import default_buffer_prototype

    array = zarr.create_array(
        store=zarr.storage.MemoryStore(), shape=shape, dtype="float32", chunks=(chunk_t, *shape[1:]),
        filters=[FixedScaleOffset(offset=0, scale=scale, dtype="<f4", astype="<i2")],
        compressors=layout.checksummed(layout.FLOW_FIXED_CODEC), fill_value=0)
    return array.metadata.to_buffer_dict(default_buffer_prototype())["zarr.json"].to_bytes()


class ProductWriter(_StagedGroup):
    """Writes one product (a flow or skill version) of one episode, committed atomically."""

    def __init__(self, root: Path, episode_id: str, kind: str, version: str) -> None:
        if kind not in layout.PRODUCT_KINDS:
            raise StoreError(f"unknown product kind {kind!r}; expected one of {layout.PRODUCT_KINDS}")
        if not layout.is_valid_id(version):
            raise StoreError(f"invalid {kind} version name {version!r}")
        super().__init__(root, f"{episode_id}.{kind}.{version}")
        self.episode_id, self.kind, self.version = episode_id, kind, version
        self._created: dict[str, zarr.Array] = {}
        self._final_meta: dict[str, bytes] = {}

    def append(self, name: str, rows: np.ndarray, chunk_t: int = layout.FLOW_CHUNK_T) -> None:
        """Append rows of unknown total count (resizes the array as it grows)."""
        self._buffer(name, chunk_t, layout.NUMERIC_CODEC).append(rows)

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
        # each chunk byte by byte before writing (2% of a DIS flow run) and flow is rarely all zero.
        # That setting lives only on this array object (it is not in the metadata), so it is kept.
        compressor = layout.FLOW_CODEC
        if fixed_scale is not None:
            dtype, compressor = "int16", layout.FLOW_FIXED_CODEC
            self._final_meta[name] = _fixed_point_metadata(tuple(shape), chunk_t, fixed_scale)
        self._created[name] = self.group.create_array(
            name, shape=shape, dtype=dtype, chunks=(chunk_t, *shape[1:]),
            compressors=layout.checksummed(compressor),
            config={"write_empty_chunks": True})

    def write_rows(self, name: str, start: int, rows: np.ndarray) -> None:
        array = self._created[name] if name in self._created else self.group[name]
        array[start : start + len(rows)] = rows

    def write(self, name: str, data: np.ndarray) -> None:
        self._write_whole(name, data, 4096)

    def commit(self, lineage: dict[str, Any], *, overwrite: bool = False) -> bool:
        ep_dir = layout.episode_dir(self.root, self.episode_id)
        if not ep_dir.is_dir():
            self.abort()
            raise StoreError(f"episode {self.episode_id} is not in {self.root}")
        kind_dir = ep_dir / self.kind
        if not layout.is_group(kind_dir):
            zarr.open_group(str(kind_dir), mode="a")
        for name, meta in self._final_meta.items():  # fixed-point arrays: their float32 metadata
            (self.path / name / "zarr.json").write_bytes(meta)
        final = layout.product_dir(self.root, self.episode_id, self.kind, self.version)
        return self._commit(final, {**lineage, "committed_at": time.time()}, overwrite)
