"""The flow stage: forward flow of every episode, written back to the store as a named version.

Frames are read, decoded and resized in a background thread while the
estimator runs, and the float16 results are compressed and written in
another, so the estimator is never waiting on the store. Memory is bounded by
a few batches, whatever the episode or store size.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Any

import cv2
import numpy as np

from sofdata.errors import ConfigError, ProductError, is_item_error, reason
from sofdata.flow.base import (
    Estimator,
    estimator_options,
    load_estimator,
    needs_gpu,
    resolve_estimator,
    worker_options,
)
from sofdata.store import Episode, Store, open_store
from sofdata.store.frames import resize_frames
from sofdata.store.layout import FLOW, FLOW_CHUNK_T, FLOW_INDEX
from sofdata.store.lineage import code_version, config_hash, is_current, upstream
from sofdata.store.stages import StageReport, run_episodes

log = logging.getLogger(__name__)

FLOAT16_MAX = 65504.0


@dataclass(frozen=True)
class FlowConfig:
    """What defines a flow version: estimator, its options, resize and stride."""

    estimator: str = "dis"
    options: dict[str, Any] = field(default_factory=dict)
    size_hw: tuple[int, int] | None = None
    stride: int = 1
    batch: int | None = None

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ConfigError(f"--stride must be >= 1, got {self.stride}")
        if self.batch is not None and self.batch < 1:
            raise ConfigError(f"--batch must be >= 1, got {self.batch}")

    def identity(self) -> dict[str, Any]:
        """The fields that change the numbers (batch size and device do not)."""
        opts = {k: v for k, v in self.options.items() if k not in ("device", "threads", "weights")}
        return {"estimator": self.estimator, "options": opts, "size_hw": self.size_hw, "stride": self.stride}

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
        return "-".join(parts)

    @classmethod
    def from_options(cls, estimator: str = "auto", *, preset: str | None = None, weights: Any = None,
                     device: str = "auto", precision: str = "fp32", channels_last: bool = False,
                     size_hw: tuple[int, int] | None = None, stride: int = 1, batch: int | None = None) -> FlowConfig:
        """The config from user-facing options (CLI and pipeline files alike); ``auto`` is resolved here."""
        name = resolve_estimator(estimator)
        return cls(name, estimator_options(name, preset, weights, device, precision, channels_last),
                   size_hw, stride, batch)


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


def frame_pairs(num_frames: int, stride: int) -> np.ndarray:
    """(T',2) int32 frame index pairs (t, t+stride) for t = 0, stride, 2*stride, ..."""
    starts = np.arange(0, num_frames - stride, stride, dtype=np.int32)
    return np.stack([starts, starts + stride], 1) if len(starts) else np.zeros((0, 2), np.int32)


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


def _episode_batches(ep: Episode, config: FlowConfig, batch: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield (frames_a, frames_b) batches; frames are read once, in chunks."""
    pairs = frame_pairs(ep.num_frames, config.stride)
    for s in range(0, len(pairs), batch):
        chunk = pairs[s : s + batch]
        lo, hi = int(chunk[:, 0].min()), int(chunk[:, 1].max()) + 1
        frames = resize_frames(ep.frames(lo, hi), config.size_hw)
        yield frames[chunk[:, 0] - lo], frames[chunk[:, 1] - lo]


def lineage_for(ep: Episode, version: str, config: FlowConfig, record: dict[str, Any]) -> dict[str, Any]:
    return {
        "kind": FLOW,
        "version": version,
        "config_hash": config_hash(config.identity()),
        "estimator": record,
        **upstream(ep, FLOW),
        "source_fingerprint": ep.meta.get("source_fingerprint"),
        "code_version": code_version(),
    }


def is_done(ep: Episode, version: str, config: FlowConfig) -> bool:
    """Complete AND made from the current frames with the same configuration."""
    return is_current(ep, FLOW, version, config_hash(config.identity()))


def fit_batch(estimator: Estimator, config: FlowConfig, ep: Episode) -> None:
    """GPU estimators without a --batch: the largest batch that fits on this process's device, probed once
    per estimator on ``ep``'s frame size. Where the episodes are computed (in-process or on a worker)."""
    if config.batch is None and hasattr(estimator, "probe_batch") and getattr(estimator, "auto_batch", None) is None:
        h, w = config.size_hw or (ep.height, ep.width)
        estimator.auto_batch = estimator.probe_batch(h, w)


def compute_episode_flow(
    store: Store, ep: Episode, version: str, config: FlowConfig, estimator: Estimator,
    on_pairs: Callable[[int], None] | None = None,
) -> int:
    """Compute and commit the flow of one episode; returns the number of flow fields."""
    batch = config.batch or getattr(estimator, "auto_batch", None) or estimator.default_batch
    pairs = frame_pairs(ep.num_frames, config.stride)
    if len(pairs) == 0:
        raise ProductError(f"episode {ep.id}: {ep.num_frames} frame(s) give no pair at stride {config.stride}")
    h, w = config.size_hw or (ep.height, ep.width)
    with store.product_writer(ep.id, FLOW, version) as writer:
        writer.create(FLOW, (len(pairs), h, w, 2), "float16")
        results: queue.Queue = queue.Queue(maxsize=2)
        errors: list[BaseException] = []

        def write() -> None:
            # Rows are written in whole chunks so no chunk is ever read back and rewritten.
            pending: list[np.ndarray] = []
            row = 0
            while True:
                item = results.get()
                if item is not None:
                    pending.append(to_float16(item))
                n = sum(len(p) for p in pending)
                if pending and (item is None or n >= FLOW_CHUNK_T):
                    block = np.concatenate(pending)
                    keep = len(block) if item is None else len(block) - len(block) % FLOW_CHUNK_T
                    try:
                        writer.write_rows(FLOW, row, block[:keep])
                    except BaseException as err:
                        errors.append(err)
                    row += keep
                    pending = [block[keep:]] if keep < len(block) else []
                if item is None:
                    return

        thread = threading.Thread(target=write, daemon=True)
        thread.start()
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
        writer.write(FLOW_INDEX, pairs)
        writer.commit(lineage_for(ep, version, config, estimator.record()), overwrite=True)
    return len(pairs)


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
        raise ProductError(
            f"flow version {version!r} already exists with other parameters "
            f"({existing.record.get('config')}); choose another --name or pass --overwrite"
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
        err = f"episode {eid}: {reason(exc)}"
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
) -> FlowReport:
    """Compute the flow version defined by ``config`` for the episodes that lack it."""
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
    if workers or scheduler:
        _run_flow_parallel(store, todo, version, config, report, workers=workers, scheduler=scheduler,
                           on_episode=on_episode)
    else:
        if todo:
            fit_batch(est, config, todo[0])
        report.pairs += run_episodes(todo, lambda ep: compute_episode_flow(store, ep, version, config, est, on_pairs),
                                     report, on_episode)
    report.seconds = time.perf_counter() - start
    if not existed and not report.computed and not report.skipped:
        store.unregister_product(FLOW, version)  # a run that committed nothing registers no version
    return report
