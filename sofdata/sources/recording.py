"""What every robot recording reader shares: a stream of image messages becomes episodes.

Readers (``rosbag``, ``mcap``) turn a file into a time-ordered stream of
``ImageMessage`` (timestamp + a thunk that decodes the frame) and a list of
``ActionSample``. This module splits the stream at gaps (``--split-gap-s``),
resamples to ``--fps``, decodes frames in chunks (memory stays bounded by a
chunk -- 32 frames, fewer past ``images.CHUNK_BYTES`` -- with the chunk's encoded bytes and one message,
whatever the recording size; each frame's size is checked against ``--max-frame-pixels`` before it is
decoded) and aligns actions to frames by nearest
timestamp, recording the tolerance that was needed.

Corrupt frames follow the one policy of ``images.decode_with_policy``
(``--on-corrupt-frame``): ``fail`` (default) fails the episode with one line
naming the message; ``skip`` drops the frame, records the message indices it
skipped (``extra.skipped_frames``) and the ingest prints a warning for each. A
recording where every frame is corrupt is an error.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from sofdata.errors import SourceError
from sofdata.sources.base import EpisodeRecord
from sofdata.sources.images import CHUNK_BYTES, decode_with_policy
from sofdata.store.frame_codec import EncodedFrames

CHUNK = 32


@dataclass
class ImageMessage:
    t: float  # seconds (absolute)
    time_source: str  # "header" or "log"
    index: int  # message index in the topic, for error messages
    decode: Callable[[], np.ndarray]  # -> (H,W,3) uint8 RGB
    # The message's JPEG/PNG bytes when it is a compressed image (kept as they are by the store), else None.
    encoded: Callable[[], bytes | None] | None = None


@dataclass
class ActionSample:
    t: float
    values: np.ndarray


def align_actions(frame_t: np.ndarray, samples: list[ActionSample]) -> tuple[np.ndarray, dict]:
    """Nearest action sample for every frame -> ((T,A) float32, alignment facts)."""
    ts = np.array([s.t for s in samples])
    order = np.argsort(ts)
    ts = ts[order]
    values = np.stack([samples[i].values for i in order]).astype(np.float32)
    pos = np.clip(np.searchsorted(ts, frame_t), 1, len(ts) - 1) if len(ts) > 1 else np.zeros(len(frame_t), int)
    if len(ts) > 1:
        left_closer = np.abs(frame_t - ts[pos - 1]) <= np.abs(ts[pos] - frame_t)
        pos = np.where(left_closer, pos - 1, pos)
    dt = np.abs(ts[pos] - frame_t)
    return values[pos], {"action_alignment": "nearest", "action_max_dt_s": float(dt.max()),
                         "action_median_dt_s": float(np.median(dt)), "action_samples": int(len(ts))}


def split_stream(messages: Iterator[ImageMessage], split_gap_s: float | None) -> Iterator[Iterator[ImageMessage]]:
    """One sub-iterator per episode (split where consecutive stamps are more than ``split_gap_s`` apart).

    An episode the consumer does not read (already in the store) is drained before the next one.
    """
    it = iter(messages)
    head = next(it, None)
    while head is not None:
        after_gap: list[ImageMessage] = []

        def episode(first: ImageMessage = head) -> Iterator[ImageMessage]:
            last = first.t
            yield first
            for msg in it:
                if split_gap_s is not None and msg.t - last > split_gap_s:
                    after_gap.append(msg)
                    return
                last = msg.t
                yield msg

        ep = episode()
        yield ep
        for _ in ep:
            pass
        head = after_gap[0] if after_gap else None


def resample(messages: Iterator[ImageMessage], fps: float | None) -> Iterator[ImageMessage]:
    """Keep the first message at or after each 1/fps tick (all messages when fps is None)."""
    next_tick = None
    for msg in messages:
        if fps is not None:
            if next_tick is not None and msg.t < next_tick - 1e-9:
                continue
            next_tick = (msg.t if next_tick is None else next_tick) + 1.0 / fps
        yield msg


def recording_records(
    messages: Iterator[ImageMessage], *, fps: float | None, split_gap_s: float | None, language: str,
    actions: Callable[[], list[ActionSample]] | None, camera: str, extra: dict, on_corrupt_frame: str = "fail",
) -> Iterator[EpisodeRecord]:
    """Episodes of one recording as lazily decoded records."""
    for k, ep_msgs in enumerate(split_stream(messages, split_gap_s)):
        record = EpisodeRecord(key=f"ep{k:03d}" if split_gap_s is not None else "", chunks=iter(()),
                               language=language, task=language, fps=fps, camera=camera, extra=dict(extra))
        record.chunks = _chunks(resample(ep_msgs, fps), record, on_corrupt_frame)
        if actions is not None:
            record.finish = _action_finisher(actions)
        yield record


def _chunks(messages: Iterator[ImageMessage], record: EpisodeRecord,
            on_corrupt_frame: str = "fail") -> Iterator[tuple[np.ndarray, np.ndarray]]:
    frames: list[np.ndarray] = []
    encoded: list[bytes | None] = []
    stamps: list[float] = []
    skipped: list[int] = []
    t0 = None
    sources = set()
    decoded = held = 0
    for msg in messages:
        img = decode_with_policy(msg.decode, f"message {msg.index} at t={msg.t:.3f}s", on_corrupt_frame,
                                 msg.index, skipped, record.warnings)
        if img is None:
            continue
        if frames and img.shape != frames[0].shape:
            raise SourceError(f"message {msg.index}: frame size changed from {frames[0].shape} to {img.shape}")
        t0 = msg.t if t0 is None else t0
        sources.add(msg.time_source)
        frames.append(img)
        encoded.append(msg.encoded() if msg.encoded is not None else None)
        stamps.append(msg.t - t0)
        decoded += 1
        held += img.nbytes
        if len(frames) == CHUNK or held >= CHUNK_BYTES:
            yield _with_bytes(frames, encoded), np.array(stamps)
            frames, encoded, stamps, held = [], [], [], 0
    if frames:
        yield _with_bytes(frames, encoded), np.array(stamps)
    if decoded == 0:
        raise SourceError("no decodable image in this recording" + (f" ({len(skipped)} corrupt)" if skipped else ""))
    record.extra.update({"start_time_s": t0, "time_source": "/".join(sorted(sources)), "skipped_frames": skipped})


def _with_bytes(frames: list[np.ndarray], encoded: list[bytes | None]) -> np.ndarray:
    """Stacked frames, carrying their compressed bytes when every frame of the chunk has them."""
    stacked = np.stack(frames)
    if all(e is not None for e in encoded):
        return EncodedFrames.wrap(stacked, encoded)  # type: ignore[arg-type]
    return stacked


def _action_finisher(load: Callable[[], list[ActionSample]]):
    def finish(record: EpisodeRecord, frame_times: np.ndarray) -> None:
        samples = load()
        if not samples:
            raise SourceError("the action topic has no messages")
        absolute = frame_times + record.extra["start_time_s"]
        record.actions, facts = align_actions(absolute, samples)
        record.extra.update(facts)

    return finish
