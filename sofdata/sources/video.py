"""Plain video files (mp4, avi, webm, mkv, mov) decoded with PyAV, streamed in chunks.

Held in memory at once: FFmpeg's decoded frame and one chunk of RGB frames (``CHUNK`` frames, fewer
where they would pass ``images.CHUNK_BYTES``); frames above ``--max-frame-pixels`` are refused by
``open_video`` before any is decoded."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np

from sofdata.errors import SourceError
from sofdata.sources.base import EpisodeRecord, FileSource, Unit, expand_paths, file_unit, register
from sofdata.sources.images import open_video

VIDEO_SUFFIXES = (".mp4", ".avi", ".webm", ".mkv", ".mov", ".m4v")
CHUNK = 32
# Video codecs that reproduce frames exactly: their frames are stored losslessly by default.
LOSSLESS_CODECS = {"ffv1", "huffyuv", "ffvhuff", "png", "rawvideo", "utvideo", "magicyuv", "qtrle", "apng"}


class VideoSource(FileSource):
    name = "video"

    def __init__(self, language: str = "", fps: float | None = None) -> None:
        if fps is not None and fps <= 0:
            raise SourceError(f"--fps must be positive, got {fps}")
        self.language = language
        self.fps = fps

    def units(self, paths: list[Path]) -> list[Unit]:
        return [file_unit(self.name, p) for p in expand_paths(paths, VIDEO_SUFFIXES)]

    def read(self, unit: Unit) -> Iterator[EpisodeRecord]:
        path = Path(unit.path)
        try:
            container = open_video(path)
        except (av.error.FFmpegError, OSError) as err:
            raise SourceError(f"cannot open as video ({err})") from err
        if not container.streams.video:
            container.close()
            raise SourceError("no video stream")
        stream = container.streams.video[0]
        native_fps = float(stream.average_rate) if stream.average_rate else None
        yield EpisodeRecord(
            key="",
            chunks=self._chunks(container, stream, path),
            language=self.language,
            fps=self.fps or native_fps,
            task=self.language,
            extra={"native_fps": native_fps, "codec": stream.codec_context.name},
            lossy_source=stream.codec_context.name not in LOSSLESS_CODECS,
        )

    def _chunks(self, container, stream, path: Path) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        from sofdata.sources.images import chunk_frames

        per_chunk = chunk_frames(stream.codec_context.height or 1, stream.codec_context.width or 1, 3, CHUNK)
        frames: list[np.ndarray] = []
        stamps: list[float] = []
        next_tick = None
        t0 = None
        try:
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else len(stamps)
                t0 = t if t0 is None else t0
                t -= t0
                if self.fps is not None:
                    if next_tick is not None and t < next_tick - 1e-6:
                        continue
                    next_tick = (0.0 if next_tick is None else next_tick) + 1.0 / self.fps
                frames.append(frame.to_ndarray(format="rgb24"))
                stamps.append(t)
                if len(frames) >= per_chunk:
                    yield np.stack(frames), np.array(stamps)
                    frames, stamps = [], []
        except av.error.FFmpegError as err:
            raise SourceError(f"decode error after {len(stamps)} frames of this chunk ({err})") from err
        finally:
            container.close()
        if frames:
            yield np.stack(frames), np.array(stamps)


register("video")(VideoSource)
