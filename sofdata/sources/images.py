"""Decoding robot image messages to upright RGB uint8 (H,W,3).

Covers ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, with row
padding via ``step`` and ``is_bigendian``), ``sensor_msgs/CompressedImage``
(jpeg/png, including format strings such as ``"rgb8; jpeg compressed bgr8"``)
and the Foxglove ``RawImage`` / ``CompressedImage`` schemas.
"""

from __future__ import annotations

import cv2
import numpy as np

from sofdata.errors import SourceError

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3, "8uc4": 4}
SUPPORTED_RAW = tuple(sorted(_CHANNELS))


def raw_to_rgb(data: bytes | np.ndarray, height: int, width: int, encoding: str, step: int,
               is_bigendian: bool = False) -> np.ndarray:
    """A raw image buffer -> (H,W,3) uint8 RGB. Rows may be padded beyond width*channels."""
    enc = encoding.lower()
    if enc not in _CHANNELS:
        raise SourceError(f"unsupported image encoding {encoding!r} (supported: {', '.join(SUPPORTED_RAW)})")
    ch = _CHANNELS[enc]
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


def compressed_to_rgb(data: bytes | np.ndarray, fmt: str = "") -> np.ndarray:
    """JPEG/PNG bytes -> (H,W,3) uint8 RGB; ``fmt`` as ROS or Foxglove write it."""
    buf = np.frombuffer(bytes(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else data.astype(np.uint8)
    f = fmt.lower()
    if any(x in f for x in ("16uc1", "32fc1", "compresseddepth")):
        raise SourceError(f"unsupported compressed image format {fmt!r} (depth); expected a colour jpeg or png")
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SourceError(f"corrupt or unsupported compressed image (format {fmt!r}, {len(buf)} bytes)")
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
