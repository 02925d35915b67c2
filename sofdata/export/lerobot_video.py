"""MP4 writing for the LeRobot export (PyAV): many episodes end to end in one file, one frame per 1/fps."""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

CODECS = {"h264": "libx264", "av1": "libsvtav1"}


class VideoWriter:
    """Encodes RGB frames at a constant rate; frame i gets pts i in a 1/fps time base."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int], codec: str, crf: int, gop: int,
                 pix_fmt: str = "yuv420p") -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if codec == "av1":
            os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config per file otherwise
        self.path = path
        self.container = av.open(str(path), "w")
        rate = Fraction(fps).limit_denominator(1001)
        self.stream = self.container.add_stream(CODECS[codec], rate=rate)
        self.stream.height, self.stream.width = size
        self.stream.pix_fmt = pix_fmt
        self.stream.codec_context.time_base = 1 / rate
        # LeRobot decodes by timestamp and seeks to the nearest keyframe first: a short GOP keeps that cheap.
        self.stream.options = {"crf": str(crf), "g": str(gop)}
        self.frames = 0

    def write(self, frames: np.ndarray) -> None:
        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = self.frames
            self.frames += 1
            for packet in self.stream.encode(vf):
                self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()

    def abort(self) -> None:
        try:
            self.container.close()
        except (av.error.FFmpegError, OSError, ValueError):
            pass


def fit_frames(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(t,h,w,3) -> (t,H,W,3): edge padding when only the rounding to even sizes differs, else INTER_AREA."""
    h, w = frames.shape[1:3]
    big_h, big_w = size
    if (h, w) == (big_h, big_w):
        return frames
    if 0 <= big_h - h <= 1 and 0 <= big_w - w <= 1:
        return np.pad(frames, ((0, 0), (0, big_h - h), (0, big_w - w), (0, 0)), mode="edge")
    return np.stack([cv2.resize(f, (big_w, big_h), interpolation=cv2.INTER_AREA) for f in frames])


def even_size(height: int, width: int) -> tuple[int, int]:
    """yuv420p needs even sizes: odd ones are padded by one edge row or column."""
    return height + height % 2, width + width % 2
