"""Decoding robot image messages to upright RGB uint8 (H,W,3).

Covers ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, with row
padding via ``step`` and ``is_bigendian``), ``sensor_msgs/CompressedImage``
(jpeg/png, including format strings such as ``"rgb8; jpeg compressed bgr8"``)
and the Foxglove ``RawImage`` / ``CompressedImage`` schemas.

Frames that are really there: decoders accept a JPEG cut short or with damaged scan data and
return a partly grey or garbled frame with at most a warning on stderr. Before decoding, every
encoded frame (ROS/MCAP compressed messages, BridgeData image files) is checked structurally:
JPEG from start-of-image through every segment and the entropy-coded data to an end-of-image
marker at the end (a marker that cannot occur there, which is what libjpeg's "premature end of
data segment" and "extraneous bytes" warnings report, is damage); PNG chunk by chunk with each
chunk's CRC, through IEND. A damaged frame raises :class:`CorruptFrameError`; what then happens is
the one policy of :func:`decode_with_policy` (``--on-corrupt-frame fail|skip``, default fail: the
episode is not ingested, one line names the frame). JPEG carries no checksum: noise inside the
entropy-coded data that stays well-formed cannot be detected by any reader.

Bounded memory on hostile input (a 2 KB JPEG can claim 30000x30000 pixels, 2.7 GB decoded): before
any decode the frame's size is read from its header (JPEG SOF, PNG IHDR, other formats through
Pillow's lazy header read, raw messages' height/width) and a frame above the budget's
``max_frame_pixels`` (``--max-frame-pixels``, default 4096x4096) is refused with a
:class:`~sofdata.errors.BudgetError` naming the claimed size. The budget is a context variable
(:func:`frame_budget`, set per unit by the ingest stage, also on Dask workers), so every reader that
decodes through this module -- and any new one -- gets it without an argument; ``max_pixels=`` overrides
it per call. ``max_episode_bytes`` bounds arrays that a reader materialises whole (an HDF5 or pickled
episode's frames, a LeRobot episode, actions and states) and arrays whose claimed shape is read from
a header (``check_shape``). :func:`chunk_frames` sizes the readers' chunks so that one chunk of frames
stays under ``CHUNK_BYTES`` whatever the frame size.
"""

from __future__ import annotations

import io
import os
import re
import struct
import sys
import tempfile
import threading
import zlib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

import cv2
import numpy as np

from sofdata.errors import BudgetError, ConfigError, SourceError


class CorruptFrameError(SourceError):
    """An encoded frame is truncated or damaged (it would decode to a partly invented image)."""


CORRUPT_FRAME_POLICIES = ("fail", "skip")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# markers that may follow a scan: another scan's tables (progressive / multi-scan), comments, EOI
_BETWEEN_SCANS = {0xC4, 0xCC, 0xDA, 0xDB, 0xDD, 0xFE, *range(0xE0, 0xF0)}
# the first 0xFF of a scan's entropy-coded data followed by neither 00 (stuffing), D0-D7 (restart) nor another
# FF (fill): the marker that ends the scan
_SCAN_END = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


def jpeg_problem(buf: bytes) -> str | None:
    """Why these JPEG bytes are not a complete, well-formed image; None when they are."""
    end = len(buf)
    if end < 4 or buf[:2] != b"\xff\xd8":
        return "not a JPEG (no start-of-image marker)"
    while end > 4 and buf[end - 1] == 0 and buf[end - 2] != 0xFF:  # zero padding after EOI (some cameras)
        end -= 1
    if buf[end - 2 : end] != b"\xff\xd9":
        return "truncated JPEG (no end-of-image marker)"
    i, scans = 2, 0
    while i < end - 2:
        if buf[i] != 0xFF:
            return f"damaged JPEG (data where a marker belongs, offset {i})"
        while i + 1 < end and buf[i + 1] == 0xFF:  # fill bytes
            i += 1
        marker = buf[i + 1]
        if marker == 0xD9:
            return "damaged JPEG (end-of-image marker before the end)"
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            i += 2
            continue
        if marker < 0xC0:
            return f"damaged JPEG (invalid marker 0x{marker:02X} at offset {i})"
        if i + 4 > end:
            return "truncated JPEG (segment header cut)"
        length = int.from_bytes(buf[i + 2 : i + 4], "big")
        if length < 2 or i + 2 + length > end - 2:
            return f"damaged JPEG (segment 0x{marker:02X} runs past the end)"
        i += 2 + length
        if marker != 0xDA:
            continue
        scans += 1
        # entropy-coded data: 0xFF only as FF00 (stuffing), FFD0-D7 (restart) or fill (FF FF), until a marker;
        # one regex search in C instead of a Python step per 0xFF (1 byte in ~300 of the data)
        m = _SCAN_END.search(buf, i, end)
        if m is None:  # no 0xFF followed by a marker byte: the data runs to the end (or ends on a lone 0xFF)
            return "truncated JPEG (scan data cut)"
        k = m.start()
        nxt = buf[k + 1]
        if k == end - 2:
            return None
        if nxt not in _BETWEEN_SCANS:
            return f"damaged JPEG (marker 0x{nxt:02X} inside the image data, offset {k})"
        i = k
    return None if scans else "damaged JPEG (no image data)"


def png_problem(buf: bytes) -> str | None:
    """Why these PNG bytes are not complete and intact (signature, chunk CRCs, IEND); None when they are."""
    if buf[:8] != _PNG_SIGNATURE:
        return "not a PNG (bad signature)"
    i, first = 8, True
    while True:
        if i + 12 > len(buf):
            return "truncated PNG (no IEND chunk)"
        length = int.from_bytes(buf[i : i + 4], "big")
        ctype = buf[i + 4 : i + 8]
        if length > len(buf) - i - 12:
            return f"truncated PNG ({ctype.decode('latin1')!r} chunk cut)"
        crc = int.from_bytes(buf[i + 8 + length : i + 12 + length], "big")
        if zlib.crc32(buf[i + 4 : i + 8 + length]) != crc:
            return f"damaged PNG ({ctype.decode('latin1')!r} chunk fails its CRC)"
        if first and ctype != b"IHDR":
            return "damaged PNG (first chunk is not IHDR)"
        first = False
        if ctype == b"IEND":
            return None
        i += 12 + length


# --- the memory budget: sizes read from headers, checked before anything is decoded ------------------

DEFAULT_MAX_FRAME_PIXELS = 4096 * 4096  # 16.8 Mpx: above every robot camera (and 4K video's 8.3 Mpx)
DEFAULT_MAX_EPISODE_BYTES = 4 << 30  # one episode's arrays materialised at once: 4 GiB
CHUNK_BYTES = 256 << 20  # the decoded frames of one reader chunk (at least one frame)


@dataclass(frozen=True)
class Budget:
    """What one item may claim: pixels per frame and bytes of an episode's arrays held at once."""

    max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS
    max_episode_bytes: int = DEFAULT_MAX_EPISODE_BYTES


def _default_budget() -> Budget:
    gb = os.environ.get("SOFDATA_MAX_EPISODE_GB")
    try:
        return Budget(max_episode_bytes=int(float(gb) * (1 << 30))) if gb else Budget()
    except ValueError:
        raise ConfigError(f"SOFDATA_MAX_EPISODE_GB={gb!r}: expected a number of GiB") from None


_BUDGET: ContextVar[Budget | None] = ContextVar("sofdata_budget", default=None)


def current_budget() -> Budget:
    """The budget of the item being read (``frame_budget``), else the defaults."""
    return _BUDGET.get() or _default_budget()


@contextmanager
def frame_budget(max_frame_pixels: int | None = None, max_episode_bytes: int | None = None) -> Iterator[Budget]:
    """``with frame_budget(max_frame_pixels=...)``: the budget of every check inside the block (this thread
    or task only); None keeps the current value."""
    base = current_budget()
    budget = Budget(int(max_frame_pixels) if max_frame_pixels else base.max_frame_pixels,
                    int(max_episode_bytes) if max_episode_bytes else base.max_episode_bytes)
    token = _BUDGET.set(budget)
    try:
        yield budget
    finally:
        _BUDGET.reset(token)


def parse_pixels(text: str | int) -> int:
    """``--max-frame-pixels``: a pixel count (``16777216``) or a size (``4096x4096``)."""
    value = str(text).strip().lower()
    try:
        n = int(value.split("x")[0]) * int(value.split("x")[1]) if "x" in value else int(value)
    except (ValueError, IndexError):
        raise ConfigError(f"--max-frame-pixels {text!r}: expected a pixel count or HxW, e.g. 4096x4096") from None
    if n < 64:
        raise ConfigError(f"--max-frame-pixels {text!r}: at least 64 pixels")
    return n


def check_pixels(height: int, width: int, what: str = "frame", *, max_pixels: int | None = None) -> None:
    """Refuse a frame whose claimed size is above the budget (BudgetError), before it is decoded."""
    limit = max_pixels or current_budget().max_frame_pixels
    if height <= 0 or width <= 0:
        raise CorruptFrameError(f"{what}: claims a {width}x{height} frame")
    if height * width > limit:
        raise BudgetError.pixels(what, height, width, limit)


def check_bytes(nbytes: int, what: str) -> None:
    """Refuse an array of ``nbytes`` to be held at once above the episode budget (BudgetError)."""
    limit = current_budget().max_episode_bytes
    if nbytes > limit:
        raise BudgetError(f"{what}: claims {nbytes / (1 << 30):.1f} GiB, above the budget of one episode in memory "
                          f"({limit / (1 << 30):.1f} GiB; SOFDATA_MAX_EPISODE_GB raises it); not read")


def check_shape(shape: Sequence[int], itemsize: int, what: str, *, frames: bool = False) -> None:
    """An array's claimed shape (HDF5, zarr, a pickle): ``frames`` (T,H,W[,C]) also checks H x W against
    ``max_frame_pixels``; the whole array against ``max_episode_bytes``."""
    dims = [int(d) for d in shape]
    if frames and len(dims) >= 3:
        check_pixels(dims[1], dims[2], what)
    n = itemsize
    for d in dims:
        n *= max(d, 0)
    check_bytes(n, f"{what} of shape {tuple(dims)}")


def open_video(path, *, max_pixels: int | None = None):
    """``sofdata.media.video.open_video`` within the current budget: how a reader opens a video it decodes."""
    from sofdata.media.video import open_video as _open

    return _open(path, max_pixels=max_pixels or current_budget().max_frame_pixels)


def check_decoded_frames(n: int, stream, what: str) -> None:
    """Refuse to decode ``n`` frames of a PyAV video ``stream`` into memory at once above the episode budget."""
    w, h = stream.codec_context.width, stream.codec_context.height
    check_bytes(int(n) * int(w) * int(h) * 3, f"{what}: {n} frames of {w}x{h}")


def chunk_frames(height: int, width: int, channels: int = 3, most: int = 64) -> int:
    """Frames per reader chunk: ``most``, fewer where that many would pass ``CHUNK_BYTES`` (at least 1)."""
    return max(1, min(most, CHUNK_BYTES // max(1, height * width * channels)))


_SOF = {*range(0xC0, 0xD0)} - {0xC4, 0xC8, 0xCC}


def image_size(buf: bytes) -> tuple[int, int] | None:
    """(height, width) from an encoded image's header without decoding it: JPEG's frame header (SOF0-15,
    found by walking the segments, so a thumbnail inside EXIF is not taken for it), PNG's IHDR, other
    formats through Pillow's lazy open; None when the format is not recognised."""
    if buf[:2] == b"\xff\xd8":
        i = 2
        while i + 4 <= len(buf):
            if buf[i] != 0xFF:
                return None
            marker = buf[i + 1]
            if marker == 0xFF:
                i += 1
                continue
            if 0xD0 <= marker <= 0xD7 or marker == 0x01:
                i += 2
                continue
            if marker in _SOF and i + 9 <= len(buf):
                h, w = struct.unpack(">HH", buf[i + 5 : i + 9])
                return h, w
            i += 2 + int.from_bytes(buf[i + 2 : i + 4], "big")
        return None
    if buf[:8] == _PNG_SIGNATURE and len(buf) >= 24 and buf[12:16] == b"IHDR":
        w, h = struct.unpack(">II", buf[16:24])
        return h, w
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(buf)) as im:  # reads the header only
                w, h = im.size
        return h, w
    except (OSError, ValueError, SyntaxError, EOFError, struct.error, Image.DecompressionBombError):
        return None  # not an image format Pillow knows, damaged, or over Pillow's own bomb limit


def check_encoded_image(buf: bytes) -> None:
    """Raise CorruptFrameError when JPEG/PNG bytes are truncated or damaged (other formats are left to the decoder)."""
    problem = jpeg_problem(buf) if buf[:2] == b"\xff\xd8" else png_problem(buf) if buf[:4] == b"\x89PNG" else None
    if problem:
        raise CorruptFrameError(f"{problem}, {len(buf)} bytes")


# libjpeg / libpng report recoverable damage ("Corrupt JPEG data: bad Huffman code", "Premature end of JPEG
# file", "libpng warning: ...") on stderr and decode anyway; OpenCV offers no hook for them, so the C-level
# stderr is captured around each decode. Other output caught in that window (a progress bar's refresh) is
# passed on unchanged.
_DECODER_WARNING = re.compile(rb"^(Corrupt JPEG data|Premature end of JPEG|Invalid JPEG|Unsupported marker|"
                              rb"Warning:|libpng (warning|error)|JPEG datastream|Bogus|Inconsistent)", re.IGNORECASE)
_capture_lock = threading.Lock()
_capture_file = None
_CAPTURE_KEEP = 1 << 20  # the capture file is emptied once it holds this much (only damaged frames write to it)


def _decode_capturing(buf: np.ndarray, flags: int) -> tuple[np.ndarray | None, str]:
    """cv2.imdecode, with the decoder's stderr warnings returned instead of printed.

    fd 2 points at a temporary file during the decode; what the decode wrote is what lies past the file's
    offset before it (two lseeks per frame; the file is read only when the offset moved, and emptied only
    when it has grown past ``_CAPTURE_KEEP``)."""
    global _capture_file
    with _capture_lock:
        if _capture_file is None:
            _capture_file = tempfile.TemporaryFile()  # noqa: SIM115 - kept open for the process
        try:
            sys.stderr.flush()
        except (AttributeError, ValueError, OSError):
            pass
        fd = _capture_file.fileno()
        start = os.lseek(fd, 0, os.SEEK_END)
        if start > _CAPTURE_KEEP:
            os.ftruncate(fd, 0)
            start = os.lseek(fd, 0, os.SEEK_SET)
        saved = os.dup(2)
        try:
            os.dup2(fd, 2)
            img = cv2.imdecode(buf, flags)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        end = os.lseek(fd, 0, os.SEEK_CUR)
        captured = os.pread(fd, end - start, start) if end > start else b""
    if not captured:
        return img, ""
    warnings, passthrough = [], []
    for line in captured.splitlines(keepends=True):
        (warnings if _DECODER_WARNING.match(line.strip()) else passthrough).append(line)
    if passthrough:
        os.write(2, b"".join(passthrough))
    return img, b" ".join(w.strip() for w in warnings).decode("utf-8", "replace")


def decode_checked(data: bytes | np.ndarray, flags: int, what: str, *, max_pixels: int | None = None) -> np.ndarray:
    """Structural check, size check against the budget (``max_pixels``, else ``current_budget()``), then
    decode; a decoder warning or failure is a CorruptFrameError, a frame over the budget a BudgetError.
    Holds the encoded bytes and one decoded frame."""
    buf = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    raw = data if isinstance(data, bytes) else buf.tobytes()
    check_encoded_image(raw)
    size = image_size(raw)
    if size is None:
        raise CorruptFrameError(f"{what}: not a decodable image ({len(buf)} bytes)")
    check_pixels(*size, what, max_pixels=max_pixels)
    img, warned = _decode_capturing(buf, flags)
    if warned:
        raise CorruptFrameError(f"{what}: damaged image data (decoder: {warned[:160]}), {len(buf)} bytes")
    if img is None:
        raise CorruptFrameError(f"{what}: not a decodable image ({len(buf)} bytes)")
    return img


def check_policy(policy: str) -> str:
    if policy not in CORRUPT_FRAME_POLICIES:
        raise ConfigError(f"--on-corrupt-frame {policy!r}: expected one of {', '.join(CORRUPT_FRAME_POLICIES)}")
    return policy


def decode_with_policy(decode: Callable[[], np.ndarray], where: str, policy: str, index: int,
                       skipped: list[int], warnings: list[str]) -> np.ndarray | None:
    """The one corrupt-frame policy of every image reader: ``decode()`` or, when the frame is damaged or
    undecodable, fail the episode (``fail``) or drop the frame (``skip``: None, the index appended to
    ``skipped`` and a warning naming ``where``)."""
    try:
        return decode()
    except SourceError as err:
        if policy == "skip":
            skipped.append(index)
            warnings.append(f"{where}: {err} (frame skipped)")
            return None
        if isinstance(err, BudgetError):  # said once, without the corrupt-frame advice
            raise BudgetError(f"{where}: {err}") from None
        raise SourceError(f"{where}: {err} (the episode is not ingested; --on-corrupt-frame skip drops such "
                          "frames instead)") from None


def decode_image_bytes(data: bytes, what: str = "image", *, max_pixels: int | None = None) -> np.ndarray:
    """Checked JPEG/PNG bytes (a BridgeData image file, say) -> (H,W,3) uint8 RGB (budget: ``decode_checked``)."""
    img = decode_checked(data, cv2.IMREAD_COLOR, what, max_pixels=max_pixels)
    # BGR -> RGB with OpenCV: 25 us for 256x256, where numpy's reversed-channel copy took 1 ms
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3, "8uc4": 4}
SUPPORTED_RAW = tuple(sorted(_CHANNELS))


def raw_to_rgb(data: bytes | np.ndarray, height: int, width: int, encoding: str, step: int,
               is_bigendian: bool = False) -> np.ndarray:
    """A raw image buffer -> (H,W,3) uint8 RGB. Rows may be padded beyond width*channels."""
    enc = encoding.lower()
    if enc not in _CHANNELS:
        raise SourceError(f"unsupported image encoding {encoding!r} (supported: {', '.join(SUPPORTED_RAW)})")
    ch = _CHANNELS[enc]
    check_pixels(height, width, f"{encoding} image")
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else \
        np.asarray(data, dtype=np.uint8).reshape(-1)
    step = step or width * ch
    if step < width * ch or len(buf) < step * (height - 1) + width * ch:
        raise SourceError(f"image buffer of {len(buf)} bytes too small for {height}x{width} {encoding} step {step}")
    if len(buf) < step * height:  # last row without its padding
        buf = np.concatenate([buf, np.zeros(step * height - len(buf), np.uint8)])
    rows = buf[: step * height].reshape(height, step)[:, : width * ch]
    img = rows.reshape(height, width, ch)
    # is_bigendian only changes multi-byte pixel types; every 8-bit type above reads the same either way.
    del is_bigendian
    if enc in ("rgb8", "8uc3"):
        return np.ascontiguousarray(img)
    if enc == "bgr8":
        return np.ascontiguousarray(img[..., ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(img[..., :3])
    if enc in ("bgra8", "8uc4"):
        return np.ascontiguousarray(img[..., 2::-1])
    return np.repeat(img, 3, axis=2)  # mono8


def compressed_to_rgb(data: bytes | np.ndarray, fmt: str = "", *, max_pixels: int | None = None) -> np.ndarray:
    """JPEG/PNG bytes -> (H,W,3) uint8 RGB; ``fmt`` as ROS or Foxglove write it (budget: ``decode_checked``)."""
    buf = np.frombuffer(bytes(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else data.astype(np.uint8)
    f = fmt.lower()
    if any(x in f for x in ("16uc1", "32fc1", "compresseddepth")):
        raise SourceError(f"unsupported compressed image format {fmt!r} (depth); expected a colour jpeg or png")
    img = decode_checked(buf, cv2.IMREAD_UNCHANGED, f"compressed image (format {fmt!r})", max_pixels=max_pixels)
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        raise SourceError(f"compressed image of dtype {img.dtype} ({fmt!r}); expected 8-bit colour")
    if img.shape[2] == 4:
        img = img[..., :3]
    # OpenCV decodes to BGR. ROS' "rgb8; jpeg compressed bgr8" says the encoder was given BGR, which is
    # what decoding returns: in every case BGR->RGB gives the true colours.
    return np.ascontiguousarray(img[..., ::-1])


def is_image_type(msgtype: str) -> bool:
    t = msgtype.replace("/msg/", "/")
    return t in ("sensor_msgs/Image", "sensor_msgs/CompressedImage", "foxglove.RawImage",
                 "foxglove.CompressedImage", "foxglove/RawImage", "foxglove/CompressedImage")


def ros_compressed_bytes(msgtype: str, msg) -> bytes | None:
    """The JPEG/PNG bytes of a ``CompressedImage`` message (kept as they are by the store), else None."""
    if msgtype.replace("/msg/", "/") != "sensor_msgs/CompressedImage":
        return None
    data = msg.data
    return data.tobytes() if isinstance(data, np.ndarray) else bytes(data)


def ros_message_to_rgb(msgtype: str, msg) -> np.ndarray:
    """A deserialized ROS (1 or 2) image message -> RGB."""
    t = msgtype.replace("/msg/", "/")
    if t == "sensor_msgs/Image":
        return raw_to_rgb(msg.data, int(msg.height), int(msg.width), str(msg.encoding), int(msg.step),
                          bool(msg.is_bigendian))
    if t == "sensor_msgs/CompressedImage":
        return compressed_to_rgb(msg.data, str(msg.format))
    raise SourceError(f"{msgtype} is not an image message type")
