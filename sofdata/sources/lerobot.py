"""Local LeRobot datasets, layouts v2.1 (one parquet + mp4 per episode) and v3.0 (many episodes per file).

Frames are decoded from the mp4 files with PyAV by timestamp: each parquet
row's ``timestamp`` (plus, in v3.0, the episode's ``from_timestamp`` in the
shared video file) picks the nearest decoded frame. Tasks become the language;
``action``, ``observation.state`` and the other vector ``observation.*``
features are carried over, ``robot_type`` goes into the episode's extra. One
camera per store episode: ``--camera``, else the first ``observation.images.*``
video in info.json's order (the others are named in extra ``other_cameras``).

A sofdata export (``meta/sofdata.json``) is read back as it was written: the
true frame times of ``sofdata.timestamp``, the actions ``sofdata.has_action``
marks (the placeholders dropped), the store's own language and state names.

Held in memory at once: one episode's decoded frames and one data parquet file; a video whose
frames are over ``--max-frame-pixels``, or an episode over the episode budget, is refused before
decoding (``images.open_video``, ``images.check_decoded_frames``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import av
import numpy as np

from sofdata.errors import SourceError
from sofdata.sources.base import EpisodeFailure, EpisodeRecord, Unit, file_unit, register
from sofdata.sources.images import check_decoded_frames, open_video
from sofdata.store.lineage import file_fingerprint

SUPPORTED = ("v2.0", "v2.1", "v3.0")


def _read_parquet(path: Path) -> dict[str, list]:
    import pyarrow.parquet as pq

    if not path.exists():
        raise SourceError(f"missing parquet file {path}")
    return pq.read_table(path).to_pydict()


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def decode_by_timestamp(video: Path, times_s: np.ndarray, fps: float) -> np.ndarray:
    """Frames (T,H,W,3) RGB of ``video`` nearest to each of ``times_s`` (seconds into the file)."""
    if not video.exists():
        raise SourceError(f"missing video file {video}")
    tol = 0.5 / fps + 1e-4
    out: list[np.ndarray | None] = [None] * len(times_s)
    want = np.asarray(times_s, dtype=np.float64)
    try:
        with open_video(video) as c:  # frames over --max-frame-pixels are refused before any decode
            stream = c.streams.video[0]
            check_decoded_frames(len(want), stream, str(video))  # the episode is held whole: its budget
            start = max(0.0, float(want.min()) - 1.0)
            if start > 0:
                c.seek(int(start / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in c.decode(stream):
                t = float(frame.pts * stream.time_base)
                if t > want.max() + tol:
                    break
                hits = np.flatnonzero(np.abs(want - t) <= tol)
                if len(hits):
                    img = frame.to_ndarray(format="rgb24")
                    for h in hits:
                        out[h] = img
    except av.error.FFmpegError as err:
        raise SourceError(f"{video}: cannot decode ({err})") from err
    missing = [i for i, f in enumerate(out) if f is None]
    if missing:
        raise SourceError(f"{video}: no frame near t={want[missing[0]]:.3f}s ({len(missing)} of {len(want)} missing)")
    return np.stack(out)  # type: ignore[arg-type]


class LeRobotSource:
    name = "lerobot"

    def __init__(self, camera: str | None = None) -> None:
        self.camera = camera

    def units(self, paths: list[Path]) -> list[Unit]:
        return [file_unit(self.name, Path(p)) for p in paths]

    def fingerprint(self, unit: Unit) -> str:
        path = Path(unit.path)
        if not (path / "meta" / "info.json").exists():
            raise SourceError("not a LeRobot dataset folder (no meta/info.json)")
        return file_fingerprint(path / "meta")

    def _info(self, root: Path) -> dict[str, Any]:
        info = json.loads((root / "meta" / "info.json").read_text())
        version = info.get("codebase_version")
        if version not in SUPPORTED:
            raise SourceError(f"unknown LeRobot codebase_version {version!r} (supported: {', '.join(SUPPORTED)})")
        return info

    def _camera(self, info: dict[str, Any]) -> str:
        feats = info.get("features", {})
        cams = [k for k, v in feats.items() if v.get("dtype") == "video"]
        main = [k for k in cams if k.startswith("observation.images.")] or cams
        key = self.camera or (main[0] if main else None)
        if key is None:
            raise SourceError("no video feature: sofdata reads LeRobot datasets whose frames are videos")
        if key not in feats:
            raise SourceError(f"no feature {key!r} (cameras: {', '.join(cams) or 'none'})")
        if feats[key].get("dtype") != "video":
            raise SourceError(f"feature {key!r} is not a camera (dtype {feats[key].get('dtype')!r}); "
                              f"cameras: {', '.join(cams) or 'none'}")
        return key

    def read(self, unit: Unit) -> Iterator[EpisodeRecord | EpisodeFailure]:
        root = Path(unit.path)
        info = self._info(root)
        cam = self._camera(info)
        fps = float(info["fps"])
        self._origin = _sofdata_origin(root)
        feats = info.get("features", {})
        self._extra = {"robot_type": info.get("robot_type"),
                       "other_cameras": [k for k, v in feats.items() if v.get("dtype") == "video" and k != cam]}
        self._states = [k for k, v in feats.items() if k.startswith("observation.") and v.get("dtype") in
                        ("float32", "float64", "int64", "int32") and len(v.get("shape") or ()) == 1]
        if info["codebase_version"] == "v3.0":
            yield from self._read_v3(root, info, cam, fps)
        else:
            yield from self._read_v2(root, info, cam, fps)

    def _record(self, key: str, frames: np.ndarray, table: dict[str, list], rows: np.ndarray, task: str,
                fps: float, cam: str, extra: dict, ep_row: dict | None = None) -> EpisodeRecord:
        origin = getattr(self, "_origin", {})
        true_ts = "sofdata.timestamp" in table
        ts = np.asarray(table["sofdata.timestamp" if true_ts else "timestamp"], dtype=np.float64)[rows]
        actions = np.asarray([table["action"][i] for i in rows], np.float32) if "action" in table else None
        if actions is not None and "sofdata.has_action" in table:  # a sofdata export: placeholders marked
            has = np.asarray(table["sofdata.has_action"], bool)[rows]
            n = int(has.sum())
            actions = None if not n else actions[:n] if has[:n].all() and n >= len(has) - 1 else actions
        elif actions is not None:  # sofdata exports before layout 2 wrote NaN where an episode had no action
            missing = np.isnan(actions).all(1)
            if missing.all():
                actions = None
            elif missing[-1] and not missing[:-1].any():  # T frames, T-1 actions (BridgeData)
                actions = actions[:-1]
        states = {}
        names = origin.get("state_keys")
        for feat in [k for k in getattr(self, "_states", ["observation.state"]) if k in table]:
            if names is not None and feat not in names:
                continue  # a sofdata export's stand-in (a store without states gets a zero observation.state)
            states[(names or {}).get(feat, feat)] = np.asarray([table[feat][i] for i in rows], np.float32)
        language = task
        if ep_row is not None and isinstance(ep_row.get("sofdata/language"), str):
            language = ep_row["sofdata/language"]  # the store's own (a task was made up for an empty one)
        extra = {**getattr(self, "_extra", {}), **extra}
        return EpisodeRecord.from_arrays(key, frames, ts - ts[0], language=language, task=language, fps=fps,
                                         camera=cam, actions=actions, states=states, extra=extra, lossy_source=True)

    def _read_v2(self, root: Path, info: dict, cam: str, fps: float) -> Iterator[EpisodeRecord | EpisodeFailure]:
        chunk_size = int(info.get("chunks_size", 1000))
        tasks = {r["task_index"]: r["task"] for r in _rows(root / "meta" / "tasks.jsonl")}
        data_tpl = info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
        video_tpl = info.get("video_path", "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
        for ep in _rows(root / "meta" / "episodes.jsonl"):
            e = int(ep["episode_index"])
            key = f"episode_{e:06d}"
            try:
                fmt = {"episode_chunk": e // chunk_size, "episode_index": e, "video_key": cam}
                table = _read_parquet(root / data_tpl.format(**fmt))
                rows = np.arange(len(table["timestamp"]))
                frames = decode_by_timestamp(root / video_tpl.format(**fmt), np.asarray(table["timestamp"]), fps)
                task = (ep.get("tasks") or [tasks.get(table.get("task_index", [0])[0], "")])[0]
                yield self._record(key, frames, table, rows, task, fps, cam, {"lerobot": info["codebase_version"],
                                                                               "episode_index": e})
            except SourceError as err:
                yield EpisodeFailure(key, str(err))

    def _read_v3(self, root: Path, info: dict, cam: str, fps: float) -> Iterator[EpisodeRecord | EpisodeFailure]:
        tasks_tab = _read_parquet(root / "meta" / "tasks.parquet")
        task_names = tasks_tab.get("task") or tasks_tab.get("__index_level_0__") or []
        tasks = dict(zip(tasks_tab["task_index"], task_names))
        ep_rows: list[dict] = []
        for f in sorted((root / "meta" / "episodes").rglob("*.parquet")):
            t = _read_parquet(f)
            ep_rows += [{k: t[k][i] for k in t} for i in range(len(t["episode_index"]))]
        data_tpl = info.get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
        video_tpl = info.get("video_path", "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
        tables: dict[Path, dict] = {}
        for ep in sorted(ep_rows, key=lambda r: r["episode_index"]):
            e = int(ep["episode_index"])
            key = f"episode_{e:06d}"
            try:
                dpath = root / data_tpl.format(chunk_index=ep.get("data/chunk_index", 0),
                                               file_index=ep.get("data/file_index", 0))
                if dpath not in tables:
                    tables = {dpath: _read_parquet(dpath)}  # one data file in memory at a time
                table = tables[dpath]
                rows = np.flatnonzero(np.asarray(table["episode_index"]) == e)
                vpath = root / video_tpl.format(video_key=cam, chunk_index=ep.get(f"videos/{cam}/chunk_index", 0),
                                                file_index=ep.get(f"videos/{cam}/file_index", 0))
                offset = float(ep.get(f"videos/{cam}/from_timestamp", 0.0))
                frames = decode_by_timestamp(vpath, offset + np.asarray(table["timestamp"])[rows], fps)
                names = ep.get("tasks") or [tasks.get(table["task_index"][rows[0]], "")]
                yield self._record(key, frames, table, rows, str(names[0]), fps, cam,
                                   {"lerobot": "v3.0", "episode_index": e}, ep)
            except (SourceError, KeyError) as err:
                yield EpisodeFailure(key, str(err))


def _sofdata_origin(root: Path) -> dict[str, Any]:
    """What a sofdata export's meta/sofdata.json says about the store it came from (empty for other datasets)."""
    path = root / "meta" / "sofdata.json"
    try:
        doc = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, json.JSONDecodeError):
        return {}
    spec = doc.get("spec") if isinstance(doc, dict) else None
    keys = spec.get("state_keys") if isinstance(spec, dict) else None
    return {"state_keys": {str(k): str(v) for k, v in keys.items()} if isinstance(keys, dict) else None}


register("lerobot")(LeRobotSource)
