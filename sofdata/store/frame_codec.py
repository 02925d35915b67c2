"""Compact frame storage: JPEG/PNG images as zarr chunks, packed into few files, and the zarr 3 codec that decodes them.

An episode's ``frames`` array keeps its shape and dtype ((T,H,W,3) uint8 RGB)
whatever the frame codec. With an image codec every frame is one zarr chunk of
shape (1,H,W,3) coded by the ``sofdata.image`` array->bytes codec: one complete
JPEG or PNG file. With the ``source`` codec those are the source's own bytes (a
BridgeData ``im_<t>.jpg``, a ROS ``CompressedImage.data``, an RLDS record's
JPEG), byte for byte. Two layouts hold these chunks; the array's ``zarr.json``
says which:

- **packed** (schema 3, what new episodes get): the frames array is sharded
  (zarr 3 ``sharding_indexed`` codec): frames ``[k*S, (k+1)*S)`` are the inner
  chunks of one file ``frames/c/<k>/0/0/0``, S = the whole episode up to
  ``FRAME_SHARD_MAX`` frames (so an episode of up to that many frames is ONE
  frame file). Each inner chunk is the image's bytes followed by their crc32c
  (inner codecs ``sofdata.image``, ``crc32c``); the file ends with the shard
  index: S pairs (offset, nbytes) as little-endian uint64 in frame order
  ((2^64-1, 2^64-1) for a frame not stored), then the crc32c of those 16*S bytes
  (4 bytes, little-endian), as the zarr 3 sharding spec lays it out
  (index_location "end"). Frame t's image is
  ``shard[offset : offset + nbytes - 4]``.
- **files** (schema 2, stores written before packing, or
  ``SOFDATA_FRAME_LAYOUT=files``): one chunk per file, ``frames/c/<t>/0/0/0``
  is the plain JPEG/PNG file, no checksum.

Reading without sofdata's ``Episode.frames()``:

- with zarr: ``import sofdata.store`` (or install sofdata, which registers the
  codec through the ``zarr.codecs`` entry point), then
  ``zarr.open_array("NAME.zarr/episodes/<id>/frames")[t]`` -> (H,W,3) RGB, either layout;
- with no zarr at all: ``frame_bytes(array_dir, t)`` shows the arithmetic (read
  the last 16*S+4 bytes of the shard, take entry t % S); the bytes are a plain
  JPEG/PNG for ``cv2.imdecode`` or any image library. In the files layout,
  ``cv2.imread("NAME.zarr/episodes/<id>/frames/c/<t>/0/0/0")`` (BGR).

``Episode.frames()`` reads the frame bytes directly (one read per frame range
of a shard, its index read once per episode handle, one ``cv2.imdecode`` per
frame decoded straight into the output array), which is what makes random frame
reads run at the speed of bare JPEG decoding.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from zarr.abc.codec import ArrayBytesCodec
from zarr.core.buffer import Buffer, NDBuffer

from sofdata.errors import DamagedDataError, StoreError
from sofdata.store import layout

if TYPE_CHECKING:
    from zarr.core.array_spec import ArraySpec

CODEC_NAME = layout.IMAGE_CODEC_NAME
RAW = "raw"
SOURCE = "source"
DEFAULT_JPEG_QUALITY = 95
# What ``source`` falls back to for frames decoded from lossy video (mp4/webm/LeRobot): the source was
# already lossy, so a high-quality JPEG keeps the store near the source's size instead of 10x it.
VIDEO_FALLBACK = f"jpeg:{DEFAULT_JPEG_QUALITY}"
_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class FrameCodec:
    """A parsed ``--frame-codec``: raw | png | jpeg[:quality] | source."""

    name: str
    quality: int = DEFAULT_JPEG_QUALITY

    def __str__(self) -> str:
        return f"jpeg:{self.quality}" if self.name == "jpeg" else self.name

    @property
    def is_image(self) -> bool:
        return self.name in ("png", "jpeg")


def parse_frame_codec(text: str | FrameCodec | None) -> FrameCodec:
    if isinstance(text, FrameCodec):
        return text
    value = (text or SOURCE).strip().lower()
    name, _, q = value.partition(":")
    if name in (RAW, "png", SOURCE) and not q:
        return FrameCodec(name)
    if name in ("jpeg", "jpg"):
        try:
            quality = int(q) if q else DEFAULT_JPEG_QUALITY
        except ValueError:
            quality = -1
        if not 1 <= quality <= 100:
            raise StoreError(f"--frame-codec {text!r}: JPEG quality must be an integer in 1..100")
        return FrameCodec("jpeg", quality)
    raise StoreError(f"--frame-codec {text!r}: expected raw, png, jpeg[:QUALITY] or source")


def image_format(data: bytes) -> str | None:
    """'jpeg' / 'png' from the magic bytes, else None."""
    if data[:3] == _JPEG_MAGIC:
        return "jpeg"
    if data[:8] == _PNG_MAGIC:
        return "png"
    return None


class EncodedFrames(np.ndarray):
    """Decoded (t,H,W,3) RGB frames that also carry each frame's source bytes (``encoded``).

    Readers of encoded sources yield these so the store can keep the source's bytes.
    Any numpy operation that makes a new array (resize, flip) returns a plain ndarray,
    which drops the bytes: they can never describe frames they do not match.
    """

    encoded: list[bytes]
    # True: each frame is what ``decode_image`` makes of its bytes, because the reader decoded them with that
    # very call (``DECODE_FLAGS``, then BGR->RGB where ``DECODE_BGR``), so the store need not decode one
    # again to check that its decoder agrees with the reader's (``writer._same_as_decoded``). A view or
    # slice of these frames is False (a class default, not copied to views): only the array wrapped is.
    store_decoded: bool = False

    @classmethod
    def wrap(cls, frames: np.ndarray, encoded: list[bytes], *, store_decoded: bool = False) -> "EncodedFrames":
        if len(encoded) != len(frames):
            raise ValueError(f"{len(frames)} frames but {len(encoded)} encoded images")
        out = np.asarray(frames).view(cls)
        out.encoded = list(encoded)
        if store_decoded:
            out.store_decoded = True
        return out


def source_bytes(frames: np.ndarray) -> list[bytes] | None:
    """The source bytes carried by ``frames`` (an ``EncodedFrames`` that is still itself), else None."""
    enc = getattr(frames, "encoded", None)
    if isinstance(frames, EncodedFrames) and enc is not None and len(enc) == len(frames):
        return enc
    return None


def encode_image(frame: np.ndarray, codec: FrameCodec) -> bytes:
    """(H,W,3) RGB -> JPEG/PNG bytes (OpenCV encoders, fed BGR)."""
    bgr = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR)
    if codec.name == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, codec.quality])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise StoreError(f"could not encode a {frame.shape} frame as {codec}")
    return buf.tobytes()


# OpenCV >= 4.10 decodes JPEG/PNG straight to RGB (no BGR->RGB pass over the frame afterwards).
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)
# The store's full-size decode (``decode_image``): ``cv2.imdecode(buf, DECODE_FLAGS)``, then BGR->RGB where
# ``DECODE_BGR``. A reader that decodes with exactly this may wrap its frames ``store_decoded``.
DECODE_FLAGS = _IMREAD_RGB if _IMREAD_RGB is not None else cv2.IMREAD_COLOR
DECODE_BGR = _IMREAD_RGB is None


_REDUCED_FLAG = {1: 0, 2: 16, 4: 32, 8: 64}  # the IMREAD_REDUCED_* bits without their IMREAD_COLOR (BGR) bit


def decode_image(data: bytes | np.ndarray, reduce: int = 1) -> np.ndarray:
    """JPEG/PNG bytes -> (H,W,3) uint8 RGB; ``reduce`` 2, 4 or 8: decoded at that fraction of its size
    (JPEG inside libjpeg's inverse DCT, ceil(H/k) x ceil(W/k))."""
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data
    img = cv2.imdecode(buf, DECODE_FLAGS | _REDUCED_FLAG[reduce])
    if DECODE_BGR and img is not None:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img is None:
        raise DamagedDataError(f"corrupt stored frame ({len(buf)} bytes)")
    return img


def chunk_path(array_dir: Path, t: int) -> Path:
    """File of frame ``t`` in a (T,H,W,3) array with one-frame chunks (default '/' key encoding)."""
    return array_dir / "c" / str(t) / "0" / "0" / "0"


_tls = threading.local()  # one reusable read buffer per thread (decoding copies out of it)


def _read_chunk(path: str) -> np.ndarray:
    """The bytes of one chunk file, as a view of this thread's reusable buffer (valid until its next read).

    An unbuffered ``readinto`` into memory reused across reads: no Python-level buffering layer (a
    buffered ``read()`` cost about 80 us per 60 KB chunk here, ``readinto`` about 15 us) and no fresh
    allocation (with its page faults) per frame.
    """
    buf = getattr(_tls, "buf", None)
    if buf is None:
        buf = _tls.buf = np.empty(1 << 20, np.uint8)
    n = 0
    with open(path, "rb", buffering=0) as f:
        while True:
            got = f.readinto(memoryview(buf)[n:])
            if not got:
                return buf[:n]
            n += got
            if n == len(buf):  # a chunk larger than the buffer: grow it (kept for the next reads)
                bigger = np.empty(2 * len(buf), np.uint8)
                bigger[:n] = buf
                buf = _tls.buf = bigger


def jpeg_reduction(shape: tuple[int, int], size: tuple[int, int] | None) -> int:
    """The largest JPEG decode reduction (1, 2, 4 or 8) that still leaves at least ``size`` pixels.

    libjpeg scales the image down inside its inverse DCT (``cv2.IMREAD_REDUCED_COLOR_k``, output
    ceil(H/k) x ceil(W/k)): a 480x640 frame wanted at 32 or 64 px decodes at 60x80 in about 0.4 ms
    instead of 1.0 ms at full size plus the resize.
    """
    if size is None:
        return 1
    for k in (8, 4, 2):
        if -(-shape[0] // k) >= size[0] and -(-shape[1] // k) >= size[1]:
            return k
    return 1


def decode_image_at(data: np.ndarray, shape: tuple[int, int], size: tuple[int, int] | None) -> np.ndarray:
    """A stored frame of ``shape`` (H, W) decoded and resized (INTER_AREA) to ``size`` (h, w), or as it is.

    JPEG data decodes reduced (``jpeg_reduction``) before the resize; PNG decodes in full. Every
    reader of a frame at a working size goes through here, so the in-memory and the streaming
    training loaders see identical pixels.
    """
    k = jpeg_reduction(shape, size) if len(data) > 2 and data[0] == 0xFF and data[1] == 0xD8 else 1
    img = decode_image(data, k)
    want = (-(-shape[0] // k), -(-shape[1] // k), 3)
    if img.shape != want:
        raise DamagedDataError(f"frame is {img.shape[:2]} decoded at 1/{k}, expected {want[:2]} "
                               f"(a {shape[0]}x{shape[1]} frame)")
    if size is not None and img.shape[:2] != tuple(size):
        img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return img


def read_frames(array_dir: Path | str, shape: tuple[int, int], start: int, stop: int,
                size: tuple[int, int] | None = None) -> np.ndarray:
    """Frames ``start:stop`` of an image-coded frames array as one (t,H,W,3) RGB array, at ``size`` if given.

    One file read and one decode per frame; a single frame is returned without a copy.
    """
    return decode_frames(_frame_files(str(array_dir), start, stop), max(0, stop - start), shape, size,
                         str(array_dir))


def _frame_files(array_dir: str, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
    """(t, bytes) of frames ``start:stop`` stored one file per frame, each valid until the next is taken."""
    base = f"{array_dir}/c/"
    for t in range(start, stop):
        try:
            yield t, _read_chunk(f"{base}{t}/0/0/0")
        except FileNotFoundError as err:
            raise DamagedDataError(f"{array_dir}: frame {t} is missing from the store") from err


def decode_frames(stored: Iterator[tuple[int, np.ndarray]], n: int, shape: tuple[int, int],
                  size: tuple[int, int] | None, label: str) -> np.ndarray:
    """The ``n`` (t, stored bytes) of ``stored``, decoded in order into one (n,h,w,3) RGB array at ``size``
    if given (either frame layout); a single frame is returned without a copy. Each item is decoded before
    the next is taken, so readers may hand out views of one reused buffer."""
    oh, ow = size if size is not None else shape
    out: np.ndarray | None = None
    with closing(stored):  # type: ignore[type-var]  # a generator: its open shard is closed on an early return
        for i, (t, data) in enumerate(stored):
            try:
                img = decode_image_at(data, shape, size)
            except DamagedDataError as err:
                raise DamagedDataError(f"{label}: frame {t}: {err}") from err
            if n == 1:
                return img[None]
            if out is None:
                out = np.empty((n, oh, ow, 3), np.uint8)
            out[i] = img
    return out if out is not None else np.empty((0, oh, ow, 3), np.uint8)


def make_dirs(folder: Path, array_dir: Path, *, fresh: bool = False) -> None:
    """``folder`` (under ``array_dir``) and the folders above it: made top down, once each (``mkdir(parents=True)``
    first fails on the deepest and climbs: a one-frame chunk's frames/c/<t>/0/0 took about 8 mkdir calls
    instead of 3, a shard's frames/c/0/0/0 from its episode's staging folder 10 instead of 6). ``fresh``: the
    folders below ``array_dir`` are likely not there yet (a new array's first chunk), so the deepest is not
    tried first (one failed mkdir less)."""
    if not fresh:
        try:
            os.mkdir(folder)
            return
        except FileExistsError:
            return
        except FileNotFoundError:
            pass
    rel = folder.relative_to(array_dir).parts
    here = str(array_dir)
    for part in rel:
        here = os.path.join(here, part)
        try:
            os.mkdir(here)
        except FileExistsError:
            pass
        except FileNotFoundError:
            os.makedirs(here, exist_ok=True)


_CREATE = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0)


def write_file(path: Path | str, data: bytes) -> None:
    """``data`` as the whole of the file ``path`` (created or truncated): one open, write and close, without
    Python's buffered file object (half the CPU of ``open(path, "wb")`` for a small file here: 30 vs 60 us,
    and a staged episode writes about ten)."""
    fd = os.open(path, _CREATE, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    finally:
        os.close(fd)


# -- packed frames (sharding_indexed) ------------------------------------------------------------------
_NO_CHUNK = np.uint64(2**64 - 1)  # an index entry of a chunk not stored: offset and nbytes both 2^64-1


def _crc32c(data: Any) -> bytes:
    import google_crc32c

    return int(google_crc32c.value(data)).to_bytes(4, "little")


def shard_path(array_dir: Path | str, k: int) -> Path:
    """File of shard ``k`` of a packed (T,H,W,3) frames array (default '/' key encoding)."""
    return Path(array_dir) / "c" / str(k) / "0" / "0" / "0"


def frame_layout(array_dir: Path | str) -> int | None:
    """Frames per shard of a packed frames array (its zarr.json), None for one file per frame.

    DamagedDataError when the zarr.json is missing or is not frames metadata sofdata wrote.
    """
    import json

    path = Path(array_dir) / "zarr.json"
    try:
        doc = json.loads(path.read_bytes())
        codecs = doc["codecs"]
        if len(codecs) == 1 and codecs[0]["name"] == layout.SHARDING_NAME:
            conf = codecs[0]["configuration"]
            inner = [c["name"] for c in conf["codecs"]]
            index = [c["name"] for c in conf["index_codecs"]]
            if (inner != [layout.IMAGE_CODEC_NAME, layout.CHECKSUM_NAME] or index != ["bytes", layout.CHECKSUM_NAME]
                    or conf.get("index_location", "end") != "end" or int(conf["chunk_shape"][0]) != 1):
                raise ValueError(f"sharded frames with codecs {inner}, index {index}: not sofdata's packing")
            return int(doc["chunk_grid"]["configuration"]["chunk_shape"][0])
        if [c["name"] for c in codecs] == [layout.IMAGE_CODEC_NAME]:
            return None
        raise ValueError(f"codecs {[c.get('name') for c in codecs]} are not image frames")
    except FileNotFoundError:
        raise DamagedDataError(f"{array_dir}: frames array metadata is missing") from None
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError) as err:
        raise DamagedDataError(f"{path}: unreadable frames metadata ({type(err).__name__}: {err})") from None


class ShardWriter:
    """Streams image chunks into the shard files of a packed frames array (see the module docstring).

    Each frame's bytes and crc32c are queued and written with one ``os.writev`` per ``WRITE_BYTES`` (or
    ``WRITE_PARTS`` buffers, under the kernel's IOV_MAX): a buffered write per frame and its checksum cost
    two system calls a frame (an 8.7 kB JPEG passes the 8 kB buffer), 600 us for a 40-frame shard against
    130 us for one writev (measured on this machine's ext4). The queue holds references to the caller's
    bytes (the source's JPEGs, held by the reader anyway) and at most ``WRITE_BYTES`` of them; memory
    holds the index (16 bytes a frame). A shard's index is written when it holds ``shard_max`` frames,
    the last one's at ``finish``. An episode of up to ``shard_max`` frames is one shard of exactly its length.
    """

    WRITE_BYTES = 4 << 20
    WRITE_PARTS = 1000  # buffers per writev: IOV_MAX is 1024 on Linux

    def __init__(self, array_dir: Path, shard_max: int) -> None:
        self.dir, self.shard_max = Path(array_dir), int(shard_max)
        self.rows = 0
        self.shards = 0  # shards closed
        self._fd: int | None = None
        self._entries: list[tuple[int, int]] = []
        self._pos = 0
        self._parts: list[Any] = []  # queued buffers, written in order by _flush
        self._queued = 0  # their bytes

    def add(self, data: bytes) -> None:
        if self._fd is None:
            path = shard_path(self.dir, self.shards)
            make_dirs(path.parent, self.dir.parent, fresh=self.shards == 0)
            self._fd = os.open(path, _CREATE, 0o666)
            self._entries, self._pos = [], 0
        n = len(data) + 4
        self._parts.append(data)
        self._parts.append(_crc32c(data))
        self._queued += n
        self._entries.append((self._pos, n))
        self._pos += n
        self.rows += 1
        if len(self._entries) == self.shard_max:
            self._close(self.shard_max)
        elif self._queued >= self.WRITE_BYTES or len(self._parts) >= self.WRITE_PARTS:
            self._flush()

    def _flush(self) -> None:
        """Write the queued buffers (a short writev is finished with plain writes)."""
        if not self._parts:
            return
        assert self._fd is not None
        parts, total = self._parts, self._queued
        self._parts, self._queued = [], 0
        done = os.writev(self._fd, parts)
        if done < total:
            rest = memoryview(b"".join(parts))[done:]
            while rest:
                rest = rest[os.write(self._fd, rest):]

    def _close(self, slots: int) -> None:
        index = np.full((slots, 2), _NO_CHUNK, "<u8")
        index[: len(self._entries)] = self._entries
        raw = index.tobytes()
        self._parts += (raw, _crc32c(raw))
        self._queued += len(raw) + 4
        try:
            self._flush()
        finally:
            os.close(self._fd)  # type: ignore[arg-type]
            self._fd = None
        self.shards += 1

    def finish(self) -> int:
        """Write the last shard's index; returns the frames per shard (the array's shard shape along time)."""
        shard_t = self.rows if self.shards == 0 else self.shard_max
        if self._fd is not None:
            self._close(shard_t)
        return max(1, shard_t)

    def abort(self) -> None:
        self._parts, self._queued = [], 0
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _read_into(fd: int, offset: int, n: int) -> np.ndarray:
    """``n`` bytes at ``offset`` of ``fd`` as a view of this thread's reusable buffer (valid until its next read)."""
    buf = getattr(_tls, "buf", None)
    if buf is None or len(buf) < n:
        buf = _tls.buf = np.empty(max(1 << 20, 1 << (n - 1).bit_length()), np.uint8)
    got = 0
    while got < n:
        k = os.preadv(fd, [memoryview(buf)[got:n]], offset + got)
        if k <= 0:
            break
        got += k
    return buf[:got]


_SPAN_BYTES = 4 << 20  # at most this many bytes of consecutive frames are read with one call


class PackedFrames:
    """Reads frames of a packed frames array: each shard's index read (and its crc32c checked) once per
    handle, then one read per run of frames in a shard; every frame's crc32c checked before decoding."""

    def __init__(self, array_dir: Path | str, shard_t: int, num_frames: int, label: str) -> None:
        self.dir, self.shard_t, self.num_frames, self.label = str(array_dir), int(shard_t), int(num_frames), label
        self._index: dict[int, np.ndarray] = {}

    def _path(self, k: int) -> str:
        return f"{self.dir}/c/{k}/0/0/0"

    def _open(self, k: int) -> int:
        """A read descriptor of shard ``k``; DamagedDataError naming it where it is missing."""
        try:
            return os.open(self._path(k), os.O_RDONLY)
        except FileNotFoundError:
            raise DamagedDataError(f"{self.label}: frames shard c/{k}/0/0/0 is missing (run `sofdata verify`)") from None

    def index(self, k: int, fd: int | None = None) -> np.ndarray:
        """(shard_t, 2) int64 (offset, nbytes) of shard ``k``, -1 where a frame is not stored."""
        got = self._index.get(k)
        if got is not None:
            return got

        own = fd is None
        if own:
            fd = self._open(k)
        try:
            size = os.fstat(fd).st_size
            n = 16 * self.shard_t + 4
            if size < n:
                raise DamagedDataError(f"{self.label}: frames shard c/{k}/0/0/0 is truncated ({size} bytes, its "
                                       f"index alone is {n}; run `sofdata verify`)")
            raw = bytes(_read_into(fd, size - n, n))
        finally:
            if own:
                os.close(fd)
        index = parse_shard_index(raw, self.shard_t, size - n)
        if isinstance(index, str):
            raise DamagedDataError(f"{self.label}: frames shard c/{k}/0/0/0: {index} (run `sofdata verify`)")
        self._index[k] = index
        return index

    def frame_bytes(self, t: int) -> bytes:
        """The stored image of frame ``t`` (a JPEG/PNG file's bytes; ``source``: the source's own)."""

        k, j = divmod(int(t), self.shard_t)
        fd = self._open(k)
        try:
            off, n = self.index(k, fd)[j]
            if off < 0:
                raise DamagedDataError(f"{self.label}: frame {t} is missing from its shard")
            return bytes(self._checked(_read_into(fd, int(off), int(n)), t, int(n)))
        finally:
            os.close(fd)

    def _checked(self, data: np.ndarray, t: int, n: int) -> np.ndarray:
        if len(data) != n or n < 4 or _crc32c(data[:-4]) != data[-4:].tobytes():
            raise DamagedDataError(f"{self.label}: frame {t} fails its crc32c checksum (run `sofdata verify`)")
        return data[:-4]

    def read(self, start: int, stop: int, shape: tuple[int, int], size: tuple[int, int] | None) -> np.ndarray:
        """Frames ``start:stop`` as one (t,H,W,3) RGB array, at ``size`` if given (as ``read_frames``)."""
        return decode_frames(self._stored(start, stop), max(0, stop - start), shape, size, self.label)

    def _stored(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        """(t, checked stored bytes) of frames ``start:stop`` in order, each valid until the next is taken."""
        t = start
        while t < stop:
            k = t // self.shard_t
            last = min(stop, (k + 1) * self.shard_t)
            fd = self._open(k)
            try:
                ent = self.index(k, fd)[t - k * self.shard_t: last - k * self.shard_t]
                if (ent[:, 0] < 0).any():
                    raise DamagedDataError(f"{self.label}: frame {t + int(np.argmax(ent[:, 0] < 0))} is missing "
                                           "from its shard")
                span, lo, hi = None, 0, 0
                for i, (off, nb) in enumerate(ent.tolist()):
                    if span is None or not (lo <= off and off + nb <= hi):
                        # read on from here: the frames that follow this one in the file, up to _SPAN_BYTES (the
                        # thread's read buffer stays that small whatever the range asked for)
                        lo, hi = off, off + nb
                        for o2, n2 in ent[i + 1:].tolist():
                            if o2 != hi or o2 + n2 - lo > _SPAN_BYTES:
                                break
                            hi = o2 + n2
                        span = _read_into(fd, lo, hi - lo)
                    yield t + i, self._checked(span[off - lo: off - lo + nb], t + i, nb)
            finally:
                os.close(fd)
            t = last


def parse_shard_index(raw: bytes, slots: int, data_end: int) -> np.ndarray | str:
    """A shard index (16*slots bytes + crc32c) as (slots, 2) int64, -1 for chunks not stored; or what is wrong
    with it: a checksum that fails, an entry that points outside the shard's data (``data_end`` bytes)."""
    if len(raw) != 16 * slots + 4:
        return f"index is {len(raw)} bytes, expected {16 * slots + 4}"
    if _crc32c(raw[:-4]) != raw[-4:]:
        return "its index fails its crc32c checksum (damaged or truncated)"
    index = np.frombuffer(raw[:-4], "<u8").reshape(slots, 2)
    empty = (index == _NO_CHUNK).all(axis=1)
    if ((index == _NO_CHUNK).any(axis=1) != empty).any():
        return "its index has half-empty entries"
    ok = index[~empty]
    if len(ok) and ((ok[:, 0] > data_end).any() or (ok[:, 1] > data_end).any()
                    or (ok[:, 0] + ok[:, 1] > data_end).any()):
        return "its index points past the shard's data (truncated)"
    out = index.astype(np.int64)
    out[empty] = -1
    return out


def frame_bytes(array_dir: Path | str, t: int) -> bytes:
    """The stored image bytes of frame ``t`` of an image-coded frames array, either layout."""
    shard_t = frame_layout(array_dir)
    if shard_t is None:
        try:
            return Path(chunk_path(Path(array_dir), t)).read_bytes()
        except FileNotFoundError:
            raise DamagedDataError(f"{array_dir}: frame {t} is missing from the store") from None
    return PackedFrames(array_dir, shard_t, 0, str(array_dir)).frame_bytes(t)


@dataclass(frozen=True)
class ImageCodec(ArrayBytesCodec):
    """zarr 3 array->bytes codec: a (1,H,W,3) uint8 RGB chunk <-> one JPEG or PNG file.

    Decoding accepts either format whatever ``format`` says (a ``source`` array can hold both);
    ``format``/``quality`` are what zarr writes with when a user writes through zarr.
    """

    is_fixed_size = False
    format: str = "jpeg"
    quality: int = DEFAULT_JPEG_QUALITY

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ImageCodec":
        conf = dict(data.get("configuration") or {})
        return cls(format=str(conf.get("format", "jpeg")), quality=int(conf.get("quality", DEFAULT_JPEG_QUALITY)))

    def to_dict(self) -> dict[str, Any]:
        return {"name": CODEC_NAME, "configuration": {"format": self.format, "quality": self.quality}}

    def validate(self, *, shape: tuple[int, ...], dtype: Any, chunk_grid: Any) -> None:
        chunk = getattr(chunk_grid, "chunk_shape", None)
        if len(shape) != 4 or shape[-1] != 3 or (chunk is not None and (chunk[0] != 1 or tuple(chunk[1:]) != tuple(shape[1:]))):
            raise ValueError(f"{CODEC_NAME} needs a (T,H,W,3) uint8 array with chunks (1,H,W,3); got {shape}, {chunk}")

    def _decode_sync(self, chunk_bytes: Buffer, chunk_spec: "ArraySpec") -> NDBuffer:
        img = decode_image(np.asarray(chunk_bytes.as_numpy_array(), np.uint8))
        return chunk_spec.prototype.nd_buffer.from_ndarray_like(img.reshape(chunk_spec.shape))

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: "ArraySpec") -> NDBuffer:
        return self._decode_sync(chunk_bytes, chunk_spec)

    def _encode_sync(self, chunk_array: NDBuffer, chunk_spec: "ArraySpec") -> Buffer | None:
        frame = np.asarray(chunk_array.as_numpy_array()).reshape(chunk_spec.shape[1:])
        data = encode_image(frame, FrameCodec(self.format, self.quality))
        return chunk_spec.prototype.buffer.from_bytes(data)

    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec: "ArraySpec") -> Buffer | None:
        return self._encode_sync(chunk_array, chunk_spec)

    def compute_encoded_size(self, input_byte_length: int, _chunk_spec: "ArraySpec") -> int:
        raise NotImplementedError  # variable size


def register() -> None:
    from zarr.registry import register_codec

    register_codec(CODEC_NAME, ImageCodec)


register()
