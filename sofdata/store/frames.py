"""Frame-array helpers every stage shares: frame sizes (``parse_hw``), resizing frames, padded time windows."""

from __future__ import annotations

import cv2
import numpy as np

from sofdata.errors import SofdataError


def as_hw(size: int | tuple[int, int] | None) -> tuple[int, int] | None:
    """A frame size given as h = w, (h, w) or None, as (h, w) or None."""
    if size is None:
        return None
    return (int(size), int(size)) if isinstance(size, int) else (int(size[0]), int(size[1]))


def resize_frames(frames: np.ndarray, size: int | tuple[int, int] | None) -> np.ndarray:
    """(T,H,W,3) -> (T,h,w,3) with INTER_AREA; ``size`` is h = w, (h, w), or None (unchanged)."""
    if size is None:
        return frames
    h, w = as_hw(size)
    if frames.shape[1:3] == (h, w):
        return frames
    return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])


def take_padded(x: np.ndarray, start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """x[start:start+n] padded past the end by repeating the last row, and the (n,) validity mask."""
    idx = start + np.arange(n)
    return x[np.minimum(idx, len(x) - 1)], idx < len(x)


def parse_hw(text: str | None) -> tuple[int, int] | None:
    """'128x160' -> (128, 160); '128' -> (128, 128)."""
    if not text:
        return None
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError as err:
        raise SofdataError(f"size {text!r}: expected HxW such as 128x128") from err
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) <= 0:
        raise SofdataError(f"size {text!r}: expected HxW such as 128x128")
    return parts[0], parts[1]
