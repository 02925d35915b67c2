"""`sofdata bench scale`: the flow stage in-process vs on a local Dask cluster, same store, one run."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sofdata.bench.flow_bench import moving_texture
from sofdata.flow.stage import FlowConfig, run_flow
from sofdata.store import create_store


@dataclass
class ScaleBenchResult:
    episodes: int
    pairs: int
    in_process_s: float
    cluster_s: float
    cluster_compute_s: float
    workers: int

    @property
    def speedup(self) -> float:
        return self.in_process_s / self.cluster_s


def bench_scale(workers: int = 2, episodes: int = 24, frames: int = 64, size: int = 128,
                preset: str = "medium") -> ScaleBenchResult:
    with tempfile.TemporaryDirectory(prefix="sofdata-bench-") as tmp:
        store = create_store(Path(tmp) / "scale.zarr")
        for i in range(episodes):
            with store.episode_writer(f"ep{i:04d}", {"source": "bench"}) as wr:
                wr.append_frames(moving_texture(frames, size, size, seed=i), np.arange(frames) / 10)
                wr.commit()
        cfg = FlowConfig("dis", {"preset": preset})
        t0 = time.perf_counter()
        local = run_flow(store.root, cfg, name="in-process")
        t_local = time.perf_counter() - t0
        t0 = time.perf_counter()
        remote = run_flow(store.root, cfg, name="cluster", workers=workers)
        t_cluster = time.perf_counter() - t0
    assert local.pairs == remote.pairs or remote.pairs == 0
    return ScaleBenchResult(episodes, local.pairs, t_local, t_cluster, remote.seconds, workers)
