"""Compact frame storage: one JPEG/PNG image per zarr chunk, and the zarr 3 codec that decodes it.

An episode's ``frames`` array keeps its shape and dtype ((T,H,W,3) uint8 RGB)
whatever the frame codec. With an image codec the array has chunks of one
frame, no compressor, and the ``sofdata.image`` array->bytes codec: every
chunk file (``frames/c/<t>/0/0/0``) is one complete JPEG or PNG file. With the
``source`` codec those files are the source's own bytes (a BridgeData
``im_<t>.jpg``, a ROS ``CompressedImage.data``), byte for byte.

Reading without sofdata's ``Episode.frames()``:

- with zarr: ``import sofdata.store`` (or install sofdata, which registers the
  codec through the ``zarr.codecs`` entry point), then
  ``zarr.open_array("NAME.zarr/episodes/<id>/frames")[t]`` -> (H,W,3) RGB;
- with no zarr at all: ``cv2.imread("NAME.zarr/episodes/<id>/frames/c/<t>/0/0/0")``
  (BGR, as OpenCV returns it) or any image library: the file is a plain JPEG/PNG.

``Episode.frames()`` reads the chunk files directly (one ``read`` + one
``cv2.imdecode`` per frame, decoded straight into the output array), which is
what makes random frame reads run at the speed of bare JPEG decoding.
"""

from __future__ import annotations

import threading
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

    @classmethod
    def wrap(cls, frames: np.ndarray, encoded: list[bytes]) -> "EncodedFrames":
        if len(encoded) != len(frames):
            raise ValueError(f"{len(frames)} frames but {len(encoded)} encoded images")
        out = np.asarray(frames).view(cls)
        out.encoded = list(encoded)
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


_REDUCED_FLAG = {1: 0, 2: 16, 4: 32, 8: 64}  # the IMREAD_REDUCED_* bits without their IMREAD_COLOR (BGR) bit


def decode_image(data: bytes | np.ndarray, reduce: int = 1) -> np.ndarray:
    """JPEG/PNG bytes -> (H,W,3) uint8 RGB; ``reduce`` 2, 4 or 8: decoded at that fraction of its size
    (JPEG inside libjpeg's inverse DCT, ceil(H/k) x ceil(W/k))."""
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data
    if _IMREAD_RGB is not None:
        img = cv2.imdecode(buf, _IMREAD_RGB | _REDUCED_FLAG[reduce])
    else:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR | _REDUCED_FLAG[reduce])
        img = None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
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
    base = f"{array_dir}/c/"
    out: np.ndarray | None = None
    n = max(0, stop - start)
    oh, ow = size if size is not None else shape
    for i, t in enumerate(range(start, stop)):
        try:
            data = _read_chunk(f"{base}{t}/0/0/0")
        except FileNotFoundError as err:
            raise DamagedDataError(f"{array_dir}: frame {t} is missing from the store") from err
        try:
            img = decode_image_at(data, shape, size)
        except DamagedDataError as err:
            raise DamagedDataError(f"{array_dir}: frame {t}: {err}") from err
        if n == 1:
            return img[None]
        if out is None:
            out = np.empty((n, oh, ow, 3), np.uint8)
        out[i] = img
    return out if out is not None else np.empty((0, oh, ow, 3), np.uint8)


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
