"""The LeRobot v3.0 dataset layout as `sofdata export lerobot` writes it: paths, metadata, statistics.

Layout facts from LeRobot's v3.0 format (see ``../shared/reference/FORMATS.md``)::

    DIR/
      meta/info.json                              codebase_version "v3.0", fps, features, totals, path templates
      meta/stats.json                             per feature: min, max, mean, std, count over all frames
      meta/tasks.parquet                          task_index, task
      meta/episodes/chunk-CCC/file-FFF.parquet    one row per episode: length, index range, file pointers,
                                                  per-episode stats, sofdata/* provenance columns
      meta/sofdata.json                           export config, store identity, product lineage
      data/chunk-CCC/file-FFF.parquet             one row per frame (timestamp, indices, action, state, ...)
      videos/<video_key>/chunk-CCC/file-FFF.mp4   frames of many episodes end to end

Every export run writes NEW files (a *batch*: one data file, one mp4 per video
key and one episodes file, all with the same file number) and never rewrites
an old one, so a rerun only appends. A batch is built under ``DIR/.staging/``
and moved into place file by file, episodes file last; ``info.json`` and
``stats.json`` are then recomputed from all episodes files. The episodes files
are the record of what is exported: a crash before them leaves unreferenced
files that the next run numbers past.
"""

from __future__ import annotations

import json
import os
import re
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.errors import ConfigError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
SOFDATA = "meta/sofdata.json"
STAGING = ".staging"

# Feature names beyond the camera and LeRobot's bookkeeping columns.
ACTION = "action"
STATE = "observation.state"
FLOW_COLOR = "observation.flow.color"
# The flow field and its flag are no observations (a field needs the next frame), so they carry no `observation.`
# prefix: LeRobot's policies take every `observation.*` feature as a state input and normalise it (a bool one
# fails). The colour video is a video feature, which LeRobot's policies take as a camera whatever its name.
FLOW_FIELD = "flow.field"
FLOW_VALID = "flow.valid"
SKILL_CODES = "skill.codes"
# sofdata's own per-frame columns: no `observation.` or `action` prefix, so LeRobot's policies leave them alone.
HAS_ACTION = "sofdata.has_action"  # false where `action` holds a placeholder (no action recorded for the frame)
SOURCE_TIME = "sofdata.timestamp"  # the frame's true time, seconds from its episode's first frame
SOURCE_FRAME = "sofdata.source_frame"  # the store frame it shows
# ACT's default chunk: LeRobot pads shorter episodes (action_is_pad); `lerobot-doctor gate --policy act` flags them.
ACT_CHUNK = 100
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")

_FILE_RE = re.compile(r"file-(\d+)\.(parquet|mp4)$")


def chunk_file(n: int) -> dict[str, int]:
    """The n-th file of a kind -> its chunk and file numbers (CHUNKS_SIZE files per chunk folder)."""
    return {"chunk_index": n // CHUNKS_SIZE, "file_index": n % CHUNKS_SIZE}


def next_file_number(root: Path) -> int:
    """One past the highest file number anywhere under data/, videos/ and meta/episodes/."""
    top = -1
    for sub in ("data", "videos", "meta/episodes"):
        base = root / sub
        if not base.is_dir():
            continue
        for p in base.rglob("file-*"):
            m = _FILE_RE.search(p.name)
            chunk = re.search(r"chunk-(\d+)", str(p.parent.name))
            if m and chunk:
                top = max(top, int(chunk.group(1)) * CHUNKS_SIZE + int(m.group(1)))
    return top + 1


def state_feature(key: str) -> str:
    """Store state key -> LeRobot feature name (``observation.state`` stays; others get the prefix)."""
    return key if key.startswith("observation.") else f"observation.{key}"


def camera_feature(camera: str) -> str:
    if camera.startswith("observation.images."):
        return camera
    cleaned = re.sub(r"[^A-Za-z0-9_]+", "_", camera).strip("_")
    return f"observation.images.{cleaned or 'main'}"


def video_info(height: int, width: int, fps: float, codec: str, pix_fmt: str = "yuv420p") -> dict[str, Any]:
    return {"video.height": height, "video.width": width, "video.codec": codec, "video.pix_fmt": pix_fmt,
            "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}


def write_json_atomic(path: Path, doc: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=_json_default))
    os.replace(tmp, path)


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path}: corrupt JSON ({err}); delete the export folder and export again") from err


def read_episode_rows(root: Path) -> list[dict[str, Any]]:
    """All rows of meta/episodes/*/*.parquet, sorted by episode_index."""
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        rows += pq.read_table(f).to_pylist()
    return sorted(rows, key=lambda r: r["episode_index"])


def read_tasks(root: Path) -> dict[str, int]:
    import pyarrow.parquet as pq

    path = root / TASKS
    if not path.exists():
        return {}
    t = pq.read_table(path).to_pydict()
    return dict(zip(t["task"], t["task_index"]))


def write_tasks(root: Path, tasks: dict[str, int]) -> None:
    """tasks.parquet as LeRobot writes it: a pandas frame indexed by the task text, column task_index."""
    import pandas as pd

    items = sorted(tasks.items(), key=lambda kv: kv[1])
    frame = pd.DataFrame({"task_index": [i for _, i in items]}, index=pd.Index([t for t, _ in items], name="task"))
    tmp = root / "meta" / f".tasks.{uuid.uuid4().hex[:8]}.parquet"
    tmp.parent.mkdir(parents=True, exist_ok=True)
    frame.to_parquet(tmp)
    os.replace(tmp, root / TASKS)


# statistics ---------------------------------------------------------------
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # as LeRobot 0.6 writes them
STAT_NAMES = ("min", "max", "mean", "std", "count")


def array_stats(x: np.ndarray) -> dict[str, list]:
    """Stats over axis 0 of (N, ...) values, shaped as the feature ((N,) values give shape [1]), NaN rows left out."""
    x = np.asarray(x, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    keep = ~np.isnan(x.reshape(len(x), -1)).any(1) if len(x) else np.zeros(0, bool)
    x = x[keep]
    if not len(x):
        return {}
    out = {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
           "std": x.std(0).tolist(), "count": [len(x)]}
    qs = np.quantile(x, list(QUANTILES.values()), axis=0)
    out.update({name: q.tolist() for name, q in zip(QUANTILES, qs)})
    return out


class ImageStats:
    """Running per-channel stats of uint8 RGB frames in [0, 1], shaped (3,1,1) as LeRobot writes them.

    Kept as one 256-bin histogram per channel: exact (quantiles too), and 13x faster than summing float copies of
    the pixels (64 frames of 128x128: 32 ms against 419 ms), which was 40% of an export's time.
    """

    _LEVELS = np.arange(256) / 255.0

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), np.int64)

    def add(self, frames: np.ndarray) -> None:
        for c in range(3):
            self.hist[c] += np.bincount(frames[..., c].ravel(), minlength=256)

    def result(self, frames: int) -> dict[str, list]:
        n = self.hist.sum(1)
        if not n.all():
            return {}
        v = self._LEVELS
        mean = (self.hist * v).sum(1) / n
        std = np.sqrt(np.maximum((self.hist * v**2).sum(1) / n - mean**2, 0))
        lo = np.array([v[np.flatnonzero(h)[0]] for h in self.hist])
        hi = np.array([v[np.flatnonzero(h)[-1]] for h in self.hist])
        cum = np.cumsum(self.hist, 1) / n[:, None]

        def shaped(x: np.ndarray) -> list:
            return x.reshape(3, 1, 1).tolist()

        out = {"min": shaped(lo), "max": shaped(hi), "mean": shaped(mean), "std": shaped(std),
               "count": [int(frames)]}
        for name, q in QUANTILES.items():  # the lowest level whose cumulative share reaches q
            out[name] = shaped(v[np.argmax(cum >= q - 1e-12, axis=1)])
        return out


def stats_columns(stats: dict[str, dict[str, list]]) -> dict[str, list]:
    """Per-episode stats as flat episodes-parquet columns ``stats/<feature>/<stat>`` (as LeRobot v3)."""
    return {f"stats/{feat}/{name}": v for feat, s in stats.items() for name, v in s.items()}


def aggregate_stats(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Combine per-episode stats: count-weighted means, pooled variance, global min and max."""
    by_feat: dict[str, list[dict[str, np.ndarray]]] = {}
    for row in rows:
        feats: dict[str, dict[str, np.ndarray]] = {}
        for col, value in row.items():
            if not col.startswith("stats/") or value is None:
                continue
            feat_name, _, stat = col[len("stats/"):].rpartition("/")
            feats.setdefault(feat_name, {})[stat] = np.asarray(value, np.float64)
        for feat_name, s in feats.items():
            if set(STAT_NAMES) <= set(s):
                by_feat.setdefault(feat_name, []).append(s)
    out = {}
    for feat_name, parts in by_feat.items():
        n = np.array([p["count"][0] for p in parts])
        w = (n / n.sum()).reshape(-1, *([1] * parts[0]["mean"].ndim))
        means = np.stack([p["mean"] for p in parts])
        mean = (w * means).sum(0)
        var = (w * (np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(0)
        out[feat_name] = {"min": np.min([p["min"] for p in parts], 0).tolist(),
                          "max": np.max([p["max"] for p in parts], 0).tolist(),
                          "mean": mean.tolist(), "std": np.sqrt(var).tolist(), "count": [int(n.sum())]}
        for q in QUANTILES:  # LeRobot's rule: the count-weighted mean of the episodes' quantiles
            if all(q in p for p in parts):
                out[feat_name][q] = (w * np.stack([p[q] for p in parts])).sum(0).tolist()
    return out


def validate_layout(root: Path) -> list[str]:
    """Check an export against the v3.0 layout facts; returns the problems found (empty when valid)."""
    import pyarrow.parquet as pq

    problems: list[str] = []
    info = read_json(root / INFO)
    if info is None:
        return [f"{root}: no {INFO}"]
    for key in ("codebase_version", "fps", "features", "total_episodes", "total_frames", "data_path",
                "video_path", "splits"):
        if key not in info:
            problems.append(f"info.json lacks {key!r}")
    if info.get("codebase_version") != CODEBASE_VERSION:
        problems.append(f"codebase_version {info.get('codebase_version')!r} != {CODEBASE_VERSION!r}")
    if not (root / TASKS).exists():
        problems.append(f"no {TASKS}")
    rows = read_episode_rows(root)
    if len(rows) != info.get("total_episodes"):
        problems.append(f"{len(rows)} episode rows but total_episodes {info.get('total_episodes')}")
    videos = [k for k, v in info.get("features", {}).items() if v.get("dtype") == "video"]
    frames = 0
    for r in rows:
        frames += r["length"]
        if r["dataset_to_index"] - r["dataset_from_index"] != r["length"]:
            problems.append(f"episode {r['episode_index']}: index range does not match length")
        data = root / info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
        if not data.exists():
            problems.append(f"episode {r['episode_index']}: missing {data.relative_to(root)}")
        for k in videos:
            v = root / info["video_path"].format(video_key=k, chunk_index=r[f"videos/{k}/chunk_index"],
                                                 file_index=r[f"videos/{k}/file_index"])
            if not v.exists():
                problems.append(f"episode {r['episode_index']}: missing {v.relative_to(root)}")
            span = r[f"videos/{k}/to_timestamp"] - r[f"videos/{k}/from_timestamp"]
            if abs(span - r["length"] / info["fps"]) > 1e-6:
                problems.append(f"episode {r['episode_index']}: video span {span} != length / fps")
    if frames != info.get("total_frames"):
        problems.append(f"{frames} frames in episodes but total_frames {info.get('total_frames')}")
    for f in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        cols = set(pq.read_schema(f).names)
        missing = [c for c in INDEX_COLUMNS if c not in cols]
        if missing:
            problems.append(f"{f.relative_to(root)}: missing columns {missing}")
    return problems
