"""`sofdata bench flow`: bare estimator throughput vs the full store-to-store stage, in one run."""

from __future__ import annotations

import resource
import tempfile
import time
from dataclasses import dataclass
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


@dataclass
class FlowBenchResult:
    estimator: str
    size_hw: tuple[int, int]
    batch: int
    bare_pairs_per_s: float
    stage_pairs_per_s: float
    pairs: int
    peak_rss_mb: float
    options: dict[str, Any]

    @property
    def ratio(self) -> float:
        return self.stage_pairs_per_s / self.bare_pairs_per_s if self.bare_pairs_per_s else 0.0


def bench_flow(estimator: str, size_hw: tuple[int, int], batch: int, *, seconds: float = 5.0,
               episode_frames: int = 64, options: dict[str, Any] | None = None) -> FlowBenchResult:
    options = dict(options or {})
    est = load_estimator(estimator, **options)
    h, w = size_hw
    frames = moving_texture(batch + 1, h, w)
    a, b = frames[:-1], frames[1:]
    est(a, b)  # warm-up (thread pools, caches, lazy init)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        est(a, b)
        n += batch
    bare = n / (time.perf_counter() - t0)

    target_pairs = max(batch, int(bare * seconds))
    n_eps = max(1, int(np.ceil(target_pairs / (episode_frames - 1))))
    with tempfile.TemporaryDirectory(prefix="sofdata-bench-") as tmp:
        store = texture_store(Path(tmp) / "bench.zarr", n_eps, episode_frames, h, w)
        report = run_flow(store.root, FlowConfig(estimator=estimator, options=options, batch=batch), estimator=est)
        stage = report.pairs / report.seconds
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return FlowBenchResult(estimator, size_hw, batch, bare, stage, report.pairs, rss, options)
