"""`sofdata bench store`: a BridgeData-like dataset many times the loader's memory budget, end to end.

The benchmark sets itself a memory budget (the training loader's cache, ``cache_mb``)
and generates synthetic BridgeData V2 raw trajectories (``images0/im_<t>.jpg`` at
480x640, ``policy_out.pkl``, ``obs_dict.pkl``, ``lang.txt``) on the fly until the
source JPEGs hold ``ratio`` times that budget. Then, one stage after the other in this
process, each with its own peak-RSS reading (Linux: the VmHWM counter is reset at the
start of every stage):

1. ``generate``: write the trajectories;
2. ``ingest``: ``sofdata ingest bridge`` with the default frame codec (``source``: the
   JPEG files are kept as they are);
3. ``flow``: DIS flow at the working size (``size_hw``), the flow stage as it is;
4. ``train_stream``: the tiny tokenizer for ``steps`` steps, streaming from the big store
   (every frame it reads is a JPEG decoded at a reduced scale and resized);
5. ``proxies``: ``sofdata proxies`` at the tokenizer's image size;
6. ``train_stream_proxies``: the same training, the frames read from the proxies.

Then, on a small store (the first ``small_episodes`` trajectories, ingested with the
``source`` codec and, for comparison, with the lossless ``raw`` codec that was the only
one before): tokenizer training steps/s streamed vs in memory, and random frame reads
on one core: store (source codec), store (raw codec), and bare ``cv2.imdecode`` of the
same JPEG bytes already in memory, interleaved frame by frame so that a busy machine
slows all three alike.
"""

from __future__ import annotations

import logging
import os
import pickle
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sofdata.bench.flow_bench import one_core

log = logging.getLogger(__name__)

H, W = 480, 640


def _rss_mb(field_name: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field_name + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


@dataclass
class StageFigures:
    seconds: float = 0.0
    rss_start_mb: float | None = None
    peak_rss_mb: float | None = None  # the process's peak RSS during this stage


@dataclass
class StoreBenchResult:
    cache_mb: float
    ratio: float
    trajectories: int = 0
    frames: int = 0
    source_bytes: int = 0
    decoded_bytes: int = 0
    frame_store_bytes: int = 0  # episodes/*/frames of the big store
    flow_store_bytes: int = 0
    flow_pairs: int = 0
    flow_size: str = ""
    store_bytes: int = 0  # the whole store directory
    stages: dict[str, StageFigures] = field(default_factory=dict)
    train_steps: int = 0
    train_stream_steps_per_s: float = 0.0
    proxy_size: str = ""
    proxy_store_bytes: int = 0
    train_stream_proxies_steps_per_s: float = 0.0
    # The streamed loader alone on the big store (cold chunk cache, its prefetch workers, no model): the rate
    # it could feed a trainer that needs no CPU (a GPU), against the in-memory training rate.
    loader_alone_steps_per_s: float = 0.0
    loader_alone_proxies_steps_per_s: float = 0.0
    small_frames: int = 0
    small_source_bytes: int = 0
    small_source_store_bytes: int = 0
    small_raw_store_bytes: int = 0
    small_train: dict[str, float] = field(default_factory=dict)  # mode -> steps/s
    reads: dict[str, float] = field(default_factory=dict)  # kind -> frames/s on one core (summed wall time)
    reads_median: dict[str, float] = field(default_factory=dict)  # 1 / median wall time per frame
    reads_cpu: dict[str, float] = field(default_factory=dict)  # frames per CPU second of the reading thread
    read_frames: int = 0

    @property
    def dataset_over_budget(self) -> float:
        return self.source_bytes / (self.cache_mb * 2**20)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["dataset_over_budget"] = round(self.dataset_over_budget, 2)
        d["store_frames_over_source"] = round(self.frame_store_bytes / max(1, self.source_bytes), 4)
        d["store_over_source"] = round(self.store_bytes / max(1, self.source_bytes), 4)
        d["flow_bytes_per_pair"] = round(self.flow_store_bytes / max(1, self.flow_pairs), 1)
        d["raw_store_over_source_small"] = round(self.small_raw_store_bytes / max(1, self.small_source_bytes), 3)
        for suffix, reads in (("", self.reads), ("_median", self.reads_median), ("_cpu", self.reads_cpu)):
            if reads.get("bare_imdecode"):
                d[f"read_source_over_bare{suffix}"] = round(reads["store_source"] / reads["bare_imdecode"], 3)
                d[f"read_raw_over_bare{suffix}"] = round(reads["store_raw"] / reads["bare_imdecode"], 3)
        if self.small_train.get("memory"):
            d["train_stream_over_memory"] = round(self.small_train["stream"] / self.small_train["memory"], 3)
            d["train_big_stream_over_memory"] = round(self.train_stream_steps_per_s / self.small_train["memory"], 3)
            d["loader_alone_over_memory_training"] = round(self.loader_alone_steps_per_s / self.small_train["memory"], 3)
            d["train_big_stream_proxies_over_memory"] = round(
                self.train_stream_proxies_steps_per_s / self.small_train["memory"], 3)
            d["loader_alone_proxies_over_memory_training"] = round(
                self.loader_alone_proxies_steps_per_s / self.small_train["memory"], 3)
        d["store_with_proxies_over_source"] = round((self.store_bytes + self.proxy_store_bytes)
                                                    / max(1, self.source_bytes), 4)
        return d


@contextmanager
def _stage(result: StoreBenchResult, name: str) -> Iterator[None]:
    _reset_peak()
    fig = StageFigures(rss_start_mb=_rss_mb("VmRSS"))
    t0 = time.perf_counter()
    try:
        yield
    finally:
        fig.seconds = time.perf_counter() - t0
        fig.peak_rss_mb = _rss_mb("VmHWM")
        result.stages[name] = fig
        log.info("bench store: %s %.1f s, peak RSS %s MB", name, fig.seconds, fig.peak_rss_mb)


class _Texture:
    """A smooth random texture larger than the frame, panned a few pixels per frame (flow-like motion)."""

    def __init__(self, seed: int, frames: int) -> None:
        rng = np.random.default_rng(seed)
        self.pad = 4 * frames + 16
        noise = rng.normal(size=(H + self.pad, W + self.pad, 3)).astype(np.float32)
        tex = cv2.GaussianBlur(noise, (0, 0), 1.6)
        self.tex = np.clip(128 + 55 * tex / tex.std(), 0, 255).astype(np.uint8)
        self.vx, self.vy = rng.uniform(1, 3), rng.uniform(-1.5, 1.5)

    def frame(self, i: int) -> np.ndarray:
        m = np.float32([[1, 0, -4 - self.vx * i], [0, 1, -(self.pad / 2) - self.vy * i]])
        return cv2.warpAffine(self.tex, m, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def write_trajectory(traj: Path, seed: int, frames: int, quality: int) -> int:
    """One BridgeData V2 raw trajectory folder; returns the bytes of its JPEGs."""
    cam = traj / "images0"
    cam.mkdir(parents=True, exist_ok=True)
    tex = _Texture(seed, frames)
    total = 0
    for t in range(frames):
        _, buf = cv2.imencode(".jpg", tex.frame(t), [cv2.IMWRITE_JPEG_QUALITY, quality])
        data = buf.tobytes()
        (cam / f"im_{t}.jpg").write_bytes(data)
        total += len(data)
    rng = np.random.default_rng(seed)
    with open(traj / "policy_out.pkl", "wb") as f:
        pickle.dump([{"actions": rng.normal(0, 0.1, 7).astype(np.float32)} for _ in range(frames - 1)], f)
    with open(traj / "obs_dict.pkl", "wb") as f:
        pickle.dump({"full_state": rng.normal(size=(frames, 7)), "time_stamp": 1000.0 + 0.2 * np.arange(frames)}, f)
    (traj / "lang.txt").write_text(f"move the object {['left', 'right', 'up', 'down'][seed % 4]}\nconfidence: 1\n")
    return total


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def _store_part_bytes(store_root: Path, part: str) -> int:
    return sum(_dir_bytes(ep / part) for ep in (store_root / "episodes").iterdir() if ep.is_dir())


def _steps_per_s(train: Callable[[Callable[[dict], None]], Any]) -> float:
    """Training rate between the first and the last periodic log (no data loading before, no eval after)."""
    marks: list[tuple[int, float]] = []
    train(lambda row: marks.append((int(row["step"]), time.perf_counter())))
    if len(marks) < 3:
        raise RuntimeError("bench store: too few steps to time training; raise --steps")
    (s0, t0), (s1, t1) = marks[0], marks[-2]  # the last row also holds the final evaluation
    return (s1 - s0) / (t1 - t0)


def loader_alone_steps_per_s(store_path: Path, cfg: Any, steps: int, cache_mb: float, seed: int = 1) -> float:
    """Batches per second of the tokenizer's streamed loader on its own: a fresh chunk cache, the prefetch
    workers of a training run, every batch built as training builds it, no model. A seed other than the
    training run's, so the rows are not the ones it just read."""
    from sofdata.skills.sampler import LoaderConfig, Prefetcher, stream_segments
    from sofdata.store import open_store
    from sofdata.train.runs import step_rng

    store = open_store(store_path)
    loader = replace(LoaderConfig.from_env(), mode="stream", cache_mb=cache_mb)
    data = stream_segments(store, store.resolve_product("flow", None), cfg.resolution, cfg.image_size, loader=loader)
    n = len(data)
    fetch = Prefetcher(lambda rows: data.batch(rows, cfg.horizon), num_samples=n, batch=cfg.batch, seed=seed,
                       steps=steps, workers=loader.workers, depth=loader.depth)
    t0 = time.perf_counter()
    try:
        for s in range(steps):
            rows = step_rng(seed, s).integers(0, n, cfg.batch)
            fetch(rows)
    finally:
        fetch.close()
    return steps / (time.perf_counter() - t0)


@contextmanager
def _env(**values: str) -> Iterator[None]:
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def random_reads(source_store: Path, raw_store: Path, frames: int, seed: int = 0) -> dict[str, dict[str, float]]:
    """Frames/s of random single-frame reads on one core: store (source codec), store (raw codec)
    and bare cv2.imdecode of the same JPEG bytes (held in memory), interleaved frame by frame.

    Three figures per kind, all from the same interleaved reads: ``wall`` (frames over the summed
    wall time), ``median`` (one over the median wall time per frame: a preemption by another
    process lands in one read and does not move it) and ``cpu`` (frames over the summed CPU time of
    this thread, user + system, file reads included: the rate on one core that is not shared).
    On a busy machine ``wall`` is mostly the other processes' time slices landing in one kind or
    another; ``median`` and ``cpu`` stay put.
    """
    from sofdata.store import open_store

    src, raw = open_store(source_store), open_store(raw_store)
    eps_src = {e.meta["source"]: e for e in src.episodes()}
    eps_raw = {e.meta["source"]: e for e in raw.episodes()}
    keys = sorted(set(eps_src) & set(eps_raw))
    rng = np.random.default_rng(seed)
    picks = [(keys[i], int(rng.integers(0, eps_src[keys[i]].num_frames))) for i in rng.integers(0, len(keys), frames)]
    jpegs = {(k, t): eps_src[k].frame_bytes(t) for k, t in picks}
    kinds = ("bare_imdecode", "store_source", "store_raw")
    wall: dict[str, list[float]] = {k: [] for k in kinds}
    cpu = dict.fromkeys(kinds, 0.0)
    clock, cpu_clock = time.perf_counter, time.thread_time

    def bare(k: str, t: int) -> None:
        if cv2.imdecode(np.frombuffer(jpegs[(k, t)], np.uint8), cv2.IMREAD_COLOR) is None:
            raise RuntimeError("bench store: bare cv2.imdecode failed")

    calls = {"bare_imdecode": bare, "store_source": lambda k, t: eps_src[k].frames(t, t + 1),
             "store_raw": lambda k, t: eps_raw[k].frames(t, t + 1)}
    with one_core():
        for k, t in picks[: min(20, len(picks))]:  # warm the page cache and the code paths
            for fn in calls.values():
                fn(k, t)
        for k, t in picks:
            for kind, fn in calls.items():
                c0, w0 = cpu_clock(), clock()
                fn(k, t)
                w1, c1 = clock(), cpu_clock()
                wall[kind].append(w1 - w0)
                cpu[kind] += c1 - c0
    n = len(picks)
    return {"wall": {k: n / sum(v) for k, v in wall.items()},
            "median": {k: 1.0 / float(np.median(v)) for k, v in wall.items()},
            "cpu": {k: n / max(cpu[k], 1e-9) for k in kinds}}


def bench_store(
    *, cache_mb: float = 100.0, ratio: float = 20.0, frames_per_traj: int = 40, quality: int = 90,
    flow_size: tuple[int, int] = (128, 160), dis_preset: str = "ultrafast", steps: int = 200,
    small_episodes: int = 8, small_steps: int = 75, small_repeats: int = 1, read_frames: int = 300, workdir: Path | None = None,
    keep: bool = False, on_progress: Callable[[str], None] | None = None,
) -> StoreBenchResult:
    from sofdata.flow.stage import FlowConfig, run_flow
    from sofdata.ingest.proxies import make_proxies
    from sofdata.ingest.stage import IngestOptions, ingest
    from sofdata.skills.model import preset
    from sofdata.skills.train import train_tokenizer

    say = on_progress or (lambda msg: log.info("bench store: %s", msg))
    base = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="sofdata-bench-store-"))
    base.mkdir(parents=True, exist_ok=True)
    raw_root, store, small_root = base / "bridge" / "raw", base / "big.zarr", base / "small" / "raw"
    for p in (base / "bridge", store, base / "small", base / "small_source.zarr", base / "small_raw.zarr",
              base / "runs"):
        shutil.rmtree(p, ignore_errors=True)
    res = StoreBenchResult(cache_mb=cache_mb, ratio=ratio, flow_size=f"{flow_size[0]}x{flow_size[1]}")
    budget = cache_mb * 2**20
    tiny = preset("tiny", horizon=8, batch=32)
    try:
        say(f"generating >= {ratio * cache_mb / 1024:.2f} GB of 480x640 JPEG trajectories in {base}")
        with _stage(res, "generate"):
            while res.source_bytes < ratio * budget:
                g = res.trajectories
                traj = raw_root / f"traj_group{g // 100}" / f"traj{g % 100}"
                res.source_bytes += write_trajectory(traj, g, frames_per_traj, quality)
                res.trajectories += 1
                res.frames += frames_per_traj
                if g < small_episodes:
                    shutil.copytree(traj, small_root / "traj_group0" / f"traj{g}")
        res.decoded_bytes = res.frames * H * W * 3
        say(f"{res.trajectories} trajectories, {res.frames} frames, {res.source_bytes / 2**30:.2f} GiB of JPEG")

        with _stage(res, "ingest"):
            rep = ingest("bridge", [raw_root], store, options=IngestOptions())
        if rep.errors:
            raise RuntimeError(f"bench store: ingest errors: {rep.errors[:3]}")
        res.frame_store_bytes = _store_part_bytes(store, "frames")
        say(f"ingested: frames take {res.frame_store_bytes / max(1, res.source_bytes):.3f}x the source bytes")

        with _stage(res, "flow"):
            frep = run_flow(store, FlowConfig("dis", {"preset": dis_preset}, size_hw=flow_size))
        res.flow_pairs = res.frames - res.trajectories
        res.flow_store_bytes = _store_part_bytes(store, "flow")
        res.store_bytes = _dir_bytes(store)
        say(f"flow {frep.version}: {res.flow_store_bytes / max(1, res.flow_pairs) / 1024:.1f} KiB per pair")

        with _stage(res, "train_stream"), _env(SOFDATA_LOADER="stream", SOFDATA_CACHE_MB=str(cache_mb)):
            res.train_steps = steps
            res.train_stream_steps_per_s = _steps_per_s(lambda on_log: train_tokenizer(
                store, base / "runs" / "big-stream", tiny, steps=steps, seed=0, eval_every=steps, on_log=on_log))
        say(f"tokenizer on the big store, streamed: {res.train_stream_steps_per_s:.2f} steps/s")

        res.loader_alone_steps_per_s = loader_alone_steps_per_s(store, tiny, steps, cache_mb)
        say(f"streamed loader alone on the big store: {res.loader_alone_steps_per_s:.2f} steps/s")

        res.proxy_size = f"{tiny.image_size}x{tiny.image_size}"
        with _stage(res, "proxies"):
            prep = make_proxies(store, [(tiny.image_size, tiny.image_size)])
        if prep.errors:
            raise RuntimeError(f"bench store: proxy errors: {prep.errors[:3]}")
        res.proxy_store_bytes = _store_part_bytes(store, "proxies")
        with _stage(res, "train_stream_proxies"), _env(SOFDATA_LOADER="stream", SOFDATA_CACHE_MB=str(cache_mb)):
            res.train_stream_proxies_steps_per_s = _steps_per_s(lambda on_log: train_tokenizer(
                store, base / "runs" / "big-stream-proxies", tiny, steps=steps, seed=0, eval_every=steps,
                on_log=on_log))
        res.loader_alone_proxies_steps_per_s = loader_alone_steps_per_s(store, tiny, steps, cache_mb)
        say(f"with proxies at {res.proxy_size} ({res.proxy_store_bytes / 2**20:.1f} MB): training "
            f"{res.train_stream_proxies_steps_per_s:.2f} steps/s, loader alone {res.loader_alone_proxies_steps_per_s:.2f}")

        small_src, small_raw = base / "small_source.zarr", base / "small_raw.zarr"
        ingest("bridge", [small_root], small_src, options=IngestOptions())
        ingest("bridge", [small_root], small_raw, options=IngestOptions(frame_codec="raw"))
        run_flow(small_src, FlowConfig("dis", {"preset": dis_preset}, size_hw=flow_size))
        res.small_frames = small_episodes * frames_per_traj
        res.small_source_bytes = sum(p.stat().st_size for p in small_root.rglob("im_*.jpg"))
        res.small_source_store_bytes = _store_part_bytes(small_src, "frames")
        res.small_raw_store_bytes = _store_part_bytes(small_raw, "frames")
        for mode in ("memory", "stream") * small_repeats:  # interleaved: a drifting machine hits both; best kept
            with _env(SOFDATA_LOADER=mode, SOFDATA_CACHE_MB=str(cache_mb)):
                rate = _steps_per_s(lambda on_log, mode=mode: train_tokenizer(
                    small_src, base / "runs" / f"small-{mode}-{time.monotonic_ns()}", tiny, steps=small_steps,
                    seed=0, eval_every=small_steps, on_log=on_log))
            res.small_train[mode] = max(res.small_train.get(mode, 0.0), rate)
        say(f"small store: {res.small_train}")

        res.read_frames = read_frames
        reads = random_reads(small_src, small_raw, read_frames)
        res.reads, res.reads_median, res.reads_cpu = reads["wall"], reads["median"], reads["cpu"]
        say(f"random reads, one core: {reads}")
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)
    return res
