"""Chunk records and checks: what makes a committed array verifiable (see ``layout``, "integrity").

At commit the writer calls :func:`chunk_record` on the staged group: per array, the number of
chunks of its grid and the keys of those zarr did not write (chunks equal to the fill value are
skipped by zarr). A reader then knows that any other chunk file must exist; with the crc32c
codec at the end of every pipeline, it also knows the stored bytes of each chunk are the ones
written. :class:`CheckedArray` applies the first check to every read of the store, decoding
applies the second; :func:`check_array` does both for ``sofdata verify`` without decompressing.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.errors import DamagedDataError
from sofdata.store import layout

RECORD_VERSION = 1


def _one_line(err: BaseException) -> str:
    text = str(err).strip()
    first = text.splitlines()[0] if text else type(err).__name__
    return first[:200]


def read_json(path: Path) -> Any:
    """A zarr.json (or any JSON file) of the store; a missing file raises FileNotFoundError, a damaged one
    DamagedDataError (binary, truncated, not JSON)."""
    try:
        raw = path.read_bytes()
    except IsADirectoryError as err:
        raise DamagedDataError(f"{path}: not a file") from err
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DamagedDataError(f"{path}: corrupt metadata ({type(err).__name__}: {_one_line(err)})") from None


@dataclass(frozen=True)
class ArrayMeta:
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    codecs: tuple[str, ...]
    default_keys: bool  # default chunk key encoding with "/": the keys layout.chunk_key spells

    @property
    def grid(self) -> tuple[int, ...]:
        return tuple(math.ceil(s / c) if c else 0 for s, c in zip(self.shape, self.chunks, strict=True))

    @property
    def num_chunks(self) -> int:
        return math.prod(self.grid)

    @property
    def checksummed(self) -> bool:
        return bool(self.codecs) and self.codecs[-1] == layout.CHECKSUM_NAME

    def chunk_keys(self, rows: range | None = None) -> Iterator[str]:
        """Chunk keys of the grid, or of the chunks holding ``rows`` of axis 0."""
        ranges = [range(g) for g in self.grid]
        if rows is not None and self.shape:
            ranges[0] = range(rows.start // self.chunks[0], math.ceil(rows.stop / self.chunks[0])) if len(rows) else \
                range(0)
        for idx in itertools.product(*ranges):
            yield layout.chunk_key(idx)


def array_meta(array_dir: Path) -> ArrayMeta:
    doc = read_json(array_dir / "zarr.json")
    try:
        if doc.get("node_type") != "array":
            raise ValueError("not an array")
        shape = tuple(int(n) for n in doc["shape"])
        chunks = tuple(int(n) for n in doc["chunk_grid"]["configuration"]["chunk_shape"])
        codecs = tuple(str(c.get("name")) for c in doc.get("codecs", []))
        enc = doc.get("chunk_key_encoding", {})
        default = enc.get("name") == "default" and enc.get("configuration", {}).get("separator", "/") == "/"
    except (AttributeError, KeyError, TypeError, ValueError) as err:
        raise DamagedDataError(f"{array_dir / 'zarr.json'}: not zarr array metadata ({_one_line(err)})") from None
    if len(chunks) != len(shape):
        raise DamagedDataError(f"{array_dir / 'zarr.json'}: chunk shape {chunks} does not match shape {shape}")
    return ArrayMeta(shape, chunks, codecs, default)


def array_dirs(group_dir: Path) -> Iterator[tuple[str, Path]]:
    """(relative name, dir) of the arrays in a group and its sub-groups, not descending into products."""
    for dirpath, dirnames, filenames in os.walk(group_dir):
        here = Path(dirpath)
        if here != group_dir and "zarr.json" in filenames:
            try:
                node = read_json(here / "zarr.json").get("node_type")
            except (DamagedDataError, AttributeError):
                node = "array"  # reported by the check
            if node == "array":
                dirnames[:] = []
                yield here.relative_to(group_dir).as_posix(), here
                continue
        if here != group_dir and here.parent == group_dir and here.name in layout.PRODUCT_KINDS:
            dirnames[:] = []  # an episode's products have their own records
        dirnames.sort()


def chunk_record(group_dir: Path) -> dict[str, Any]:
    """The record written at commit: per array, its chunk count and the chunks zarr left unwritten."""
    arrays = {}
    for name, path in array_dirs(group_dir):
        meta = array_meta(path)
        absent = [k for k in meta.chunk_keys() if not (path / k).is_file()]
        arrays[name] = {"chunks": meta.num_chunks, "absent": absent}
    return {"version": RECORD_VERSION, "arrays": arrays}


class CheckedArray:
    """A read-only zarr array whose reads fail (DamagedDataError) on a missing or corrupt chunk instead of
    returning fill values. ``record`` is the array's entry of the chunk record (None: written before
    records existed; then only undecodable chunks are caught)."""

    def __init__(self, array: Any, path: Path, label: str, record: dict[str, Any] | None) -> None:
        self._array, self._path, self._label = array, path, label
        self._absent = set(record.get("absent", [])) if record else None
        self._chunks = tuple(array.chunks)
        self._direct: _DirectRows | None | bool = False  # False: not looked at yet

    def __getattr__(self, name: str) -> Any:
        return getattr(self._array, name)

    def __len__(self) -> int:
        return len(self._array)

    def _rows(self, selection: Any) -> range:
        n = self._array.shape[0] if self._array.shape else 1
        first = selection[0] if isinstance(selection, tuple) and selection else selection
        if isinstance(first, slice):
            return range(*first.indices(n))
        if isinstance(first, (int, np.integer)):
            i = int(first) + (n if first < 0 else 0)
            return range(i, i + 1)
        return range(n)

    def __getitem__(self, selection: Any) -> np.ndarray:
        if self._absent is not None:
            meta = ArrayMeta(tuple(self._array.shape), self._chunks, (), True)
            rows = self._rows(selection)
            if rows.step != 1:
                rows = range(min(rows, default=0), max(rows, default=-1) + 1)
            for key in meta.chunk_keys(rows if self._array.shape else None):
                if key not in self._absent and not (self._path / key).is_file():
                    raise DamagedDataError(f"{self._label}: chunk {key} is missing (run `sofdata verify --repair`)")
        try:
            rows = _row_slice(selection, self._array.shape)
            if rows is not None:
                if self._direct is False:
                    self._direct = _DirectRows.of(self._array, self._path)
                if self._direct is not None:
                    return self._direct.read(rows.start, rows.stop)
            return self._array[selection]
        except DamagedDataError:
            raise
        except Exception as err:  # noqa: BLE001 - checksum mismatch, blosc/zstd errors, short files
            raise DamagedDataError(f"{self._label}: a chunk is corrupt ({type(err).__name__}: {_one_line(err)}; "
                                   "run `sofdata verify --repair`)") from None


def _row_slice(selection: Any, shape: tuple[int, ...]) -> range | None:
    """``selection`` as a range of rows of axis 0 when it is ``[a:b]`` (step 1, whole other axes), else None."""
    if isinstance(selection, tuple):
        if len(selection) != 1:
            return None
        selection = selection[0]
    if not shape or not isinstance(selection, slice) or selection.step not in (None, 1):
        return None
    lo, hi, _ = selection.indices(shape[0])
    return range(lo, max(lo, hi))


_FIXED_SCALE = "numcodecs.fixedscaleoffset"


def _split_fixed_scale(codecs: tuple) -> tuple[tuple, tuple]:
    """(the leading FixedScaleOffset filters, the codecs after them)."""
    n = 0
    while n < len(codecs) and getattr(codecs[n], "codec_name", None) == _FIXED_SCALE:
        n += 1
    return codecs[:n], codecs[n:]


class _DirectRows:
    """Reads rows of an array chunked along axis 0 only, whose codecs are the bytes serializer and
    bytes-to-bytes codecs (Blosc, crc32c), optionally after numcodecs' FixedScaleOffset filter (the
    fixed16 flow): each chunk file read in one call and decoded by the array's own codec objects in
    this thread (the filter by numcodecs itself), into one output array: zarr's values (a chunk file
    that is absent reads as the fill value, as in zarr), without its asynchronous pipeline, which cost
    several times the decoding on the 16-frame chunks of a 128 px episode (and, with the array's
    opening, about a quarter of a streamed training step on a large store)."""

    def __init__(self, array: Any, path: Path) -> None:
        import numcodecs
        from zarr.core.array_spec import ArrayConfig
        from zarr.core.buffer import default_buffer_prototype

        self.dir, self.meta = path, array.metadata
        filters, self.codecs = _split_fixed_scale(tuple(self.meta.codecs))
        self.filters = [numcodecs.get_codec({"id": "fixedscaleoffset", **c.codec_config}) for c in filters]
        self.shape = tuple(self.meta.shape)
        self.chunk_t = int(self.meta.chunk_grid.chunk_shape[0])
        self.dtype = self.meta.dtype.to_native_dtype()
        spec = self.meta.get_chunk_spec((0,) * len(self.shape), ArrayConfig(order="C", write_empty_chunks=True),
                                        default_buffer_prototype())
        self.fill = spec.fill_value
        for c in filters:  # the spec the serializer sees: the filter's stored dtype
            spec = c.resolve_metadata(spec)
        self.spec = spec
        self.tail = (0,) * (len(self.shape) - 1)

    @classmethod
    def of(cls, array: Any, path: Path) -> _DirectRows | None:
        try:
            from zarr.abc.codec import BytesBytesCodec
            from zarr.codecs import BytesCodec
            from zarr.core.chunk_grids import RegularChunkGrid
            from zarr.core.metadata.v3 import ArrayV3Metadata

            meta = array.metadata
            _, codecs = _split_fixed_scale(tuple(meta.codecs))
            ok = (isinstance(meta, ArrayV3Metadata) and isinstance(meta.chunk_grid, RegularChunkGrid)
                  and bool(codecs) and isinstance(codecs[0], BytesCodec)
                  and all(isinstance(c, BytesBytesCodec) for c in codecs[1:])
                  and tuple(meta.chunk_grid.chunk_shape[1:]) == tuple(meta.shape[1:]))
            return cls(array, path) if ok else None
        except Exception:  # noqa: BLE001 - anything unusual is read by zarr itself
            return None

    def read(self, lo: int, hi: int) -> np.ndarray:
        out = np.empty((hi - lo, *self.shape[1:]), self.dtype)
        ct, buffer = self.chunk_t, self.spec.prototype.buffer
        for c in range(lo // ct, -(-hi // ct)):
            a, b = max(lo, c * ct), min(hi, (c + 1) * ct)
            try:
                with open(self.dir / self.meta.encode_chunk_key((c, *self.tail)), "rb", buffering=0) as f:
                    data: Any = buffer.from_bytes(f.readall())
            except FileNotFoundError:
                out[a - lo : b - lo] = self.fill
                continue
            for codec in reversed(self.codecs[1:]):
                data = codec._decode_sync(data, self.spec)
            chunk = self.codecs[0]._decode_sync(data, self.spec).as_numpy_array()
            for f in reversed(self.filters):
                chunk = _fixed_scale_decode(f, chunk)
            out[a - lo : b - lo] = chunk[a - c * ct : b - c * ct]
        return out


def _fixed_scale_decode(codec: Any, chunk: np.ndarray) -> np.ndarray:
    """numcodecs' FixedScaleOffset decode, value for value. With offset 0, a power-of-two scale and integer
    storage of at most 16 bits into float32 (sofdata's fixed16 flow), ``x / scale`` is exact in float32, so one
    float32 multiply gives numcodecs' float64 ``x / scale + offset`` cast to float32 at a quarter of its cost
    (0.23 vs 0.95 ms for an 8-pair 128x160 chunk)."""
    scale, dtype = float(codec.scale), np.dtype(codec.dtype)
    if (codec.offset == 0 and dtype == np.float32 and chunk.dtype.kind in "iu" and chunk.dtype.itemsize <= 2
            and scale > 0 and math.frexp(scale)[0] == 0.5):
        return np.multiply(chunk, np.float32(1.0 / scale), dtype=np.float32)
    return codec.decode(chunk).reshape(chunk.shape)


def _open_sync(array_dir: Path) -> Any:
    """The array as ``zarr.open_array(mode="r")`` opens it, its zarr.json read and parsed in this thread: zarr's
    own open goes through its event loop thread (measured 10.5 ms of the 13.8 ms per episode of a streamed
    loader's start-up on a loaded machine). None where anything is unusual: zarr then opens it itself."""
    try:
        from zarr.core.array import Array, AsyncArray
        from zarr.storage import LocalStore, StorePath

        doc = json.loads((array_dir / "zarr.json").read_bytes())
        if not isinstance(doc, dict) or doc.get("zarr_format") != 3 or doc.get("node_type") != "array":
            return None
        store_path = StorePath(LocalStore(str(array_dir), read_only=True), "")
        return Array(AsyncArray(metadata=doc, store_path=store_path))
    except Exception:  # noqa: BLE001 - the reasons are zarr's to give
        return None


def open_checked(array_dir: Path, label: str, record: dict[str, Any] | None) -> CheckedArray:
    import zarr

    try:
        array = _open_sync(array_dir)
        if array is None:
            array = zarr.open_array(str(array_dir), mode="r")
    except Exception as err:  # noqa: BLE001 - missing or damaged array metadata
        if not (array_dir / "zarr.json").exists():
            raise DamagedDataError(f"{label}: array is missing ({array_dir})") from None
        raise DamagedDataError(f"{label}: unreadable array metadata ({type(err).__name__}: {_one_line(err)})") \
            from None
    if record and "chunks" in record:  # metadata claiming another shape than was committed (a zarr.json edited
        # to claim a huge shape decodes each small chunk into a huge one): damage, before any chunk is read
        claimed = ArrayMeta(tuple(array.shape), tuple(array.chunks), (), True).num_chunks
        if claimed != record["chunks"]:
            raise DamagedDataError(f"{label}: zarr.json claims shape {tuple(array.shape)} in chunks of "
                                   f"{tuple(array.chunks)} ({claimed} chunks), {record['chunks']} were committed "
                                   "(run `sofdata verify --repair`)")
    return CheckedArray(array, array_dir, label, record)


@dataclass
class ArrayCheck:
    problems: list[str] = field(default_factory=list)
    unchecked: list[str] = field(default_factory=list)
    bytes: int = 0


def _crc32c(data: bytes) -> bytes:
    import google_crc32c

    return np.uint32(google_crc32c.value(data)).tobytes()


def _read_stored(array_dir: Path, key: str, noun: str, absent: set[str] | None, label: str,
                 out: ArrayCheck) -> bytes | None:
    """The bytes of one stored chunk or shard, counted in ``out``; None (a problem recorded unless the
    commit recorded it as absent) where it is missing or unreadable. A file the commit recorded as
    absent is a problem too."""
    try:
        data = (array_dir / key).read_bytes()
    except FileNotFoundError:
        if absent is not None and key not in absent:
            out.problems.append(f"{label}: {noun} {key} is missing")
        return None
    except OSError as err:
        out.problems.append(f"{label}: {noun} {key} unreadable ({_one_line(err)})")
        return None
    out.bytes += len(data)
    if absent is not None and key in absent:
        out.problems.append(f"{label}: {noun} {key} exists but was not written at commit")
    return data


def check_array(array_dir: Path, record: dict[str, Any] | None, label: str) -> ArrayCheck:
    """Every chunk the record expects is there, and its stored bytes match their crc32c.

    Without a checksum in the pipeline (arrays written before it) each chunk is decoded instead.
    """
    out = ArrayCheck()
    try:
        meta = array_meta(array_dir)
    except FileNotFoundError:
        out.problems.append(f"{label}: array is missing")
        return out
    except DamagedDataError as err:
        out.problems.append(str(err))
        return out
    if not meta.default_keys:
        out.unchecked.append(f"{label}: non-default chunk key encoding, chunks not checked")
        return out
    absent = set(record.get("absent", [])) if record else None
    if record is not None and int(record.get("chunks", -1)) != meta.num_chunks:
        out.problems.append(f"{label}: {meta.num_chunks} chunks in the metadata, {record.get('chunks')} when committed")
    if record is None:
        out.unchecked.append(f"{label}: no chunk record (committed before records), missing chunks read as zeros")
    if meta.codecs == (layout.SHARDING_NAME,):
        _check_shards(array_dir, meta, absent, label, out)
        return out
    image_coded = meta.codecs == (layout.IMAGE_CODEC_NAME,)
    if image_coded:
        from sofdata.store.frame_codec import decode_image
    if layout.IMAGE_CODEC_NAME in meta.codecs:
        # image-coded frames: each chunk file is a whole JPEG/PNG (so plain image readers can open it),
        # with no checksum of ours; decoding it is the check
        pass
    elif not meta.checksummed:
        out.unchecked.append(f"{label}: no checksums (committed before crc32c), chunks decoded instead")
    decoded = None
    for key in meta.chunk_keys():
        data = _read_stored(array_dir, key, "chunk", absent, label, out)
        if data is None:
            continue
        if meta.checksummed:
            if len(data) < layout.CHECKSUM_BYTES or _crc32c(data[:-4]) != data[-4:]:
                out.problems.append(f"{label}: chunk {key} fails its crc32c checksum")
        elif image_coded:  # what the sofdata.image codec does with it, in this thread (zarr's read of each
            # one-frame chunk through its event loop was ~6 ms of verify's 68 ms per 10-frame episode, loaded)
            try:
                decode_image(data).reshape(meta.chunks)
            except Exception as err:  # noqa: BLE001
                out.problems.append(f"{label}: chunk {key} cannot be decoded ({type(err).__name__})")
        else:
            if decoded is None:
                import zarr

                decoded = zarr.open_array(str(array_dir), mode="r")
            idx = tuple(int(p) for p in key.split("/")[1:])
            sel = tuple(slice(i * c, (i + 1) * c) for i, c in zip(idx, meta.chunks, strict=True))
            try:
                decoded[sel]
            except Exception as err:  # noqa: BLE001
                out.problems.append(f"{label}: chunk {key} cannot be decoded ({type(err).__name__})")
    return out


def _check_shards(array_dir: Path, meta: ArrayMeta, absent: set[str] | None, label: str, out: ArrayCheck) -> None:
    """The shards of packed frames (see ``frame_codec``): each shard's index passes its crc32c and points
    inside the shard, every frame of the array is in it, and every frame's bytes pass their crc32c."""
    from sofdata.store.frame_codec import _crc32c, frame_layout, parse_shard_index

    try:
        shard_t = frame_layout(array_dir)
    except DamagedDataError as err:
        out.problems.append(f"{label}: {err}")
        return
    if shard_t is None or meta.chunks[0] != shard_t:
        out.unchecked.append(f"{label}: sharded array sofdata did not write, chunks not checked")
        return
    n_index = 16 * shard_t + 4
    for k, key in enumerate(meta.chunk_keys()):
        data = _read_stored(array_dir, key, "shard", absent, label, out)
        if data is None:
            continue
        if len(data) < n_index:
            out.problems.append(f"{label}: shard {key} is truncated ({len(data)} bytes, its index alone is {n_index})")
            continue
        index = parse_shard_index(data[-n_index:], shard_t, len(data) - n_index)
        if isinstance(index, str):
            out.problems.append(f"{label}: shard {key}: {index}")
            continue
        frames = min(shard_t, meta.shape[0] - k * shard_t)
        view = memoryview(data)
        for j, (off, nb) in enumerate(index[:frames].tolist()):
            t = k * shard_t + j
            if off < 0:
                out.problems.append(f"{label}: frame {t} is missing from shard {key}")
            elif nb < 4 or _crc32c(view[off: off + nb - 4]) != data[off + nb - 4: off + nb]:
                out.problems.append(f"{label}: frame {t} (shard {key}) fails its crc32c checksum")
