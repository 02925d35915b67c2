"""`sofdata bench flow`: in one run, the bare estimator, the store work alone and the stage store to store.

Figures (pairs/s, medians of ``repeats`` interleaved rounds: a shared machine drifts, interleaving keeps
the comparison fair):

- ``bare_one``: the estimator on in-memory frames on one thread (CPU estimators; OpenCV's pool too);
- ``bare_all``: the same on all threads (CPU), or the batched model (GPU);
- ``store_alone``: the stage with the estimator replaced by a replay of its output: reading, decoding
  and resizing frames, encoding, compressing and committing flow, without estimation;
- ``stage``: the stage store to store (``run_flow``), what a user waits for.

The ceiling of the stage is the lower of ``bare_all`` and ``store_alone``. Where both run on the same CPU
cores they also take time from each other: ``shared_cpu`` = 1 / (1/bare_all + 1/store_alone) is what
perfect overlap gives then, printed beside it (on a GPU the estimator does not share the cores).
"""

from __future__ import annotations

import os
import resource
import statistics
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sofdata.flow import load_estimator
from sofdata.flow.stage import FlowConfig, run_flow
from sofdata.store import create_store


def moving_texture(t: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """(t,h,w,3) uint8 frames of a smooth texture drifting 1-3 px per frame (flow-like content)."""
    rng = np.random.default_rng(seed)
    pad = 3 * t + 8
    noise = rng.normal(size=(h + pad, w + pad, 3)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 2.0)
    tex = np.clip(128 + 60 * tex / tex.std(), 0, 255).astype(np.uint8)
    vx, vy = rng.uniform(1, 3), rng.uniform(-2, 2)
    frames = np.empty((t, h, w, 3), np.uint8)
    for i in range(t):
        m = np.float32([[1, 0, -4 - vx * i], [0, 1, -(pad / 2) - vy * i]])
        frames[i] = cv2.warpAffine(tex, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return frames


def texture_store(path: Path, episodes: int, frames: int, h: int, w: int):
    """A store of ``episodes`` synthetic moving-texture episodes (the benchmarks' input)."""
    store = create_store(path)
    for i in range(episodes):
        with store.episode_writer(f"ep{i:04d}", {"source": "bench"}) as wr:
            wr.append_frames(moving_texture(frames, h, w, seed=i), np.arange(frames) / 10)
            wr.commit()
    return store


class _Replay:
    """Stands in for the estimator in the store-work-alone run: returns a copy of its real output."""

    def __init__(self, estimator: Any, flow: np.ndarray) -> None:
        self.name, self.default_batch, self.flow, self._record = estimator.name, len(flow), flow, estimator.record()

    def __call__(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        return self.flow[: len(frames_a)].copy()

    def record(self) -> dict[str, Any]:
        return self._record


@contextmanager
def opencv_threads(n: int | None):
    if n is None:
        yield
        return
    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


@contextmanager
def one_core() -> Iterator[None]:
    """Run the block on one CPU: every thread of this process (those started before, such as zarr's
    I/O loop, and those the block starts) pinned to the lowest CPU of the affinity, OpenCV's pool
    off; restored after. Where affinity cannot be set (not Linux), OpenCV's pool only."""
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    tids = [int(t) for t in os.listdir("/proc/self/task")] if affinity and os.path.isdir("/proc/self/task") else []

    def pin(cpus: set[int]) -> None:
        for tid in tids:
            try:
                os.sched_setaffinity(tid, cpus)
            except OSError:  # the thread ended meanwhile
                pass

    with opencv_threads(1):
        if affinity:
            pin({min(affinity)})
        try:
            yield
        finally:
            if affinity:
                tids[:] = [int(t) for t in os.listdir("/proc/self/task")]  # threads the block started too
                pin(affinity)


def load_average() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


@dataclass
class FlowBenchResult:
    estimator: str
    size_hw: tuple[int, int]
    batch: int
    pairs: int  # per stage run
    cores: int
    gpu: bool
    options: dict[str, Any]
    encoding: str
    runs: dict[str, list[float]] = field(default_factory=dict)  # figure -> pairs/s of each round
    peak_rss_mb: float = 0.0
    load_before: float | None = None
    load_after: float | None = None

    def median(self, key: str) -> float:
        return statistics.median(self.runs[key]) if self.runs.get(key) else 0.0

    @property
    def bare_pairs_per_s(self) -> float:
        return self.median("bare_all")

    @property
    def stage_pairs_per_s(self) -> float:
        return self.median("stage")

    @property
    def ratio(self) -> float:
        """Stage over the bare estimator on all threads (or the batched model)."""
        return self.stage_pairs_per_s / self.bare_pairs_per_s if self.bare_pairs_per_s else 0.0

    @property
    def ceiling(self) -> tuple[str, float]:
        """The bound that applies: the lower of the bare estimator and the store work alone."""
        bare, store = self.median("bare_all"), self.median("store_alone")
        return ("bare estimator", bare) if bare <= store else ("store work alone", store)

    @property
    def shared_cpu(self) -> float | None:
        """Perfect overlap when estimation and store work share the same cores (CPU estimators)."""
        bare, store = self.median("bare_all"), self.median("store_alone")
        return None if self.gpu or not bare or not store else 1.0 / (1.0 / bare + 1.0 / store)

    def as_dict(self) -> dict[str, Any]:
        name, value = self.ceiling
        return {
            "estimator": self.estimator, "options": self.options, "size": f"{self.size_hw[0]}x{self.size_hw[1]}",
            "batch": self.batch, "encoding": self.encoding, "cores": self.cores, "gpu": self.gpu,
            "pairs_per_stage_run": self.pairs,
            "pairs_per_s": {k: round(self.median(k), 1) for k in self.runs},
            "runs": {k: [round(x, 1) for x in v] for k, v in self.runs.items()},
            "ceiling": name, "ceiling_pairs_per_s": round(value, 1),
            "stage_over_ceiling": round(self.stage_pairs_per_s / value, 3) if value else None,
            "stage_over_bare": round(self.ratio, 3),
            "shared_cpu_pairs_per_s": None if self.shared_cpu is None else round(self.shared_cpu, 1),
            "stage_over_shared_cpu": None if not self.shared_cpu else round(self.stage_pairs_per_s / self.shared_cpu, 3),
            "peak_rss_mb": round(self.peak_rss_mb, 1), "load_average": [self.load_before, self.load_after],
        }


def _rate(est: Any, a: np.ndarray, b: np.ndarray, seconds: float) -> float:
    est(a, b)  # warm-up (thread pools, caches, lazy init, CUDA kernels)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds or n == 0:
        est(a, b)
        n += len(a)
    return n / (time.perf_counter() - t0)


def bench_flow(estimator: str, size_hw: tuple[int, int], batch: int, *, seconds: float = 5.0,
               episode_frames: int = 64, options: dict[str, Any] | None = None, repeats: int = 3,
               encoding: str = "fixed16") -> FlowBenchResult:
    options = dict(options or {})
    est = load_estimator(estimator, **options)
    gpu = getattr(getattr(est, "device", None), "type", "cpu") == "cuda"
    cpu_threads = estimator in ("dis", "farneback")
    one = load_estimator(estimator, **{**options, "threads": 1}) if cpu_threads else None
    h, w = size_hw
    frames = moving_texture(batch + 1, h, w)
    a, b = frames[:-1], frames[1:]
    replay = _Replay(est, est(a, b))
    cores = len(os.sched_getaffinity(0))
    result = FlowBenchResult(estimator, size_hw, batch, 0, cores, gpu, options, encoding,
                             {k: [] for k in (["bare_one"] if one else []) + ["bare_all", "store_alone", "stage"]},
                             load_before=load_average())
    bare_guess = _rate(est, a, b, min(1.0, seconds / 4))
    n_eps = max(1, int(np.ceil(max(batch, bare_guess * seconds) / (episode_frames - 1))))
    cfg = FlowConfig(estimator=estimator, options=options, batch=batch, encoding=encoding)
    with tempfile.TemporaryDirectory(prefix="sofdata-bench-") as tmp:
        store = texture_store(Path(tmp) / "bench.zarr", n_eps, episode_frames, h, w)
        for r in range(repeats):
            if one is not None:
                with opencv_threads(1):
                    result.runs["bare_one"].append(_rate(one, a, b, seconds / 2))
            result.runs["bare_all"].append(_rate(est, a, b, seconds / 2))
            rep = run_flow(store.root, cfg, name=f"alone-{r}", estimator=replay)
            result.runs["store_alone"].append(rep.pairs / rep.seconds)
            rep = run_flow(store.root, cfg, name=f"stage-{r}", estimator=est)
            if rep.errors:
                raise RuntimeError(f"stage run failed: {rep.errors[0]}")
            result.runs["stage"].append(rep.pairs / rep.seconds)
            result.pairs = rep.pairs
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result.load_after = load_average()
    return result


@dataclass
class BackendBenchResult:
    size_hw: tuple[int, int]
    batch: int
    threads: int | None
    seconds: dict[str, list[float]]  # backend -> seconds per batch of each interleaved repeat
    max_abs_diff_px: float  # onnxruntime vs eager torch on the same frames

    def median(self, backend: str) -> float:
        return statistics.median(self.seconds[backend])

    @property
    def speedup(self) -> float:
        """Eager torch time over ONNX Runtime time (medians)."""
        return self.median("torch") / self.median("onnxruntime")


def bench_neuflow_backends(weights: str | Path, size_hw: tuple[int, int] = (128, 128), batch: int = 1,
                           repeats: int = 7, threads: int | None = None) -> BackendBenchResult:
    """NeuFlow on the CPU: eager torch vs ONNX Runtime on the same weights and frames, interleaved."""
    import torch

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        eager = load_estimator("neuflow", weights=weights, device="cpu")
        ort = load_estimator("neuflow", weights=weights, device="cpu", backend="onnxruntime", threads=threads)
        frames = moving_texture(batch + 1, *size_hw)
        a, b = frames[:-1], frames[1:]
        diff = float(np.abs(eager(a, b) - ort(a, b)).max())  # also the warm-up (export, first run)
        times: dict[str, list[float]] = {"torch": [], "onnxruntime": []}
        for _ in range(repeats):
            for name, est in (("torch", eager), ("onnxruntime", ort)):
                t0 = time.perf_counter()
                est(a, b)
                times[name].append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(before)
    return BackendBenchResult(size_hw, batch, threads, times, diff)
