"""`sofdata bench scale`: the flow stage in-process vs on a local Dask cluster, same store, one run.

Three ways of running the same dis flow stage are timed, interleaved
``repeats`` times (a shared or throttled machine drifts; interleaving keeps the
comparison fair) and the medians compared:

- ``one_core``: in-process, one DIS thread, every thread of the process (reader, writer, zarr's
  I/O loop) pinned to one CPU: the per-core baseline. Unpinned, its reader and writer threads ran on
  the other core beside the estimator, so the "one core" figure had more than one core (572 pairs/s
  against bare DIS at 556 on one thread) and every scaling over it read low;
- ``in_process``: in-process with the default thread count (what a plain ``sofdata flow`` does);
- ``cluster``: ``--workers N`` style, one estimator thread per Dask worker process,
  on a cluster started once (its start-up is timed apart).

Beside them, the machine's own ceilings, each as N processes at once over one
alone: bare DIS (one frame pair in cache: compute) and the stage's store work
without the estimator (decode a frame chunk, convert and compress a flow batch:
memory traffic). Shared or hyper-threaded cores and a shared memory bus give
less than N; the stage, a mix of both, cannot scale past them.
"""

from __future__ import annotations

import logging
import os
import statistics
import tempfile
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from sofdata.bench.flow_bench import one_core, texture_store
from sofdata.flow.stage import FlowConfig, run_flow


@dataclass
class ScaleBenchResult:
    episodes: int
    pairs: int
    workers: int
    cores: int
    cluster_start_s: float  # starting the LocalCluster (paid once per command)
    times: dict[str, list[float]] = field(default_factory=dict)  # mode -> seconds of each repeat
    bare_one: list[float] = field(default_factory=list)  # bare DIS pairs/s, one worker alone
    bare_all: list[float] = field(default_factory=list)  # bare DIS pairs/s summed over all workers at once
    io_one: list[float] = field(default_factory=list)  # store-work batches/s, one worker alone
    io_all: list[float] = field(default_factory=list)  # the same summed over all workers at once
    steal: float | None = None  # share of CPU time the hypervisor took during the run (Linux), 0..1

    def median(self, mode: str) -> float:
        return statistics.median(self.times[mode])

    def pairs_per_s(self, mode: str) -> float:
        return self.pairs / self.median(mode)

    @property
    def speedup(self) -> float:
        """Cluster over the default in-process run."""
        return self.median("in_process") / self.median("cluster")

    @property
    def speedup_per_core(self) -> float:
        """Cluster over the one-thread in-process run: the scaling of N workers over one core."""
        return self.median("one_core") / self.median("cluster")

    @property
    def ceiling(self) -> float:
        """What the machine allows: bare DIS pairs/s of N processes at once over one process alone."""
        return statistics.median(self.bare_all) / statistics.median(self.bare_one)

    @property
    def io_ceiling(self) -> float:
        """The same for the store work (decode, convert, compress) without the estimator."""
        return statistics.median(self.io_all) / statistics.median(self.io_one)

    @property
    def cluster_over_ceiling(self) -> float:
        """The cluster's scaling over one core as a share of what N processes can get on this machine
        (the lower of its compute and memory ceilings): 1.0 = as good as the machine allows."""
        return self.speedup_per_core / min(self.ceiling, self.io_ceiling)

    def as_dict(self) -> dict:
        return {
            "episodes": self.episodes, "pairs": self.pairs, "workers": self.workers, "cores": self.cores,
            "cluster_start_s": round(self.cluster_start_s, 2),
            "seconds": {m: [round(t, 3) for t in ts] for m, ts in self.times.items()},
            "pairs_per_s": {m: round(self.pairs_per_s(m), 1) for m in self.times},
            "cluster_over_in_process": round(self.speedup, 3),
            "cluster_over_one_core": round(self.speedup_per_core, 3),
            "machine_ceiling": round(self.ceiling, 3),
            "memory_ceiling": round(self.io_ceiling, 3),
            "cluster_over_machine_ceiling": round(self.cluster_over_ceiling, 3),
            "cpu_steal": None if self.steal is None else round(self.steal, 4),
            "bare_pairs_per_s": {"one_process": [round(x, 1) for x in self.bare_one],
                                 "all_processes": [round(x, 1) for x in self.bare_all]},
        }


def _cpu_ticks() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from /proc/stat; None off Linux."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def _bare_dis_rate(preset: str, size: int, pairs: int = 160) -> float:
    """Pairs/s of one OpenCV DIS thread on in-memory frames: no store, no Python in the loop."""
    from sofdata.bench.flow_bench import moving_texture
    from sofdata.flow.opencv import _DIS_PRESETS

    cv2.setNumThreads(1)
    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in moving_texture(33, size, size)]
    dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
    dis.calc(grey[0], grey[0], None)
    t0 = time.perf_counter()
    for i in range(pairs):
        dis.calc(grey[i % 32], grey[i % 32 + 1], None)
    return pairs / (time.perf_counter() - t0)


def _bare_io_rate(size: int, batches: int = 40) -> float:
    """Batches/s of the stage's work around the estimator: decode a 16-frame chunk with the
    frame codec, encode a 32-pair flow batch as fixed16 and compress it with the flow codec."""
    import numcodecs
    import numpy as np

    from sofdata.store import layout

    def numcodecs_of(codec) -> numcodecs.Blosc:  # the store's codec, called directly
        cfg = codec.to_dict()["configuration"]
        return numcodecs.Blosc(cname=cfg["cname"], clevel=cfg["clevel"],
                               shuffle={"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}[cfg["shuffle"]])

    numcodecs.blosc.use_threads = False  # one thread, as in a worker
    rng = np.random.default_rng(0)
    frames_codec, flow_codec = numcodecs_of(layout.IMAGE_CODEC), numcodecs_of(layout.FLOW_FIXED_CODEC)
    fixed = numcodecs.FixedScaleOffset(offset=0, scale=layout.FLOW_FIXED_SCALE, dtype="<f4", astype="<i2")
    encoded = frames_codec.encode(rng.integers(0, 60, (16, size, size, 3), dtype=np.uint8))
    flow = (rng.normal(size=(32, size, size, 2)) * 0.5).astype(np.float32)
    t0 = time.perf_counter()
    for _ in range(batches):
        frames_codec.decode(encoded)
        flow_codec.encode(fixed.encode(flow.copy()))
    return batches / (time.perf_counter() - t0)


def bench_scale(workers: int = 2, episodes: int = 48, frames: int = 64, size: int = 128,
                preset: str = "medium", repeats: int = 3) -> ScaleBenchResult:
    from sofdata.parallel.dask_runner import dask_client

    logging.getLogger("sofdata.parallel").setLevel(logging.WARNING)  # no dashboard line per cluster run

    configs = {
        "one_core": FlowConfig("dis", {"preset": preset, "threads": 1}),
        "in_process": FlowConfig("dis", {"preset": preset}),
        "cluster": FlowConfig("dis", {"preset": preset}),  # one thread per worker, set by the worker
    }
    with tempfile.TemporaryDirectory(prefix="sofdata-bench-") as tmp:
        store = texture_store(Path(tmp) / "scale.zarr", episodes, frames, size, size)
        ticks = _cpu_ticks()
        t0 = time.perf_counter()
        with dask_client(workers, None) as client:  # the cluster `--workers N` starts
            start = time.perf_counter() - t0
            result = ScaleBenchResult(episodes, 0, workers, len(os.sched_getaffinity(0)), start,
                                      {m: [] for m in configs})
            first = next(iter(client.scheduler_info()["workers"]))
            for r in range(repeats):
                result.bare_one.append(sum(client.run(_bare_dis_rate, preset, size, workers=[first]).values()))
                result.bare_all.append(sum(client.run(_bare_dis_rate, preset, size).values()))
                result.io_one.append(sum(client.run(_bare_io_rate, size, workers=[first]).values()))
                result.io_all.append(sum(client.run(_bare_io_rate, size).values()))
                for mode, cfg in configs.items():
                    scheduler = client.scheduler.address if mode == "cluster" else None
                    with one_core() if mode == "one_core" else nullcontext():
                        t0 = time.perf_counter()
                        rep = run_flow(store.root, cfg, name=f"{mode}-{r}", scheduler=scheduler)
                        result.times[mode].append(time.perf_counter() - t0)
                    if rep.errors:
                        raise RuntimeError(f"{mode} run failed: {rep.errors[0]}")
                    if result.pairs and rep.pairs != result.pairs:
                        raise RuntimeError(f"{mode} run computed {rep.pairs} pairs, others {result.pairs}")
                    result.pairs = rep.pairs
            _check_same_flow(store.root, list(configs), repeats)
    after = _cpu_ticks()
    if ticks and after and after[1] > ticks[1]:
        result.steal = (after[0] - ticks[0]) / (after[1] - ticks[1])
    return result


def _check_same_flow(root: Path, modes: list[str], repeats: int) -> None:
    """Every run must have written the same numbers as the first (DIS is deterministic): a benchmark of
    wrong output is void."""
    import numpy as np

    from sofdata.store import open_store

    store = open_store(root)
    for ep in store.episodes():
        ref = ep.flow(f"{modes[0]}-0")
        for mode in modes:
            for r in range(repeats):
                if not np.array_equal(ep.flow(f"{mode}-{r}").view(np.uint16), ref.view(np.uint16)):
                    raise RuntimeError(f"episode {ep.id}: {mode} run {r} differs from the {modes[0]} run")
