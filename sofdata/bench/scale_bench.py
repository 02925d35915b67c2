"""`sofdata bench scale`: the flow stage in-process vs on a local Dask cluster, same store, one run."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from sofdata.bench.flow_bench import texture_store
from sofdata.flow.stage import FlowConfig, run_flow


@dataclass
class ScaleBenchResult:
    episodes: int
    pairs: int
    in_process_s: float
    cluster_s: float  # the stage on a running cluster
    cluster_start_s: float  # starting the LocalCluster (paid once per command)
    workers: int
    one_core_s: float  # in-process with a single estimator thread

    @property
    def speedup(self) -> float:
        return self.in_process_s / self.cluster_s


def bench_scale(workers: int = 2, episodes: int = 24, frames: int = 64, size: int = 128,
                preset: str = "medium") -> ScaleBenchResult:
    with tempfile.TemporaryDirectory(prefix="sofdata-bench-") as tmp:
        store = texture_store(Path(tmp) / "scale.zarr", episodes, frames, size, size)
        cfg = FlowConfig("dis", {"preset": preset})
        t0 = time.perf_counter()
        run_flow(store.root, FlowConfig("dis", {"preset": preset, "threads": 1}), name="one-core")
        t_one = time.perf_counter() - t0
        t0 = time.perf_counter()
        local = run_flow(store.root, cfg, name="in-process")
        t_local = time.perf_counter() - t0
        import logging

        from distributed import LocalCluster

        t0 = time.perf_counter()
        with LocalCluster(n_workers=workers, processes=True, threads_per_worker=1, dashboard_address=None,
                          silence_logs=logging.WARNING) as cluster:
            t_start = time.perf_counter() - t0
            t0 = time.perf_counter()
            remote = run_flow(store.root, cfg, name="cluster", scheduler=cluster.scheduler_address)
            t_cluster = time.perf_counter() - t0
    if remote.pairs != local.pairs:
        raise RuntimeError(f"cluster run computed {remote.pairs} pairs, in-process {local.pairs}")
    return ScaleBenchResult(episodes, local.pairs, t_local, t_cluster, t_start, workers, t_one)
