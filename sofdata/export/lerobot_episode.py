"""One episode of the LeRobot export: the resampling plan, the checked first pass, the encoding pass.

Timestamps are honest: LeRobot decodes frame k at k/fps, so an episode whose
timestamps are not already on that grid (another rate, dropped frames, jitter
over a quarter frame) is resampled to it by taking the source frame nearest in
time; frames, actions, states, flow and tokens follow the same choice. The
method, the source rate and the largest time error go into the episode's row.

Memory: an episode is read twice, in chunks of at most 64 source frames: once
to check every array it contributes and gather the small per-frame columns,
once to encode video. So a corrupt product fails its episode alone, before
anything of it reaches the shared files.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sofdata.errors import ConfigError, ProductError, SofdataError
from sofdata.export import lerobot_meta as M
from sofdata.export.lerobot_video import VideoWriter, fit_frames
from sofdata.store import Episode, Store
from sofdata.store.lineage import config_hash

RESAMPLE_METHOD = ("nearest: output frame k (time k/fps) takes the source frame nearest in time; frames, actions, "
                   "states, flow and skill tokens follow it. Episodes already on the grid (|t - k/fps| <= "
                   "0.25/fps for every frame) are copied 1:1 (method 'none').")
_SPAN = 64  # source frames read at once
# What reading a damaged store array can raise (zarr, numcodecs and numpy share no error root).
READ_ERRORS = (SofdataError, OSError, ValueError, RuntimeError, KeyError, IndexError, TypeError)


@contextmanager
def reading(what: str) -> Iterator[None]:
    """Re-raise a read failure as one ProductError line that says what was being read."""
    try:
        yield
    except SofdataError:
        raise
    except READ_ERRORS as err:
        detail = " ".join(str(err).split())
        raise ProductError(f"cannot read {what} ({type(err).__name__}: {detail})") from err


def resample_plan(timestamps: np.ndarray, fps: float) -> tuple[np.ndarray, str, float]:
    """Source frame for each output frame k (time k/fps), the method, and the largest time error (s)."""
    ts = np.asarray(timestamps, np.float64) - float(timestamps[0])
    n = len(ts)
    err = float(np.abs(ts - np.arange(n) / fps).max()) if n else 0.0
    if err <= 0.25 / fps:
        return np.arange(n), "none", err
    grid = np.arange(int(np.floor(ts[-1] * fps + 1e-6)) + 1) / fps
    hi = np.clip(np.searchsorted(ts, grid), 1, n - 1)
    src = np.where(np.abs(ts[hi - 1] - grid) <= np.abs(ts[hi] - grid), hi - 1, hi)
    return src, "nearest", float(np.abs(ts[src] - grid).max())


@dataclass
class _Spec:
    """What every episode of the dataset shares: rate, shapes, products. Fixed by the first run."""

    fps: float
    camera: str
    height: int
    width: int
    action_dim: int | None
    states: dict[str, int]
    flow: str | None
    flow_size: int
    skills: str | None
    num_tokens: int
    codec: str
    crf: int
    gop: int

    def identity(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if k not in ("crf", "gop")}

    def video_keys(self) -> list[str]:
        return [self.camera] + ([M.FLOW_COLOR] if self.flow else [])

    def columns(self) -> dict[str, tuple[str, list[int]]]:
        """Non-index per-frame columns: name -> (dtype, shape)."""
        cols: dict[str, tuple[str, list[int]]] = {}
        if self.action_dim:
            cols[M.ACTION] = ("float32", [self.action_dim])
        for name, dim in self.states.items():
            cols[name] = ("float32", [dim])
        if self.flow:
            cols[M.FLOW_FIELD] = ("float32", [self.flow_size, self.flow_size, 2])
            cols[M.FLOW_VALID] = ("bool", [1])
        if self.skills:
            cols[M.SKILL_CODES] = ("int64", [self.num_tokens])
        return cols

    def features(self) -> dict[str, Any]:
        feats: dict[str, Any] = {}
        for key in self.video_keys():
            feats[key] = {"dtype": "video", "shape": [self.height, self.width, 3],
                          "names": ["height", "width", "channels"],
                          "info": M.video_info(self.height, self.width, self.fps, self.codec)}
        for name, (dtype, shape) in self.columns().items():
            feats[name] = {"dtype": dtype, "shape": shape, "names": None}
        for name in M.INDEX_COLUMNS:
            feats[name] = {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1], "names": None}
        return feats

    def schema(self):
        import pyarrow as pa

        fields = [pa.field("timestamp", pa.float32())] + [pa.field(n, pa.int64()) for n in M.INDEX_COLUMNS[1:]]
        for name, (dtype, shape) in self.columns().items():
            t = pa.bool_() if dtype == "bool" else pa.from_numpy_dtype(np.dtype(dtype))
            if shape != [1] or dtype != "bool":
                for d in reversed(shape):
                    t = pa.list_(t, d)
            fields.append(pa.field(name, t))
        return pa.schema(fields)


def _fixed_list(x: np.ndarray):
    """(m, d1, ..., dk) numpy -> an Arrow column of nested fixed-size lists."""
    import pyarrow as pa

    arr = pa.array(np.ascontiguousarray(x).reshape(-1))
    for d in reversed(x.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, d)
    return arr


@dataclass
class _Payload:
    """Everything of one episode except the pixels, read and checked in the first pass."""

    ep: Episode
    src: np.ndarray  # (m,) source frame of each output frame
    method: str
    error_s: float
    task: str
    columns: dict[str, np.ndarray]
    flow_rows: np.ndarray | None  # (m,) flow field of each output frame, -1 = none
    flow_scale: float
    stats: dict[str, dict[str, list]]
    provenance: dict[str, Any]


def _spans(src: np.ndarray) -> Iterator[tuple[int, int]]:
    """Output ranges [k0, k1) whose source frames lie within _SPAN of each other."""
    k0 = 0
    for k in range(1, len(src) + 1):
        if k == len(src) or src[k] - src[k0] >= _SPAN or k - k0 >= _SPAN:
            yield k0, k
            k0 = k


def _read_frames(ep: Episode, src: np.ndarray, k0: int, k1: int) -> np.ndarray:
    lo, hi = int(src[k0]), int(src[k1 - 1]) + 1
    return ep.frames(lo, hi)[src[k0:k1] - lo]


def _flow_pass(ep: Episode, spec: _Spec, src: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Reads the whole flow version once: (field (m,R,R,2), valid (m,), rows (m,), colour scale)."""
    from sofdata.skills.segments import resize_flow

    index = ep.flow_index(spec.flow)
    first = {}
    for j, a in enumerate(index[:, 0].tolist()):
        first.setdefault(a, j)
    rows = np.array([first.get(int(s), -1) for s in src], np.int64)
    field_ = np.zeros((len(src), spec.flow_size, spec.flow_size, 2), np.float32)
    scales = [1e-6]
    for start in range(0, len(index), _SPAN):
        chunk = ep.flow(spec.flow, start, start + _SPAN)  # reads (and so checks) every chunk
        if len(chunk) != min(_SPAN, len(index) - start):
            raise ProductError(f"flow {spec.flow!r} holds fewer fields than its index ({len(index)})")
        scales.append(float(np.percentile(np.linalg.norm(chunk, axis=-1), 99)))
        ks = np.flatnonzero((rows >= start) & (rows < start + len(chunk)))
        if len(ks):
            field_[ks] = resize_flow(chunk[rows[ks] - start], spec.flow_size)
    return field_, rows >= 0, rows, max(scales)


def _skill_pass(ep: Episode, store: Store, spec: _Spec, src: np.ndarray) -> tuple[np.ndarray, int]:
    """Per output frame the codes of the segment starting at its source frame (-1 elsewhere), and drops."""
    codes, starts = ep.skills(spec.skills)
    flow_of = store.product_version("skills", spec.skills).record["flow"]
    start_frames = ep.flow_index(flow_of)[starts, 0]
    out = np.full((len(src), spec.num_tokens), -1, np.int64)
    where: dict[int, int] = {}
    for i, f in enumerate(start_frames.tolist()):
        where.setdefault(int(f), i)
    for k, s in enumerate(src.tolist()):
        if int(s) in where:
            out[k] = codes[where[int(s)]]
    kept = {int(s) for s in src.tolist()}
    return out, sum(1 for f in start_frames.tolist() if int(f) not in kept)


def gather(ep: Episode, store: Store, spec: _Spec) -> _Payload:
    """First pass over an episode: plan, columns, stats; raises on anything unreadable."""
    with reading("timestamps"):
        src, method, err = resample_plan(ep.timestamps(), spec.fps)
    m = len(src)
    cols: dict[str, np.ndarray] = {}
    with reading("actions"):
        actions = ep.actions()
    if spec.action_dim:
        if actions is not None and actions.shape[1] != spec.action_dim:
            raise ConfigError(f"action dim {actions.shape[1]} but the dataset has {spec.action_dim}; "
                              "export it to another --out")
        full = np.full((m, spec.action_dim), np.nan, np.float32)
        if actions is not None:
            ok = src < len(actions)  # T-1 actions: the last frame has none
            full[ok] = actions[src[ok]]
        cols[M.ACTION] = full
    with reading("states"):
        states = {M.state_feature(k): v for k, v in ep.states().items()}
    extra = sorted(set(states) - set(spec.states))
    if extra:
        raise ConfigError(f"state {extra[0]!r} is not a feature of the dataset; export it to another --out")
    for name, dim in spec.states.items():
        full = np.full((m, dim), np.nan, np.float32)
        if name in states:
            v = states[name]
            if v.shape[1] != dim:
                raise ConfigError(f"state {name!r} has dim {v.shape[1]} but the dataset has {dim}")
            ok = src < len(v)
            full[ok] = v[src[ok]]
        cols[name] = full
    flow_rows, scale, dropped = None, 1.0, 0
    if spec.flow:
        with reading(f"flow version {spec.flow!r}"):
            cols[M.FLOW_FIELD], cols[M.FLOW_VALID], flow_rows, scale = _flow_pass(ep, spec, src)
    if spec.skills:
        with reading(f"skills version {spec.skills!r}"):
            cols[M.SKILL_CODES], dropped = _skill_pass(ep, store, spec, src)
    img = M.ImageStats()
    with reading("frames"):
        for k0, k1 in _spans(src):
            img.add(_read_frames(ep, src, k0, k1))  # checks every frame chunk before anything is encoded
    stats = {spec.camera: img.result(m)}
    for name in [M.ACTION, *spec.states]:
        if name in cols:
            s = M.array_stats(cols[name])
            if s:
                stats[name] = s
    prov = {"episode_id": ep.id, "source": ep.source, "source_fps": float(ep.fps or 0.0),
            "source_frames": ep.num_frames, "resample": method, "max_time_error_s": err,
            "has_actions": actions is not None, "skill_segments_dropped": int(dropped),
            "resized_from": "" if (ep.height, ep.width) == (spec.height, spec.width) else f"{ep.height}x{ep.width}",
            "fingerprint": episode_fingerprint(ep, spec)}
    return _Payload(ep, src, method, err, ep.language or ep.task, cols, flow_rows, scale, stats, prov)


def episode_fingerprint(ep: Episode, spec: _Spec) -> str:
    """The episode and the products it contributes, as committed (changes when any is rewritten)."""
    parts: dict[str, Any] = {"id": ep.id, "committed_at": ep.meta.get("committed_at")}
    for kind, name in (("flow", spec.flow), ("skills", spec.skills)):
        if name:
            parts[kind] = (ep.product_lineage(kind, name) or {}).get("committed_at")
    return config_hash(parts)


def _flow_colors(ep: Episode, spec: _Spec, p: _Payload, k0: int, k1: int) -> np.ndarray:
    """(k1-k0,H,W,3) colour-wheel renderings of the flow at output frames k0..k1 (white where none)."""
    import cv2

    from sofdata.flow.viz import flow_to_color

    out = np.full((k1 - k0, spec.height, spec.width, 3), 255, np.uint8)
    rows = p.flow_rows[k0:k1]  # type: ignore[index]
    ks = np.flatnonzero(rows >= 0)
    if len(ks):
        lo, hi = int(rows[ks].min()), int(rows[ks].max()) + 1
        chunk = ep.flow(spec.flow, lo, hi)
        for k in ks:
            color = flow_to_color(chunk[rows[k] - lo], max_magnitude=p.flow_scale)
            out[k] = cv2.resize(color, (spec.width, spec.height), interpolation=cv2.INTER_LINEAR)
    return out


def encode(p: _Payload, spec: _Spec, videos: dict[str, VideoWriter]) -> None:
    """Second pass: the episode's frames (and flow renderings) appended to the open video files."""
    for k0, k1 in _spans(p.src):
        videos[spec.camera].write(fit_frames(_read_frames(p.ep, p.src, k0, k1), (spec.height, spec.width)))
        if spec.flow:
            videos[M.FLOW_COLOR].write(_flow_colors(p.ep, spec, p, k0, k1))


def frame_table(p: _Payload, spec: _Spec, episode_index: int, index0: int, task_index: int):
    """The episode's rows of the data parquet."""
    import pyarrow as pa

    m = len(p.src)
    k = np.arange(m)
    arrays = [pa.array((k / spec.fps).astype(np.float32)), pa.array(k, pa.int64()),
              pa.array(np.full(m, episode_index), pa.int64()), pa.array(index0 + k, pa.int64()),
              pa.array(np.full(m, task_index), pa.int64())]
    for name, (dtype, shape) in spec.columns().items():
        x = p.columns[name]
        arrays.append(pa.array(x.astype(bool)) if dtype == "bool" and shape == [1] else _fixed_list(x.astype(dtype)))
    return pa.Table.from_arrays(arrays, schema=spec.schema())
