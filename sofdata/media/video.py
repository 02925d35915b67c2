"""Opening videos for decoding within the memory budget, and writing rollout and visualisation videos
(mp4 with PyAV, GIF with Pillow).

``open_video`` is how every reader opens a video it decodes (plain videos, LeRobot; through
``sofdata.sources.images.open_video``, which passes the current budget): FFmpeg's own
``max_pixels`` option is given to the stream probe (``avformat_find_stream_info`` decodes a frame to
learn the stream's parameters) and to the decoder, so a frame above ``--max-frame-pixels`` is refused by
FFmpeg before its buffer is allocated, whatever the container claims; the claimed size is read from
the stream parameters (or from FFmpeg's refusal) and named in one line. A stream claiming more frames
than the file has bytes is refused too.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import av
import av.logging
import numpy as np

from sofdata.errors import BudgetError, SourceError

_REFUSED_SIZE = re.compile(r"Picture size (\d+)x(\d+)")


def open_video(path: Path | str, *, max_pixels: int):
    """``av.open`` for decoding frames of at most ``max_pixels`` (readers pass their budget's: ``open_video`` of
    ``sofdata.sources.images``).

    Raises BudgetError naming the claimed size when a video stream's frames are above the budget, and
    SourceError when a stream claims more frames than the file has bytes; FFmpeg errors of opening are
    the caller's (as with ``av.open``). The decoder of every stream keeps the limit (a frame larger than
    the stream claimed fails to decode instead of being allocated).
    """
    path = Path(path)
    limit = int(max_pixels)
    # FFmpeg's own backstop, for a frame larger than its stream claims: with slack, as decoders check
    # their padded, aligned sizes (a 24x16 ffv1 frame counts as more than 384 pixels there)
    options = {"max_pixels": str(2 * limit + (1 << 20))}
    level, skip = av.logging.get_level(), av.logging.get_skip_repeated()
    av.logging.set_level(av.logging.ERROR)
    av.logging.set_skip_repeated(False)  # the same refusal for the next file must be seen too
    try:
        with av.logging.Capture() as logs:
            container = av.open(str(path), stream_options=[options] * 32)
    finally:
        av.logging.set_level(level)
        av.logging.set_skip_repeated(skip)
    try:
        nbytes = path.stat().st_size
        for stream in container.streams.video:
            ctx = stream.codec_context
            w, h = ctx.width, ctx.height
            if not (w and h):  # the probe was refused: FFmpeg named the size it refused
                refused = next((m for _lvl, _name, msg in logs if (m := _REFUSED_SIZE.search(str(msg)))), None)
                if refused:
                    w, h = int(refused.group(1)), int(refused.group(2))
            if w and h and w * h > limit:
                raise BudgetError.pixels(f"{path}: video stream {stream.index}", h, w, limit)
            if stream.frames and stream.frames > nbytes:
                raise SourceError(f"{path}: video stream {stream.index} claims {stream.frames} frames in a file of "
                                  f"{nbytes} bytes (damaged header)")
            ctx.options = dict(options)
    except BaseException:
        container.close()
        raise
    return container




def write_video(path: Path, frames: Sequence[np.ndarray], fps: float = 10) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError("no frames to write")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
        return path
    h, w = frames[0].shape[:2]
    h2, w2 = h + h % 2, w + w % 2  # yuv420p needs even sides
    with av.open(str(path), "w") as c:
        stream = c.add_stream("libx264", rate=round(fps))
        stream.width, stream.height, stream.pix_fmt = w2, h2, "yuv420p"
        for f in frames:
            if (h2, w2) != f.shape[:2]:
                f = np.pad(f, ((0, h2 - h), (0, w2 - w), (0, 0)), mode="edge")
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                c.mux(packet)
        for packet in stream.encode():
            c.mux(packet)
    return path
