"""The flow stage: forward flow of every episode, written back to the store as a named version.

The in-process stage is a pipeline across episodes (``run_pipeline``): a pool of
reader threads reads, decodes and resizes the frames of the next episodes, each
frame chunk once; the calling thread only feeds the estimator, batch after
batch, whatever episode they belong to; one writer thread behind a bounded
queue encodes the flow and writes it, committing each episode with one atomic
rename when its last batch is written. Memory is bounded by the queue depths
(a few batches), whatever the episode or store size. A failure while reading,
estimating or writing one episode discards that episode's staging folder and
the others go on. ``compute_episode_flow`` is the one-episode form (Dask tasks).

Flow is stored as ``fixed16`` (int16 fixed point, 1/64 px steps, at most
0.0078 px off, the default) or ``float16`` (the encoding of versions made
before it); the measured storage error is kept in each episode's lineage.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields
from functools import partial
from typing import Any

import cv2
import numpy as np

from sofdata.errors import ConfigError, ProductError, is_item_error, item_error
from sofdata.flow.base import (
    Estimator,
    estimator_options,
    load_estimator,
    needs_gpu,
    resolve_estimator,
    worker_options,
)
from sofdata.store import Episode, Store, layout, open_store
from sofdata.store.frames import resize_frames
from sofdata.store.layout import FLOW, FLOW_CHUNK_T, FLOW_INDEX
from sofdata.store.lineage import code_version, config_hash, is_current, upstream
from sofdata.store.stages import StageReport, run_episodes
from sofdata.store.writers import writing

log = logging.getLogger(__name__)

FLOAT16_MAX = 65504.0
ENCODINGS = ("fixed16", "float16")
# An episode's error fails that episode (one line) and the run goes on: the rule of errors.isolate
# (every Exception but MemoryError); interrupts and MemoryError end the run.
STAGE_ERRORS = (Exception,)


@dataclass(frozen=True)
class FlowConfig:
    """What defines a flow version: estimator, its options, resize, stride and gap.

    ``stride``: a pair starts every ``stride`` frames; ``gap``: frames between the two frames of a
    pair (default: the stride). ``gap=k, stride=1`` gives one flow per frame, each spanning k frames:
    k times the motion of consecutive frames of a high-rate video, against the same estimator noise.
    """

    estimator: str = "dis"
    options: dict[str, Any] = field(default_factory=dict)
    size_hw: tuple[int, int] | None = None
    stride: int = 1
    batch: int | None = None
    gap: int | None = None
    # Or the gap as a time: k = round(gap_seconds * fps) frames (at least 1), per episode, so one setting
    # gives comparable motion per flow field for an 80 Hz simulator and a 5 Hz real dataset.
    gap_seconds: float | None = None
    encoding: str = "fixed16"

    @classmethod
    def from_record(cls, config: dict[str, Any]) -> FlowConfig:
        """The config a flow version's record holds (``prepare_version``), e.g. to compute the same
        flow version on other data."""
        known = {f.name for f in fields(cls)}
        cfg = {k: v for k, v in config.items() if k in known}
        if cfg.get("size_hw") is not None:
            cfg["size_hw"] = tuple(cfg["size_hw"])
        return cls(**cfg)

    def __post_init__(self) -> None:
        if self.encoding not in ENCODINGS:
            raise ConfigError(f"flow encoding {self.encoding!r}: expected one of {', '.join(ENCODINGS)}")
        if self.gap is not None and self.gap_seconds is not None:
            raise ConfigError("give --gap or --gap-seconds, not both")
        if self.gap_seconds is not None and self.gap_seconds <= 0:
            raise ConfigError(f"--gap-seconds must be > 0, got {self.gap_seconds}")
        if self.stride < 1:
            raise ConfigError(f"--stride must be >= 1, got {self.stride}")
        if self.gap is not None and self.gap < 1:
            raise ConfigError(f"--gap must be >= 1, got {self.gap}")
        if self.batch is not None and self.batch < 1:
            raise ConfigError(f"--batch must be >= 1, got {self.batch}")

    @property
    def frame_gap(self) -> int:
        return self.gap or self.stride

    def gap_for(self, ep: Episode) -> int:
        """The frame gap of ``ep``'s pairs: from ``gap_seconds`` and its fps when set (no fps: 1 frame)."""
        return self.gap_at(ep.fps)

    def gap_at(self, fps: float | None) -> int:
        """The frame gap of pairs in a video of ``fps`` frames a second (``gap_seconds`` without fps: 1 frame)."""
        if self.gap_seconds is None:
            return self.frame_gap
        return max(1, int(round(self.gap_seconds * float(fps)))) if fps else 1

    def identity(self) -> dict[str, Any]:
        """The fields that change the numbers (batch size and device do not)."""
        opts = {k: v for k, v in self.options.items() if k not in ("device", "threads", "weights", "backend")}
        ident = {"estimator": self.estimator, "options": opts, "size_hw": self.size_hw, "stride": self.stride}
        if self.frame_gap != self.stride:  # only then: versions made before the option keep their hash
            ident["gap"] = self.frame_gap
        if self.gap_seconds is not None:
            ident["gap_seconds"] = self.gap_seconds
        if self.encoding != "float16":  # versions made before encodings existed keep their hash
            ident["encoding"] = self.encoding
        return ident

    def default_name(self, record: dict[str, Any]) -> str:
        parts = [self.estimator]
        params = record.get("params", {})
        if "preset" in params:
            parts.append(params["preset"])
        if record.get("weights_sha256"):
            parts.append(record["weights_sha256"][:8])
        if params.get("precision", "fp32") != "fp32":
            parts.append(params["precision"])
        if self.size_hw:
            parts.append(f"{self.size_hw[0]}x{self.size_hw[1]}")
        if self.stride != 1:
            parts.append(f"s{self.stride}")
        if self.frame_gap != self.stride:
            parts.append(f"g{self.frame_gap}")
        if self.gap_seconds is not None:
            parts.append(f"g{self.gap_seconds:g}s")
        return "-".join(parts)

    @classmethod
    def from_options(cls, estimator: str = "auto", *, preset: str | None = None, weights: Any = None,
                     device: str = "auto", precision: str = "fp32", channels_last: bool = False,
                     size_hw: tuple[int, int] | None = None, stride: int = 1, batch: int | None = None,
                     gap: int | None = None, gap_seconds: float | None = None, encoding: str = "fixed16",
                     backend: str | None = None) -> FlowConfig:
        """The config from user-facing options (CLI and pipeline files alike); ``auto`` is resolved here."""
        name = resolve_estimator(estimator)
        return cls(name, estimator_options(name, preset, weights, device, precision, channels_last, backend),
                   size_hw, stride, batch, gap, gap_seconds, encoding)


@dataclass
class FlowReport(StageReport):
    pairs: int = 0


def to_float16(flow: np.ndarray) -> np.ndarray:
    """(B,H,W,2) flow clipped to the float16 range and converted, bit-identical to numpy's astype.

    OpenCV's vectorised conversion (an arithmetic op with a CV_16F output) rounds to
    nearest even like numpy but took 2.0 ms instead of 7.3 ms per 4 MB here.
    """
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    if not flow.flags.writeable:
        flow = flow.copy()
    np.clip(flow, -FLOAT16_MAX, FLOAT16_MAX, out=flow)
    half = cv2.multiply(flow.reshape(-1, flow.shape[-2] * flow.shape[-1]), 1.0, dtype=cv2.CV_16F)
    return np.asarray(half).reshape(flow.shape)


def max_abs(flow: np.ndarray) -> float:
    """max |flow| in one vectorised pass (NaN-free estimator output)."""
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    return float(cv2.norm(flow.reshape(-1, flow.shape[-2] * flow.shape[-1]), cv2.NORM_INF)) if flow.size else 0.0


def fixed16_rows(flow: np.ndarray, peak: float) -> tuple[np.ndarray, int]:
    """(B,H,W,2) int16 round(flow * FLOW_FIXED_SCALE), half to even like numpy's around, clipped to
    +-FLOW_FIXED_LIMIT px (one OpenCV pass), and the number of values clipped."""
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    clipped = 0
    if peak > layout.FLOW_FIXED_LIMIT:
        clipped = int(np.count_nonzero(np.abs(flow) > layout.FLOW_FIXED_LIMIT))
        flow = np.clip(flow, -layout.FLOW_FIXED_LIMIT, layout.FLOW_FIXED_LIMIT)
    fixed = cv2.multiply(flow.reshape(-1, flow.shape[-2] * flow.shape[-1]), float(layout.FLOW_FIXED_SCALE),
                         dtype=cv2.CV_16S)
    return np.asarray(fixed).reshape(flow.shape), clipped


def storage_record(encoding: str, peak: float, clipped: int) -> dict[str, Any]:
    """What storing the flow cost in accuracy, in px: the bound of the rounding error given the largest
    |flow| of the episode (plus the excess of clipped values), kept in each episode's lineage."""
    if encoding == "fixed16":
        bound = 0.5 / layout.FLOW_FIXED_SCALE
        excess = max(0.0, peak - layout.FLOW_FIXED_LIMIT)
        return {"encoding": "fixed16", "scale": layout.FLOW_FIXED_SCALE, "dtype_stored": "int16",
                "max_abs_flow_px": round(peak, 4), "clipped_values": clipped,
                "max_abs_error_px": max(bound, excess)}
    # float16: half an ulp at the largest magnitude (relative 2^-11), exact below 2^-14 steps
    excess = max(0.0, peak - FLOAT16_MAX)
    return {"encoding": "float16", "dtype_stored": "float16", "max_abs_flow_px": round(peak, 4),
            "clipped_values": None if not excess else "some", "max_abs_error_px": max(min(peak, FLOAT16_MAX) * 2.0**-11, excess)}


def frame_pairs(num_frames: int, stride: int, gap: int | None = None) -> np.ndarray:
    """(T',2) int32 frame index pairs (t, t+gap) for t = 0, stride, 2*stride, ... (gap defaults to stride)."""
    gap = gap or stride
    starts = np.arange(0, num_frames - gap, stride, dtype=np.int32)
    return np.stack([starts, starts + gap], 1) if len(starts) else np.zeros((0, 2), np.int32)


def _prefetch(iterator: Iterator[Any], depth: int = 2) -> Iterator[Any]:
    """Run ``iterator`` in a background thread, keeping up to ``depth`` items ready."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()

    def work() -> None:
        try:
            for item in iterator:
                q.put(item)
        except BaseException as err:  # re-raised in the consumer
            q.put(err)
        q.put(done)

    threading.Thread(target=work, daemon=True).start()
    while True:
        item = q.get()
        if item is done:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


class _FrameWindow:
    """The frames of one episode for batches that move forward through it: read in whole frame chunks
    and resized once each (batch edges no longer decode a chunk twice)."""

    def __init__(self, ep: Episode, size_hw: tuple[int, int] | None, chunk: int = layout.FRAME_CHUNK_T) -> None:
        self.ep, self.size_hw, self.chunk = ep, size_hw, chunk
        self.start = 0
        self.buf: np.ndarray | None = None

    def get(self, lo: int, hi: int) -> np.ndarray:
        """Frames lo..hi-1; ``lo`` never goes back."""
        if self.buf is not None and lo > self.start:
            drop = min(lo - self.start, len(self.buf))
            self.buf, self.start = self.buf[drop:], self.start + drop
        if self.buf is None or not len(self.buf):
            self.buf, self.start = None, lo
        end = self.start + (0 if self.buf is None else len(self.buf))
        if hi > end:
            stop = max(hi, min(self.ep.num_frames, -(-hi // self.chunk) * self.chunk))
            new = resize_frames(self.ep.frames(end, stop), self.size_hw)
            self.buf = new if self.buf is None else np.concatenate([self.buf, new])
        assert self.buf is not None
        return self.buf[lo - self.start : hi - self.start]


def _episode_batches(ep: Episode, config: FlowConfig, batch: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield (frames_a, frames_b) batches of the episode's pairs (t, t+gap) (views: every frame is read,
    decoded and resized once)."""
    gap = config.gap_for(ep)
    pairs = frame_pairs(ep.num_frames, config.stride, gap)
    window = _FrameWindow(ep, config.size_hw)
    s = config.stride
    for i in range(0, len(pairs), batch):
        n = min(batch, len(pairs) - i)
        lo = int(pairs[i, 0])
        span = (n - 1) * s + 1  # frames from the first to the last pair start
        frames = window.get(lo, lo + span - 1 + gap + 1)
        yield frames[0:span:s], frames[gap : gap + span : s]


def lineage_for(ep: Episode, version: str, config: FlowConfig, record: dict[str, Any],
                storage: dict[str, Any] | None = None) -> dict[str, Any]:
    out = {
        "kind": FLOW,
        "version": version,
        "config_hash": config_hash(config.identity()),
        "stride": config.stride,
        "gap": config.gap_for(ep),
        "estimator": record,
        **upstream(ep, FLOW),
        "size_hw": list(config.size_hw) if config.size_hw else [ep.height, ep.width],
        "resized": config.size_hw is not None and tuple(config.size_hw) != (ep.height, ep.width),
        "source_fingerprint": ep.meta.get("source_fingerprint"),
        "code_version": code_version(),
    }
    if storage is not None:
        out["storage"] = storage
    return out


def is_done(ep: Episode, version: str, config: FlowConfig) -> bool:
    """Complete AND made from the current frames with the same configuration."""
    return is_current(ep, FLOW, version, config_hash(config.identity()))


def fit_batch(estimator: Estimator, config: FlowConfig, ep: Episode) -> None:
    """GPU estimators without a --batch: the largest batch that fits on this process's device, probed once
    per estimator on ``ep``'s frame size. Where the episodes are computed (in-process or on a worker)."""
    if config.batch is None and hasattr(estimator, "probe_batch") and getattr(estimator, "auto_batch", None) is None:
        h, w = config.size_hw or (ep.height, ep.width)
        estimator.auto_batch = estimator.probe_batch(h, w)


def batch_size(config: FlowConfig, estimator: Estimator) -> int:
    return config.batch or getattr(estimator, "auto_batch", None) or estimator.default_batch


class _EpisodeOutput:
    """The staged flow product of one episode, fed batch by batch and written in whole chunks (no chunk is
    ever read back and rewritten). Only ever used by one thread: one writer per array."""

    def __init__(self, store: Store, ep: Episode, version: str, config: FlowConfig, pairs: np.ndarray) -> None:
        self.ep, self.config, self.pairs = ep, config, pairs
        h, w = config.size_hw or (ep.height, ep.width)
        self.writer = store.product_writer(ep.id, FLOW, version)
        try:
            if config.encoding == "fixed16":
                self.writer.create(FLOW, (len(pairs), h, w, 2), "int16", fixed_scale=layout.FLOW_FIXED_SCALE)
            else:
                self.writer.create(FLOW, (len(pairs), h, w, 2), "float16")
        except BaseException:
            self.writer.abort()
            raise
        self.pending: list[np.ndarray] = []
        self.row = 0
        self.peak = 0.0
        self.clipped = 0

    def add(self, flow: np.ndarray) -> None:
        peak = max_abs(flow)
        self.peak = max(self.peak, peak)
        if self.config.encoding == "fixed16":
            rows, clipped = fixed16_rows(flow, peak)
            self.clipped += clipped
        else:
            rows = to_float16(flow)
        self.pending.append(rows)
        if sum(len(p) for p in self.pending) >= FLOW_CHUNK_T:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        if not self.pending:
            return
        block = self.pending[0] if len(self.pending) == 1 else np.concatenate(self.pending)
        keep = len(block) if final else len(block) - len(block) % FLOW_CHUNK_T
        if keep:
            self.writer.write_rows(FLOW, self.row, block[:keep])
            self.row += keep
        self.pending = [block[keep:]] if keep < len(block) else []

    def commit(self, record: dict[str, Any], version: str) -> int:
        self._flush(final=True)
        if self.row != len(self.pairs):
            raise ProductError(f"episode {self.ep.id}: {self.row} flow fields for {len(self.pairs)} pairs")
        self.writer.write(FLOW_INDEX, self.pairs)
        storage = storage_record(self.config.encoding, self.peak, self.clipped)
        self.writer.commit(lineage_for(self.ep, version, self.config, record, storage), overwrite=True)
        return len(self.pairs)

    def abort(self) -> None:
        self.writer.abort()


def _pairs_or_error(ep: Episode, config: FlowConfig) -> np.ndarray:
    pairs = frame_pairs(ep.num_frames, config.stride, config.gap_for(ep))
    if len(pairs) == 0:
        raise ProductError(f"episode {ep.id}: {ep.num_frames} frame(s) give no pair at stride {config.stride}, "
                           f"gap {config.gap_for(ep)}")
    return pairs


def compute_episode_flow(
    store: Store, ep: Episode, version: str, config: FlowConfig, estimator: Estimator,
    on_pairs: Callable[[int], None] | None = None,
) -> int:
    """Compute and commit the flow of one episode (reading ahead of the estimator, writing behind it);
    returns the number of flow fields. The sequential form of ``run_pipeline``, same output bit for bit."""
    batch = batch_size(config, estimator)
    pairs = _pairs_or_error(ep, config)
    out = _EpisodeOutput(store, ep, version, config, pairs)
    results: queue.Queue = queue.Queue(maxsize=2)
    errors: list[BaseException] = []

    def write() -> None:
        while (item := results.get()) is not None:
            if not errors:
                try:
                    out.add(item)
                except BaseException as err:
                    errors.append(err)

    thread = threading.Thread(target=write, daemon=True)
    thread.start()
    try:
        try:
            for frames_a, frames_b in _prefetch(_episode_batches(ep, config, batch)):
                if errors:
                    break
                results.put(estimator(frames_a, frames_b))
                if on_pairs:
                    on_pairs(len(frames_a))
        finally:
            results.put(None)
            thread.join()
        if errors:
            raise errors[0]
        return out.commit(estimator.record(), version)
    except BaseException:
        out.abort()
        raise


_END, _ABORT = object(), object()


class _Job:
    """One episode on its way through the pipeline: the batches its reader prepared, in order."""

    def __init__(self, ep: Episode, pairs: np.ndarray, depth: int) -> None:
        self.ep, self.pairs = ep, pairs
        self.batches: queue.Queue = queue.Queue(maxsize=depth)
        self.cancelled = threading.Event()  # reader: stop; set by the estimator loop or the writer
        self.ended = False  # the estimator loop has taken the reader's last item

    def read(self, config: FlowConfig, batch: int) -> None:
        try:
            for item in _episode_batches(self.ep, config, batch):
                if self.cancelled.is_set():
                    break
                self.batches.put(item)
        except BaseException as err:  # handed to the estimator loop
            self.batches.put(err)
        self.batches.put(_END)

    def next(self) -> Any:
        item = self.batches.get()
        self.ended = item is _END
        return item

    def drain(self) -> None:
        """Cancel and consume what the reader still puts, until it has stopped."""
        self.cancelled.set()
        while not self.ended:
            self.next()


class _WriteBehind(threading.Thread):
    """The one writer thread: encodes and writes each episode's flow from a bounded queue, commits it
    after its last batch, and reports (job, pairs or error) in episode order."""

    def __init__(self, store: Store, version: str, config: FlowConfig, record: dict[str, Any], depth: int) -> None:
        super().__init__(name="sofdata-flow-writer", daemon=True)
        self.store, self.version, self.config, self.record = store, version, config, record
        self.inbox: queue.Queue = queue.Queue(maxsize=depth)
        self.done: queue.Queue = queue.Queue()
        self.current: tuple[_Job, _EpisodeOutput | None, BaseException | None] | None = None

    def run(self) -> None:
        while (item := self.inbox.get()) is not None:
            job, payload = item
            if self.current is None or self.current[0] is not job:
                try:
                    self.current = (job, _EpisodeOutput(self.store, job.ep, self.version, self.config, job.pairs), None)
                except Exception as err:
                    self.current = (job, None, err)
                    job.cancelled.set()
            _, out, error = self.current
            if payload is _ABORT or payload is _END:
                result: int | BaseException | None = None
                if payload is _END and error is None and out is not None:
                    try:
                        result = out.commit(self.record, self.version)
                    except Exception as err:
                        error = err
                if result is None and out is not None:
                    out.abort()
                if payload is _END:
                    self.done.put((job, error if result is None else result))
                self.current = None
            elif error is None and out is not None:
                try:
                    out.add(payload)
                except Exception as err:
                    self.current = (job, out, err)
                    job.cancelled.set()  # the estimator loop stops feeding this episode
        if self.current is not None and self.current[1] is not None:
            self.current[1].abort()


def default_readers() -> int:
    return max(1, min(2, len(os.sched_getaffinity(0))))


def run_pipeline(
    store: Store, todo: list[Episode], version: str, config: FlowConfig, estimator: Estimator,
    report: FlowReport, on_episode: Callable[[str, str | None], None] | None = None,
    on_pairs: Callable[[int], None] | None = None, *, readers: int | None = None, read_depth: int = 2,
    write_depth: int = 2,
) -> int:
    """Flow of ``todo``, overlapped across episodes: ``readers`` threads read ahead (at most readers + 1
    episodes, ``read_depth`` batches each), this thread runs the estimator, and one writer thread behind a
    queue of ``write_depth`` batches writes and commits. Returns the pairs of the committed episodes; a
    failing episode becomes a report entry and leaves nothing behind. Errors outside ``STAGE_ERRORS``
    stop the run (after every staging folder of it is removed)."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    batch = batch_size(config, estimator)
    readers = readers or default_readers()
    submit = getattr(estimator, "submit", None)  # asynchronous estimators (NeuFlow on CUDA)
    writer = _WriteBehind(store, version, config, estimator.record(), write_depth)
    writer.start()
    pool = ThreadPoolExecutor(readers, thread_name_prefix="sofdata-flow-reader")
    jobs: deque[_Job] = deque()
    episodes = iter(todo)
    total = 0

    def finish(job: _Job, result: Any) -> None:
        nonlocal total
        if isinstance(result, BaseException) and not is_item_error(result):
            raise result
        if isinstance(result, BaseException):
            msg = item_error(f"episode {job.ep.id}", result)
            report.errors.append(msg)
        else:
            total += result
            report.computed.append(job.ep.id)
            msg = None
        if on_episode:
            on_episode(job.ep.id, msg)

    def collect() -> None:
        while True:
            try:
                job, result = writer.done.get_nowait()
            except queue.Empty:
                return
            finish(job, result)

    def refill() -> None:
        while len(jobs) < readers + 1:
            ep = next(episodes, None)
            if ep is None:
                return
            try:
                pairs = _pairs_or_error(ep, config)
            except STAGE_ERRORS as err:
                finish(_Job(ep, np.zeros((0, 2), np.int32), 1), err)
                continue
            job = _Job(ep, pairs, read_depth)
            pool.submit(job.read, config, batch)
            jobs.append(job)

    try:
        refill()
        while jobs:
            job = jobs[0]
            refill()
            try:
                pending: Callable[[], np.ndarray] | None = None
                while (item := job.next()) is not _END:
                    if isinstance(item, BaseException):
                        raise item
                    if job.cancelled.is_set():  # the writer failed this episode: stop feeding it
                        job.drain()
                        break
                    frames_a, frames_b = item
                    if submit is None:
                        writer.inbox.put((job, estimator(frames_a, frames_b)))
                    else:  # GPU: this batch runs while the previous one comes back and is written
                        started = submit(frames_a, frames_b)
                        if pending is not None:
                            writer.inbox.put((job, pending()))
                        pending = started
                    if on_pairs:
                        on_pairs(len(frames_a))
                    collect()
                if pending is not None:
                    writer.inbox.put((job, pending()))
                writer.inbox.put((job, _END))
            except STAGE_ERRORS as err:
                job.drain()
                writer.inbox.put((job, _ABORT))
                finish(job, err)
            jobs.popleft()
        writer.inbox.put(None)
        writer.join()
        collect()
    except BaseException:
        for job in jobs:
            job.cancelled.set()
        for job in jobs:
            job.drain()
        if writer.is_alive():
            writer.inbox.put(None)
            writer.join()
        raise
    finally:
        pool.shutdown(wait=True)
    return total


def prepare_version(store: Store, config: FlowConfig, record: dict[str, Any], name: str | None,
                    overwrite: bool) -> str:
    """Register (or check) the store-level record of the version; returns its name."""
    version = name or config.default_name(record)
    chash = config_hash(config.identity())
    try:
        existing = store.product_version(FLOW, version)
    except ProductError:
        existing = None
    if existing is not None and existing.record.get("config_hash") != chash and not overwrite:
        old_encoding = (existing.record.get("config") or {}).get("encoding", "float16")
        hint = (f"; it is stored as {old_encoding}: pass --flow-encoding {old_encoding} to go on with it"
                if old_encoding != config.encoding else "")
        raise ProductError(
            f"flow version {version!r} already exists with other parameters "
            f"({existing.record.get('config')}){hint}; choose another --name or pass --overwrite"
        )
    if existing is None or existing.record.get("config_hash") != chash or overwrite:
        store.register_product(
            FLOW, version,
            {"config": asdict(config) | {"options": config.identity()["options"]}, "config_hash": chash,
             "estimator": record, "created_at": time.time(), "code_version": code_version()},
        )
    return version


_WORKER_ESTIMATORS: dict[str, Estimator] = {}  # per Dask worker process: each estimator is built once


def flow_task(store_root: str, version: str, config: FlowConfig, episode_id: str) -> int:
    """One episode's flow, on a Dask worker (its own core, or its own GPU)."""
    key = config_hash({"e": config.estimator, "o": config.options})
    if not _WORKER_ESTIMATORS:  # first task in this worker: one core per worker, no nested thread pools
        cv2.setNumThreads(1)
    if key not in _WORKER_ESTIMATORS:
        _WORKER_ESTIMATORS[key] = load_estimator(config.estimator, **worker_options(config.estimator, config.options))
    store = open_store(store_root)
    ep = store.episode(episode_id)
    fit_batch(_WORKER_ESTIMATORS[key], config, ep)  # on this worker's own GPU
    return compute_episode_flow(store, ep, version, config, _WORKER_ESTIMATORS[key])


def _run_flow_parallel(store: Store, episodes: list[Episode], version: str, config: FlowConfig, report: FlowReport,
                       *, workers: int | None, scheduler: str | None,
                       on_episode: Callable[[str, str | None], None] | None = None) -> None:
    from sofdata.parallel.dask_runner import run_units

    def commit(eid: str, pairs: int) -> None:
        report.pairs += pairs
        report.computed.append(eid)
        if on_episode:
            on_episode(eid, None)

    def failed(eid: str, exc: Exception) -> None:
        if not is_item_error(exc):
            raise exc
        err = item_error(f"episode {eid}", exc)
        report.errors.append(err)
        if on_episode:
            on_episode(eid, err)

    run_units(store, [ep.id for ep in episodes], partial(flow_task, str(store.root), version, config),
              key=lambda eid: f"flow-{version}-{eid}", commit=commit, on_error=failed, workers=workers,
              scheduler=scheduler, resources={"GPU": 1} if needs_gpu(config.estimator, config.options) else None)


def run_flow(
    store_path: Any, config: FlowConfig, *, name: str | None = None, episodes: list[str] | None = None,
    overwrite: bool = False, dry_run: bool = False,
    on_plan: Callable[[str, list[Episode], list[Episode]], None] | None = None,
    on_episode: Callable[[str, str | None], None] | None = None,
    on_pairs: Callable[[int], None] | None = None,
    estimator: Estimator | None = None, workers: int | None = None, scheduler: str | None = None,
    overlap: bool = True,
) -> FlowReport:
    """Compute the flow version defined by ``config`` for the episodes that lack it.

    In-process, episodes are overlapped (``run_pipeline``); ``overlap=False`` computes them one after
    the other (``compute_episode_flow``), with the same output bit for bit."""
    store = open_store(store_path)
    est = estimator or load_estimator(config.estimator, **config.options)
    record = est.record()
    unreadable: list[str] = []
    eps = store.episodes(episodes, errors=unreadable)
    version = name or config.default_name(record)
    todo = [ep for ep in eps if overwrite or not is_done(ep, version, config)]
    report = FlowReport(version, skipped=[ep.id for ep in eps if ep not in todo], errors=unreadable)
    if on_plan:
        on_plan(version, todo, eps)
    for msg in unreadable if on_episode else []:  # episodes whose metadata cannot be read: one line each
        on_episode(msg.split(":", 1)[0].removeprefix("episode "), msg)
    if dry_run:
        report.computed = [ep.id for ep in todo]
        return report
    existed = any(v.name == version for v in store.product_versions(FLOW))
    version = prepare_version(store, config, record, name, overwrite)
    store.clean_staging()
    start = time.perf_counter()
    with writing(store, "flow"):  # says so when another process writes to the store too
        if workers or scheduler:
            _run_flow_parallel(store, todo, version, config, report, workers=workers, scheduler=scheduler,
                               on_episode=on_episode)
            store.clean_staging()  # a worker that died mid-episode left its staging; its episode was redone
        else:
            if todo:
                fit_batch(est, config, todo[0])
            if overlap:
                report.pairs += run_pipeline(store, todo, version, config, est, report, on_episode, on_pairs)
            else:
                report.pairs += run_episodes(
                    todo, lambda ep: compute_episode_flow(store, ep, version, config, est, on_pairs),
                    report, on_episode)
    report.seconds = time.perf_counter() - start
    if not existed and not report.computed and not report.skipped:
        store.unregister_product(FLOW, version)  # a run that committed nothing registers no version
    return report
