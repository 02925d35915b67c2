"""`sofdata bench scale-episodes`: what each stage costs per episode on a store of many tiny episodes.

Tiny BridgeData V2 raw trajectories (``frames`` JPEG frames of ``size`` x ``size`` pixels, actions,
states, a language line) are generated, then, one stage after the other in this process:

- ``ingest``: ``sofdata ingest bridge`` with the default frame codec (``source``: each JPEG is kept);
- ``ingest_rerun``: the same command again (nothing to do);
- ``flow``: DIS flow (ultrafast) at the frames' size;
- ``flow_rerun``: the same again (nothing to do);
- ``inspect``: what ``sofdata inspect`` reads (the store summary and its size on disk);
- ``status``: ``sofdata status``'s rows;
- ``verify``: ``sofdata verify`` (every chunk's checksum);
- ``loader_start``: the tokenizer's streamed loader built over the flow version (its segment index).

``compare_layouts`` then times ingest, its rerun, inspect, verify and a read of every frame (``frames``:
each episode's ``frames()`` through a fresh store handle) into fresh stores with the frames packed (one
shard file per episode, the default) and with one file per frame (the layout before packing), interleaved.

Per stage: seconds, milliseconds per episode, and the file operations it made, counted by wrapping the
``os`` / ``io`` functions every path of the store goes through (``open``, ``stat``, directory listings,
``mkdir``, renames, unlinks, fsyncs) for the stage's duration; after each writing stage, the files in
the store per episode. ``profile`` adds the top functions of a cProfile of each stage (by own time).
Small synthetic data on purpose: the figures are the per-episode constants of the layout, not pixels.
"""

from __future__ import annotations

import cProfile
import io
import logging
import os
import pickle
import pstats
import shutil
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

log = logging.getLogger(__name__)

_COUNTED = {
    # category: (module, attribute names)
    "open": (io, ("open",)),
    "os_open": (os, ("open",)),
    "stat": (os, ("stat", "lstat")),
    "listdir": (os, ("scandir", "listdir")),
    "mkdir": (os, ("mkdir",)),
    "rename": (os, ("rename", "replace")),
    "unlink": (os, ("unlink", "rmdir")),
    "fsync": (os, ("fsync",)),
}


@contextmanager
def count_file_ops() -> Iterator[Counter]:
    """Count calls of the file functions of ``os`` and ``io`` (every thread) while the block runs.

    pathlib, shutil, zarr's local store and ``open`` all call them through the module attribute, so
    wrapping the attribute counts them; C code that calls the OS directly (libjpeg, Blosc) is not counted
    and does not open store files by itself.
    """
    import builtins

    counts: Counter = Counter()
    lock = threading.Lock()
    saved: list[tuple[Any, str, Any]] = []

    def wrap(category: str, fn: Callable) -> Callable:
        def counted(*args: Any, **kwargs: Any) -> Any:
            with lock:
                counts[category] += 1
            return fn(*args, **kwargs)
        counted.__wrapped__ = fn  # type: ignore[attr-defined]
        return counted

    for category, (module, names) in _COUNTED.items():
        for name in names:
            original = getattr(module, name)
            saved.append((module, name, original))
            setattr(module, name, wrap(category, original))
    saved.append((builtins, "open", builtins.open))
    builtins.open = io.open  # the wrapped one
    try:
        yield counts
    finally:
        for module, name, original in reversed(saved):
            setattr(module, name, original)


@dataclass
class StageRow:
    seconds: float = 0.0
    ms_per_episode: float = 0.0
    file_ops: dict[str, int] = field(default_factory=dict)
    file_ops_per_episode: float = 0.0
    files_per_episode: float | None = None  # files in the store after the stage, over the episodes
    cpu_seconds: float = 0.0  # CPU time of this process (all threads) during the stage: less drift on a shared machine
    load: float | None = None  # the machine's 1-minute load average at the stage's end
    profile: list[str] = field(default_factory=list)  # top functions by own time, then store/ ones by cumulative


@dataclass
class ScaleEpisodesResult:
    episodes: int
    frames: int
    size: int
    stages: dict[str, StageRow] = field(default_factory=dict)
    store_files: int = 0
    store_bytes: int = 0
    files_by_part: dict[str, int] = field(default_factory=dict)  # store files by top-level part
    # ``compare_index``: every stage with the episode index off, on and trusted (store/index.py), each mode on
    # a fresh store, interleaved ``repeats`` times, best of each: stage -> off / on / trust rows, off over each
    index_ab: dict[str, dict[str, Any]] = field(default_factory=dict)
    # ``compare_layouts``: ingest and the stages that read frames or every file, with one file per frame
    # (SOFDATA_FRAME_LAYOUT=files, the layout before packing) and packed, each into a fresh store, interleaved
    # ``repeats`` times, best of each: stage -> files / packed rows and files over packed (seconds)
    layout_ab: dict[str, dict[str, Any]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def write_tiny_trajectory(traj: Path, seed: int, frames: int, size: int) -> None:
    """A BridgeData V2 raw trajectory of ``frames`` JPEG frames of size x size (a pattern panned along)."""
    cam = traj / "images0"
    cam.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(size=(size * 2, size * 2, 3)).astype(np.float32), (0, 0), 1.5)
    tex = np.clip(128 + 60 * tex / (tex.std() + 1e-6), 0, 255).astype(np.uint8)
    for t in range(frames):
        frame = np.ascontiguousarray(tex[t: t + size, t: t + size])
        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 90])
        if not ok:
            raise RuntimeError("bench scale-episodes: cv2.imencode failed")
        (cam / f"im_{t}.jpg").write_bytes(buf.tobytes())
    with open(traj / "policy_out.pkl", "wb") as f:
        pickle.dump([{"actions": rng.normal(0, 0.1, 7).astype(np.float32)} for _ in range(frames - 1)], f)
    with open(traj / "obs_dict.pkl", "wb") as f:
        pickle.dump({"full_state": rng.normal(size=(frames, 7)), "time_stamp": 1000.0 + 0.2 * np.arange(frames)}, f)
    (traj / "lang.txt").write_text(f"move the object {['left', 'right', 'up', 'down'][seed % 4]}\nconfidence: 1\n")


def store_files(root: Path) -> tuple[int, int, dict[str, int]]:
    """(files, bytes, files by top-level entry) of a store folder."""
    files, size, parts = 0, 0, Counter()
    for dirpath, _dirs, names in os.walk(root):
        rel = Path(dirpath).relative_to(root).parts
        part = rel[0] if rel else "(root)"
        for n in names:
            files += 1
            parts[part] += 1
            try:
                size += os.stat(os.path.join(dirpath, n)).st_size
            except OSError:
                pass
    return files, size, dict(parts)


def _top(profile: cProfile.Profile, n: int) -> list[str]:
    stream = io.StringIO()
    stats = pstats.Stats(profile, stream=stream)
    rows = []
    for (file, line, name), (_cc, calls, tottime, cumtime, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        rows.append((tottime, calls, cumtime, f"{Path(file).name}:{line}({name})"))
    rows.sort(reverse=True)
    own = [f"{tt * 1e3:9.1f} ms own {ct * 1e3:9.1f} ms cum {calls:8d} calls  {where}"
           for tt, calls, ct, where in rows[:n]]
    # the store's own functions by cumulative time: where the stage's time goes in sofdata's terms (the
    # time zarr spends in its I/O thread shows as lock waits of the caller)
    ours = sorted(((ct, tt, calls, f"{Path(file).parent.name}/{Path(file).name}:{line}({name})")
                   for (file, line, name), (_cc, calls, tt, ct, _c) in stats.stats.items()  # type: ignore[attr-defined]
                   if "/sofdata/store/" in file), reverse=True)
    return own + [f"{ct * 1e3:9.1f} ms cum {tt * 1e3:9.1f} ms own {calls:8d} calls  {where}"
                  for ct, tt, calls, where in ours[:n]]


def bench_scale_episodes(
    *, episodes: int = 1000, frames: int = 10, size: int = 32, profile: bool = False, top: int = 12,
    stages: tuple[str, ...] | None = None, compare_index: bool = False, repeats: int = 2,
    compare_layouts: bool = False, workdir: Path | None = None, keep: bool = False,
    on_progress: Callable[[str], None] | None = None,
) -> ScaleEpisodesResult:
    from sofdata.flow.stage import FlowConfig, run_flow
    from sofdata.ingest.stage import IngestOptions, ingest
    from sofdata.skills.sampler import LoaderConfig, stream_segments
    from sofdata.store import open_store
    from sofdata.store.status import store_status
    from sofdata.store.verify import verify_store

    say = on_progress or (lambda msg: log.info("bench scale-episodes: %s", msg))
    base = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="sofdata-bench-scale-episodes-"))
    base.mkdir(parents=True, exist_ok=True)
    raw, store = base / "bridge" / "raw", base / "tiny.zarr"
    res = ScaleEpisodesResult(episodes=episodes, frames=frames, size=size)
    flow_cfg = FlowConfig("dis", {"preset": "ultrafast"})

    def flow_version() -> str:
        return open_store(store).resolve_product("flow", None)

    def loader_start() -> Any:
        st = open_store(store)
        return stream_segments(st, st.resolve_product("flow", None), 8, size, loader=LoaderConfig(mode="stream"))

    def check_ingest(rep: Any) -> None:
        if rep.errors:
            raise RuntimeError(f"bench scale-episodes: ingest errors: {rep.errors[:3]}")

    plan: list[tuple[str, Callable[[], Any], bool]] = [
        ("ingest", lambda: check_ingest(ingest("bridge", [raw], store, options=IngestOptions())), True),
        ("ingest_rerun", lambda: check_ingest(ingest("bridge", [raw], store, options=IngestOptions())), False),
        ("flow", lambda: run_flow(store, flow_cfg), True),
        ("flow_rerun", lambda: run_flow(store, flow_cfg, name=flow_version()), False),
        ("inspect", lambda: (open_store(store).summary(), open_store(store).disk_bytes()), False),
        ("status", lambda: store_status(store), False),
        ("verify", lambda: verify_store(store), False),
        ("loader_start", loader_start, False),
    ]
    try:
        shutil.rmtree(base / "bridge", ignore_errors=True)
        shutil.rmtree(store, ignore_errors=True)
        say(f"generating {episodes} trajectories of {frames} frames {size}x{size} in {base}")
        for g in range(episodes):
            write_tiny_trajectory(raw / f"traj_group{g // 1000}" / f"traj{g % 1000}", g, frames, size)
        def timed(name: str, run: Callable[[], Any], with_profile: bool) -> StageRow:
            prof = cProfile.Profile() if with_profile else None
            with count_file_ops() as ops:
                c0, t0 = time.process_time(), time.perf_counter()
                if prof is not None:
                    prof.enable()
                try:
                    out = run()
                finally:
                    if prof is not None:
                        prof.disable()
                seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
            if name == "verify" and not out.ok:
                raise RuntimeError(f"bench scale-episodes: verify found damage: {out.damaged[:3]}")
            row = StageRow(seconds=seconds, ms_per_episode=1e3 * seconds / episodes, file_ops=dict(ops),
                           file_ops_per_episode=sum(ops.values()) / episodes, cpu_seconds=cpu,
                           load=os.getloadavg()[0] if hasattr(os, "getloadavg") else None)
            if prof is not None:
                row.profile = _top(prof, top)
            return row

        for name, run, writes in plan:
            if stages is not None and name not in stages and name not in ("ingest", "flow"):
                continue
            row = timed(name, run, profile)
            if writes:
                row.files_per_episode = store_files(store)[0] / episodes
            res.stages[name] = row
            say(f"{name:13s} {row.seconds:8.2f} s  {row.ms_per_episode:7.2f} ms/episode  "
                f"{row.file_ops_per_episode:7.1f} file ops/episode  CPU {row.cpu_seconds:7.2f} s  load {row.load}")
        res.store_files, res.store_bytes, res.files_by_part = store_files(store)
        if compare_layouts:
            _compare_layouts(res, raw, base, episodes, repeats, timed, say)
        if compare_index:
            _compare_index(res, raw, base, episodes, repeats, timed, say, stages)
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)
    return res


Stages = list[tuple[str, Callable[[], Any], bool]]  # (stage, run, writes)
Timed = Callable[[str, Callable[[], Any], bool], StageRow]


def best_of_modes(env: str, modes: tuple[str, ...], plan: Callable[[str], tuple[Path, Stages]], repeats: int,
                  timed: Timed, episodes: int) -> dict[str, dict[str, StageRow]]:
    """Every stage of ``plan`` under each of ``modes`` of the environment variable ``env``, on a fresh store
    per mode and repeat, the modes' order alternating over ``repeats`` (a shared machine drifts); the
    variable is restored after. ``plan(mode)``: (the store folder, [(stage, run, writes)]); a writing
    stage's row gets the files in the store per episode. Returns stage -> mode -> its fastest row."""
    best: dict[str, dict[str, StageRow]] = {}
    saved = os.environ.get(env)
    try:
        for r in range(repeats):
            for mode in modes[:: 1 if r % 2 == 0 else -1]:
                os.environ[env] = mode
                store, stages = plan(mode)
                shutil.rmtree(store, ignore_errors=True)
                for name, run, writes in stages:
                    row = timed(name, run, False)
                    if writes:
                        row.files_per_episode = store_files(store)[0] / episodes
                    slot = best.setdefault(name, {})
                    if mode not in slot or row.seconds < slot[mode].seconds:
                        slot[mode] = row
                shutil.rmtree(store, ignore_errors=True)
    finally:
        if saved is None:
            os.environ.pop(env, None)
        else:
            os.environ[env] = saved
    return best


def _compare_index(res: ScaleEpisodesResult, raw: Path, base: Path, episodes: int, repeats: int,
                   timed: Callable[[str, Callable[[], Any], bool], StageRow], say: Callable[[str], None],
                   stages: tuple[str, ...] | None) -> None:
    """Fill ``res.index_ab``: every stage with the episode index off (``SOFDATA_STORE_INDEX=0``: the tree is
    read, as before the index), on (``1``: checked, one stat per entry) and trusted (``trust``: no stat),
    each mode on a fresh store of the same trajectories built by its own ingest, the modes' order
    alternating over ``repeats``; best of each."""
    from sofdata.flow.stage import FlowConfig, run_flow
    from sofdata.ingest.stage import IngestOptions, ingest
    from sofdata.skills.sampler import LoaderConfig, stream_segments
    from sofdata.store import index, open_store
    from sofdata.store.status import store_status

    flow_cfg = FlowConfig("dis", {"preset": "ultrafast"})

    def plan(mode: str) -> tuple[Path, Stages]:
        s = base / f"index-{mode}.zarr"

        def loader() -> Any:
            st = open_store(s)
            return stream_segments(st, st.resolve_product("flow", None), 8, res.size,
                                   loader=LoaderConfig(mode="stream"))

        return s, [("ingest", lambda: ingest("bridge", [raw], s, options=IngestOptions()), True),
                   ("ingest_rerun", lambda: ingest("bridge", [raw], s, options=IngestOptions()), False),
                   ("flow", lambda: run_flow(s, flow_cfg), True),
                   ("flow_rerun", lambda: run_flow(s, flow_cfg), False),
                   ("inspect", lambda: (open_store(s).summary(), open_store(s).disk_bytes()), False),
                   ("status", lambda: store_status(s), False),
                   ("loader_start", loader, False)]

    best = best_of_modes(index.ENV, ("0", "1", "trust"), plan, repeats, timed, episodes)
    for name, rows in best.items():
        if stages is not None and name not in stages:
            continue
        off, on, trust = rows["0"], rows["1"], rows["trust"]
        res.index_ab[name] = {"off": asdict(off), "on": asdict(on), "trust": asdict(trust),
                              "off_over_on": off.seconds / max(on.seconds, 1e-9),
                              "off_over_trust": off.seconds / max(trust.seconds, 1e-9)}
        say(f"{name:13s} index off {off.ms_per_episode:7.3f} ms/ep {off.file_ops_per_episode:6.1f} ops/ep; "
            f"on (checked) {on.ms_per_episode:7.3f} ms/ep {on.file_ops_per_episode:6.1f} ops/ep "
            f"{off.seconds / max(on.seconds, 1e-9):.2f}x; trust {trust.ms_per_episode:7.3f} ms/ep "
            f"{trust.file_ops_per_episode:6.1f} ops/ep {off.seconds / max(trust.seconds, 1e-9):.2f}x")


def _compare_layouts(res: ScaleEpisodesResult, raw: Path, base: Path, episodes: int, repeats: int,
                     timed: Callable[[str, Callable[[], Any], bool], StageRow], say: Callable[[str], None]) -> None:
    """Fill ``res.layout_ab`` (see ScaleEpisodesResult): best of ``repeats`` per layout, the order alternating."""
    from sofdata.ingest.stage import IngestOptions, ingest
    from sofdata.store import layout, open_store
    from sofdata.store.verify import verify_store

    def frames_read(store: Path) -> int:
        st = open_store(store)
        return sum(len(ep.frames()) for ep in st.episodes())

    def plan(lay: str) -> tuple[Path, Stages]:
        s = base / f"layout-{lay}.zarr"
        return s, [("ingest", lambda: ingest("bridge", [raw], s, options=IngestOptions()), True),
                   ("ingest_rerun", lambda: ingest("bridge", [raw], s, options=IngestOptions()), False),
                   ("inspect", lambda: (open_store(s).summary(), open_store(s).disk_bytes()), False),
                   ("verify", lambda: verify_store(s), False),
                   ("frames", lambda: frames_read(s), False)]

    best = best_of_modes(layout.FRAME_LAYOUT_ENV, (layout.FILES, layout.PACKED), plan, repeats, timed, episodes)
    for name, rows in best.items():
        files, packed = rows[layout.FILES], rows[layout.PACKED]
        res.layout_ab[name] = {"files": asdict(files), "packed": asdict(packed),
                               "files_over_packed": files.seconds / max(packed.seconds, 1e-9)}
        extra = (f"; files/ep {files.files_per_episode:.1f} -> {packed.files_per_episode:.1f}"
                 if files.files_per_episode is not None and packed.files_per_episode is not None else "")
        say(f"{name:13s} one file per frame {files.ms_per_episode:7.2f} ms/ep {files.file_ops_per_episode:6.1f} ops/ep; "
            f"packed {packed.ms_per_episode:7.2f} ms/ep {packed.file_ops_per_episode:6.1f} ops/ep: "
            f"{files.seconds / max(packed.seconds, 1e-9):.2f}x{extra}")
