"""`sofdata export lerobot`: any store as a LeRobot v3.0 dataset, episode by episode, appending on rerun.

Per episode: the frames as video (``observation.images.<camera>``), ``action``
and states (the store's main state as ``observation.state``, others as
``observation.<key>``), the language as its task, and on request a flow version
(an HSV colour-wheel video ``observation.flow.color``, the raw field
``flow.field`` at ``flow_size`` x ``flow_size`` working pixels as an
``Array3D`` of (dx, dy) planes (2, R, R), ``flow.valid``) and a skill version (``skill.codes``:
per frame the token ids of the segment starting there, -1 elsewhere). Every
feature has stats (``meta/stats.json``), so LeRobot's normalisation and its
ImageNet-stats default find an entry per camera.

No NaN anywhere: LeRobot has no missing value, and its policies train on
whatever ``action`` holds. A frame without an action (the last of T frames
with T-1 actions) holds the previous action with ``sofdata.has_action``
false. Action-free episodes (``--action-free``): ``separate`` (default) puts
them in a second dataset ``<out>-action-free`` with zero placeholder actions
and ``sofdata.has_action`` false throughout, so ``lerobot-train`` on ``<out>``
learns only recorded actions while the action-free episodes keep their flow
and skills; ``placeholder`` keeps them in ``<out>`` the same way (then train
with ``--dataset.episodes`` on the labeled ones); ``skip`` leaves them out.

The layout is drawn in ``lerobot_meta``; the per-episode work (the timing plan,
two chunked passes) is in ``lerobot_episode``.

So ``sofdata ingest mcap rec.mcap --store s.zarr && sofdata export lerobot
--store s.zarr --out ds/`` turns a ROS 2 recording into a LeRobot v3 dataset.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sofdata.errors import ConfigError, SofdataError, StoreError, item_line
from sofdata.export import lerobot_meta as M
from sofdata.export.lerobot_episode import (
    LAYOUT,
    READ_ERRORS,
    RESAMPLE_METHOD,
    TIMINGS,
    _Payload,
    _Spec,
    encode,
    episode_fingerprint,
    frame_table,
    gather,
)
from sofdata.export.lerobot_video import VideoWriter, even_size
from sofdata.store import Episode, Store, open_store
from sofdata.store.lineage import code_version, config_hash

log = logging.getLogger(__name__)

ACTION_FREE = ("separate", "placeholder", "skip")
# robot_type by source kind where the episodes do not name their robot (meta or extra ``robot_type``)
ROBOT_TYPES = {"metaworld": "sawyer", "bridge": "widowx", "libero": "panda", "libero-sim": "panda"}
# The store state that becomes LeRobot's observation.state when none is called that (first present wins).
MAIN_STATES = ("observation.state", "state", "obs", "full_state", "qpos", "joint_positions", "joint_states")


@dataclass(frozen=True)
class LeRobotExportConfig:
    fps: float | None = None  # None: the dataset's (on rerun), else the most common episode rate, rounded
    flow: str | None = None
    skills: str | None = None
    flow_size: int | None = None  # None: the dataset's (on rerun), else 32
    codec: Literal["h264", "av1"] | None = None  # None: the dataset's (on rerun), else h264
    crf: int = 18
    gop: int = 2
    file_size_mb: float = 100.0
    timing: str = "auto"  # auto: one dataset frame per source frame where the timing allows; resample: always
    action_free: str = "separate"
    # yuv420p: LeRobot's and the browsers' format; yuv444p keeps full colour resolution (PyAV 15, LeRobot 0.6.1's
    # decoder, upsamples 4:2:0 chroma coarsely: 34.9 dB against 38.7 dB on the Bridge check's frames)
    pix_fmt: str | None = None  # None: the dataset's (on rerun), else yuv420p

    def __post_init__(self) -> None:
        if self.pix_fmt not in (None, "yuv420p", "yuv444p"):
            raise ConfigError(f"--pix-fmt must be yuv420p or yuv444p, got {self.pix_fmt!r}")
        if self.timing not in TIMINGS:
            raise ConfigError(f"--timing must be one of {', '.join(TIMINGS)}, got {self.timing!r}")
        if self.action_free not in ACTION_FREE:
            raise ConfigError(f"--action-free must be one of {', '.join(ACTION_FREE)}, got {self.action_free!r}")
        if self.fps is not None and not self.fps > 0:
            raise ConfigError(f"--fps must be > 0, got {self.fps}")
        if self.flow_size is not None and self.flow_size < 2:
            raise ConfigError(f"--flow-size must be >= 2, got {self.flow_size}")
        if self.codec not in (None, "h264", "av1"):
            raise ConfigError(f"--codec must be h264 or av1, got {self.codec!r}")
        if not 0 <= self.crf <= 63 or self.gop < 1 or not self.file_size_mb > 0:
            raise ConfigError(f"crf must be in 0..63 (got {self.crf}), gop >= 1 (got {self.gop}) "
                              f"and the file size > 0 (got {self.file_size_mb})")


@dataclass
class LeRobotExportReport:
    out: Path
    fps: float
    exported: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    stale: list[str] = field(default_factory=list)  # changed in the store since they were exported
    errors: list[str] = field(default_factory=list)
    resampled: list[str] = field(default_factory=list)
    one_to_one: list[str] = field(default_factory=list)  # kept frame for frame off the grid (method one-to-one)
    short: list[tuple[str, int]] = field(default_factory=list)  # (id, frames) under ACT's default chunk
    left_out: list[str] = field(default_factory=list)  # action-free episodes, --action-free skip
    action_free: LeRobotExportReport | None = None  # the action-free dataset's report (--action-free separate)
    source_rates: list[float] = field(default_factory=list)  # the rates the episodes record (Hz)
    frames: int = 0
    seconds: float = 0.0


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if isinstance(err, SofdataError) else f"{type(err).__name__}: {text}"


def _common_fps(eps: list[Episode]) -> float:
    rates = Counter(max(1, round(float(e.fps))) for e in eps if e.fps)
    if not rates:
        gaps = np.concatenate([np.diff(e.timestamps()) for e in eps[:50]])
        gaps = gaps[gaps > 0]
        if not len(gaps):
            raise ConfigError("no episode records its fps and none has two frames to measure it from: pass --fps")
        median = float(np.median(gaps))
        raise ConfigError(f"no episode records its fps; its frames come every {median:.4g} s (median of "
                          f"{len(gaps)} intervals, {1 / median:.4g} Hz): pass --fps {max(1, round(1 / median))}")
    return float(max(rates.items(), key=lambda kv: (kv[1], kv[0]))[0])


def robot_type(eps: list[Episode]) -> str | None:
    """The robot the episodes name (``robot_type`` in their metadata or its extra, else their recorded
    embodiment's robot, lower case), else their source kind's; episodes of several arms give their names
    joined by ``+`` in sorted order (LeRobot keeps one robot_type per dataset)."""
    names = set()
    for e in eps:
        name = e.meta.get("robot_type") or (e.meta.get("extra") or {}).get("robot_type")
        if not name and e.embodiment and e.embodiment.get("robot"):
            name = str(e.embodiment["robot"]).lower()
        if name:
            names.add(str(name))
    if names:
        return "+".join(sorted(names))
    kinds = {e.meta.get("source_kind") for e in eps}
    return ROBOT_TYPES.get(kinds.pop()) if len(kinds) == 1 else None  # type: ignore[arg-type]


def state_features(eps: list[Episode]) -> tuple[dict[str, int], dict[str, str]]:
    """(feature -> dim, feature -> store key): the main store state becomes ``observation.state``."""
    dims: dict[str, int] = {}
    for e in eps:
        if any(k not in dims for k in e.meta.get("state_keys", [])):
            for k, v in e.states().items():
                dims.setdefault(k, int(v.shape[1]))
    if not dims:  # LeRobot's ACT reads observation.state whether or not the dataset has one (0.6.1,
        # modeling_act.py:433): a store without states gets a constant zero one, of 2 dimensions since LeRobot
        # loads a shape-[1] feature as a scalar, which ACT's and diffusion's state projections refuse
        return {M.STATE: 2}, {}
    main = next((k for k in MAIN_STATES if k in dims), next(iter(dims), None))
    keys = {(M.STATE if k == main else M.state_feature(k)): k for k in dims}
    return {f: dims[k] for f, k in sorted(keys.items())}, dict(sorted(keys.items()))


def new_spec(store: Store, eps: list[Episode], config: LeRobotExportConfig) -> _Spec:
    """The dataset's shared shape, from the episodes of its first export."""
    if not eps:
        raise ConfigError(f"{store.root} holds no episode to export")
    cams = {e.meta.get("camera", "") for e in eps}
    h, w = even_size(eps[0].height, eps[0].width)
    action_dim = next((int(e.meta.get("action_dim") or e.actions().shape[1]) for e in eps if e.has_actions), None)
    states, state_keys = state_features(eps)
    num_tokens = 0
    flow = store.resolve_product("flow", config.flow) if config.flow else None
    skills = store.resolve_product("skills", config.skills) if config.skills else None
    if skills:
        num_tokens = int(store.product_version("skills", skills).record["num_tokens"])
    return _Spec(fps=config.fps or _common_fps(eps), camera=M.camera_feature(cams.pop() if len(cams) == 1 else ""),
                 height=h, width=w, action_dim=action_dim, states=states, flow=flow,
                 flow_size=config.flow_size or 32, skills=skills, num_tokens=num_tokens, codec=config.codec or "h264",
                 crf=config.crf, gop=config.gop, state_keys=state_keys, timing=config.timing,
                 robot_type=robot_type(eps), layout=LAYOUT, pix_fmt=config.pix_fmt or "yuv420p")


def existing_spec(out: Path, record: dict[str, Any], config: LeRobotExportConfig) -> _Spec:
    """The spec a previous run fixed; options that would change it are an error, not a silent mix."""
    spec = _Spec(**record["spec"])
    if spec.layout != LAYOUT:
        raise ConfigError(f"{out} was exported by an older sofdata (layout {spec.layout}: NaN action rows, no "
                          f"sofdata.* columns); rerun with --overwrite to export it again in layout {LAYOUT}")
    asked = {"fps": config.fps, "flow": config.flow, "skills": config.skills, "codec": config.codec,
             "timing": config.timing, "pix_fmt": config.pix_fmt}
    if spec.flow:
        asked["flow_size"] = config.flow_size
    diff = [f"{k} {getattr(spec, k)!r} (asked {v!r})" for k, v in asked.items()
            if v != getattr(spec, k) and not (k in ("fps", "codec", "flow_size", "pix_fmt") and v is None)]
    if diff:
        raise ConfigError(f"{out} was exported with {', '.join(diff)}; rerun with the same options to append, "
                          "or choose a new --out (or --overwrite)")
    return spec


class _Batch:
    """The files one part of a run writes (one data file, one mp4 per video key, one episodes file)."""

    def __init__(self, out: Path, number: int, spec: _Spec) -> None:
        self.out, self.spec = out, spec
        self.where = M.chunk_file(number)
        self.dir = out / M.STAGING / f"batch-{number}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.data_rel = M.DATA_PATH.format(**self.where)
        self.video_rel = {k: M.VIDEO_PATH.format(video_key=k, **self.where) for k in spec.video_keys()}
        self.videos = {k: VideoWriter(self.dir / rel, spec.fps, (spec.height, spec.width), spec.codec, spec.crf,
                                      spec.gop, spec.pix_fmt) for k, rel in self.video_rel.items()}
        self.writer = None
        self.rows: list[dict[str, Any]] = []
        self.frames = 0

    def add(self, p: _Payload, episode_index: int, index0: int, task_index: int) -> None:
        import pyarrow.parquet as pq

        encode(p, self.spec, self.videos)
        table = frame_table(p, self.spec, episode_index, index0, task_index)
        for name in ("episode_index", "index", "task_index"):  # LeRobot keeps stats of these too
            p.stats[name] = M.array_stats(table.column(name).to_numpy())
        if self.writer is None:
            path = self.dir / self.data_rel
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, table.schema)
        self.writer.write_table(table)  # one row group per episode
        m, fps = len(p.src), self.spec.fps
        row: dict[str, Any] = {
            "episode_index": episode_index, "tasks": [p.task], "length": m, "dataset_from_index": index0,
            "dataset_to_index": index0 + m, "data/chunk_index": self.where["chunk_index"],
            "data/file_index": self.where["file_index"], "meta/episodes/chunk_index": self.where["chunk_index"],
            "meta/episodes/file_index": self.where["file_index"]}
        for k in self.videos:
            row.update({f"videos/{k}/chunk_index": self.where["chunk_index"],
                        f"videos/{k}/file_index": self.where["file_index"],
                        f"videos/{k}/from_timestamp": self.frames / fps,
                        f"videos/{k}/to_timestamp": (self.frames + m) / fps})
        row.update(M.stats_columns(p.stats))
        row.update({f"sofdata/{k}": v for k, v in p.provenance.items()})
        self.rows.append(row)
        self.frames += m

    def size_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.dir.rglob("*") if f.is_file())

    def commit(self, tasks: dict[str, int]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        for v in self.videos.values():
            v.close()
        self.writer.close()  # type: ignore[union-attr]
        for rel in [self.data_rel, *self.video_rel.values()]:
            dst = self.out / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(self.dir / rel, dst)
        M.write_tasks(self.out, tasks)
        keys = list(dict.fromkeys(k for r in self.rows for k in r))
        rel = M.EPISODES_PATH.format(**self.where)
        staged = self.dir / rel
        staged.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist([{k: r.get(k) for k in keys} for r in self.rows]), staged)
        (self.out / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(staged, self.out / rel)  # the commit point: these episodes are now exported
        shutil.rmtree(self.dir, ignore_errors=True)

    def abort(self) -> None:
        for v in self.videos.values():
            v.abort()
        if self.writer is not None:
            self.writer.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def _write_dataset_meta(out: Path, spec: _Spec, config: LeRobotExportConfig) -> dict[str, Any]:
    """info.json and stats.json recomputed from every episodes file (info.json last)."""
    rows = M.read_episode_rows(out)
    frames = sum(int(r["length"]) for r in rows)
    M.write_json_atomic(out / M.STATS, M.aggregate_stats(rows))
    info = {"codebase_version": M.CODEBASE_VERSION, "robot_type": spec.robot_type, "total_episodes": len(rows),
            "total_frames": frames, "total_tasks": len(M.read_tasks(out)), "chunks_size": M.CHUNKS_SIZE,
            "data_files_size_in_mb": config.file_size_mb, "video_files_size_in_mb": config.file_size_mb,
            "fps": int(spec.fps) if float(spec.fps).is_integer() else spec.fps,
            "splits": {"train": f"0:{len(rows)}"}, "data_path": M.DATA_PATH, "video_path": M.VIDEO_PATH,
            "features": spec.features()}
    M.write_json_atomic(out / M.INFO, info)
    return info


def _lineage(store: Store, spec: _Spec) -> dict[str, Any]:
    products = {}
    for kind, name in (("flow", spec.flow), ("skills", spec.skills)):
        if name:
            products[kind] = {"name": name, **store.product_version(kind, name).record}
    return {"format": "sofdata-lerobot-export", "spec": asdict(spec), "config_hash": config_hash(spec.identity()),
            "store": {"path": str(store.root), "created_at": store.meta.get("created_at"),
                      "schema_version": store.meta.get("schema_version")},
            "products": products, "resample_method": RESAMPLE_METHOD, "runs": []}


def _prepare_out(out: Path, overwrite: bool) -> dict[str, Any] | None:
    record = M.read_json(out / M.SOFDATA)
    if out.exists() and any(out.iterdir()) and record is None:
        raise ConfigError(f"{out} exists and is not a sofdata LeRobot export; choose an empty or new --out")
    if overwrite and record is not None:
        shutil.rmtree(out)
        record = None
    shutil.rmtree(out / M.STAGING, ignore_errors=True)  # a crashed run's batch (one writer per export)
    return record


def _not_exported(eps: list[Episode], rows: list[dict[str, Any]], spec: _Spec,
                  report: LeRobotExportReport) -> list[Episode]:
    """The episodes to export; the others are recorded as skipped (and stale if changed since)."""
    done = {r["sofdata/episode_id"]: r.get("sofdata/fingerprint") for r in rows}
    todo = []
    for ep in eps:
        if ep.id not in done:
            todo.append(ep)
            continue
        report.skipped.append(ep.id)
        if done[ep.id] != episode_fingerprint(ep, spec):
            report.stale.append(ep.id)
    return todo


class _Run:
    """One export run's loop state: the open batch, the running totals, the task table."""

    def __init__(self, out: Path, spec: _Spec, config: LeRobotExportConfig, rows: list[dict[str, Any]],
                 report: LeRobotExportReport) -> None:
        self.out, self.spec, self.config, self.report = out, spec, config, report
        self.tasks = M.read_tasks(out)
        self.episodes, self.frames = len(rows), sum(int(r["length"]) for r in rows)
        self.batch: _Batch | None = None

    def add(self, p: _Payload) -> None:
        if self.batch is None:
            self.batch = _Batch(self.out, M.next_file_number(self.out), self.spec)
        try:
            self.batch.add(p, self.episodes, self.frames, self.tasks.setdefault(p.task, len(self.tasks)))
        except READ_ERRORS as err:
            raise StoreError(f"episode {p.ep.id}: failed while encoding ({_one_line(err)}); the episodes "
                             "since the last committed file are discarded, rerun to resume") from err
        self.episodes, self.frames = self.episodes + 1, self.frames + len(p.src)
        self.report.exported.append(p.ep.id)
        self.report.frames += len(p.src)
        if p.method == "nearest":
            self.report.resampled.append(p.ep.id)
        elif p.method == "one-to-one":
            self.report.one_to_one.append(p.ep.id)
        if len(p.src) < M.ACT_CHUNK:
            self.report.short.append((p.ep.id, len(p.src)))
        if self.batch.size_bytes() >= self.config.file_size_mb * 2**20:
            self.commit()

    def commit(self) -> None:
        if self.batch is not None:
            self.batch.commit(self.tasks)
            self.batch = None
            _write_dataset_meta(self.out, self.spec, self.config)

    def abort(self) -> None:
        if self.batch is not None:
            self.batch.abort()
            self.batch = None


def action_free_dir(out: Path) -> Path:
    """Where ``--action-free separate`` puts the action-free episodes: a sibling dataset ``<out>-action-free``."""
    return out.with_name(f"{out.name}-action-free")


def export_lerobot(store_path: Any, out_dir: Any, config: LeRobotExportConfig = LeRobotExportConfig(), *,
                   episodes: list[str] | None = None, overwrite: bool = False,
                   on_episode: Callable[[str, str | None], None] | None = None) -> LeRobotExportReport:
    """Append the store's not yet exported episodes to the LeRobot v3.0 dataset at ``out_dir``.

    An episode that cannot be read becomes one line in ``report.errors`` and the others go on. With actions in
    some episodes only, ``config.action_free`` says where the others go (``report.action_free`` for a second
    dataset).
    """
    store = open_store(store_path)
    out = Path(out_dir).expanduser().resolve()
    eps = store.episodes(episodes)
    labeled, free = [e for e in eps if e.has_actions], [e for e in eps if not e.has_actions]
    if not (labeled and free) or config.action_free == "placeholder":
        return _export(store, out, eps, eps, config, overwrite, on_episode)
    if config.action_free == "skip":
        report = _export(store, out, labeled, eps, config, overwrite, on_episode)
        report.left_out = [e.id for e in free]
        return report
    report = _export(store, out, labeled, eps, config, overwrite, on_episode)
    side = action_free_dir(out)
    record = M.read_json(out / M.SOFDATA)  # the same spec for both (same features, mergeable)
    report.action_free = _export(store, side, free, eps, replace(config, fps=report.fps), overwrite, on_episode,
                                 spec=_Spec(**record["spec"]) if record else None)
    return report


def _export(store: Store, out: Path, eps: list[Episode], all_eps: list[Episode], config: LeRobotExportConfig,
            overwrite: bool, on_episode: Callable[[str, str | None], None] | None,
            spec: _Spec | None = None) -> LeRobotExportReport:
    t0 = time.perf_counter()
    record = _prepare_out(out, overwrite)
    if record:
        spec = existing_spec(out, record, config)
    elif spec is None:
        spec = new_spec(store, all_eps, config)
    record = record or _lineage(store, spec)
    rows = M.read_episode_rows(out)
    report = LeRobotExportReport(out, spec.fps)
    report.source_rates = sorted({round(float(e.fps), 3) for e in eps if e.fps})
    todo = _not_exported(eps, rows, spec, report)
    out.mkdir(parents=True, exist_ok=True)
    M.write_json_atomic(out / M.SOFDATA, record)
    run = _Run(out, spec, config, rows, report)
    try:
        for ep in todo:
            try:
                payload = gather(ep, store, spec)
            except READ_ERRORS as err:
                msg = item_line(f"episode {ep.id}", _one_line(err))
                log.debug("%s", msg)
                report.errors.append(msg)
                if on_episode:
                    on_episode(ep.id, msg)
                continue
            run.add(payload)
            if on_episode:
                on_episode(ep.id, None)
        run.commit()
    finally:
        run.abort()
    _write_dataset_meta(out, spec, config)  # also repairs info.json after a crash between its updates
    report.seconds = time.perf_counter() - t0
    record["runs"].append({"at": time.time(), "code_version": code_version(), "exported": len(report.exported),
                           "resampled": len(report.resampled), "errors": report.errors})
    M.write_json_atomic(out / M.SOFDATA, record)
    return report
