"""One episode of the LeRobot export: the timing plan, the checked first pass, the encoding pass.

LeRobot decodes dataset frame k at k/fps, so each dataset frame needs a slot on
that grid. Two plans (``--timing``):

- ``auto`` (default): where the episode runs at the dataset's rate (median
  frame interval within 10% of 1/fps), no two frames fall into one slot (no
  interval under half a period) and no frame is missing (no interval of two
  periods or more), dataset frame k is source frame k (method ``one-to-one``,
  or ``none`` when already within a quarter frame of the grid): nothing is
  dropped or repeated and every action keeps its frame, as LeRobot's own
  recorder writes steps (``add_frame`` stamps frame k at k/fps whatever the
  clock said). BridgeData's late second frame (0.39 s at 5 Hz) stays a single
  frame. Other episodes (another rate, dropped frames, bursts) are resampled as
  below.
- ``resample``: output frame k takes the source frame nearest in time
  (method ``nearest``), dropping and repeating frames to keep the grid.

Either way the true time of each dataset frame (seconds from the episode's first
frame) is kept in ``sofdata.timestamp`` and its source frame in
``sofdata.source_frame``; the method and the largest time error go into the
episode's row.

Memory: an episode is read twice, in chunks of at most 64 source frames: once
to check every array it contributes and gather the small per-frame columns,
once to encode video. So a corrupt product fails its episode alone, before
anything of it reaches the shared files.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sofdata.errors import ConfigError, ProductError, SofdataError
from sofdata.export import lerobot_meta as M
from sofdata.export.lerobot_video import VideoWriter, fit_frames
from sofdata.store import Episode, Store
from sofdata.store.lineage import config_hash

RESAMPLE_METHOD = ("auto: one dataset frame per source frame (method 'one-to-one', or 'none' within a quarter frame "
                   "of the grid) where the median frame interval is within 10% of 1/fps and every interval lies in "
                   "[0.5, 2) periods, else 'nearest'; nearest: output frame k (time k/fps) takes the source frame "
                   "nearest in time; frames, actions, states, flow and skill tokens follow it. sofdata.timestamp "
                   "keeps each frame's true time.")
TIMINGS = ("auto", "resample")
LAYOUT = 2  # 1: NaN actions, no sofdata.* columns (sofdata before issue 41)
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


def one_to_one(ts: np.ndarray, fps: float) -> bool:
    """Whether frame k can be dataset frame k: the dataset's rate, no burst, no dropped frame (see the module)."""
    gaps = np.diff(ts) * fps  # in periods
    return bool(len(gaps) and abs(float(np.median(gaps)) - 1) <= 0.1 and gaps.min() >= 0.5
                and gaps.max() < 2 - 1e-3)


def resample_plan(timestamps: np.ndarray, fps: float, timing: str = "resample") -> tuple[np.ndarray, str, float]:
    """Source frame for each output frame k (time k/fps), the method, and the largest time error (s)."""
    ts = np.asarray(timestamps, np.float64) - float(timestamps[0])
    n = len(ts)
    d = ts - np.arange(n) / fps
    err = float(np.abs(d).max()) if n else 0.0
    if err <= 0.25 / fps:
        return np.arange(n), "none", err
    if timing == "auto" and one_to_one(ts, fps):
        return np.arange(n), "one-to-one", err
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
    # Fields added with layout 2 (defaults: what a layout-1 sofdata.json implies).
    state_keys: dict[str, str] = field(default_factory=dict)  # feature -> store state key
    timing: str = "resample"
    robot_type: str | None = None
    layout: int = 1
    pix_fmt: str = "yuv420p"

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
            # (dx, dy) planes first, as torch's flow models lay a field out; also keeps lerobot-doctor 0.2.0 from
            # crashing on a field row that is zero in every frame (it takes [:, i] of a feature as one dimension)
            cols[M.FLOW_FIELD] = ("float32", [2, self.flow_size, self.flow_size])
            cols[M.FLOW_VALID] = ("bool", [1])
        if self.skills:
            cols[M.SKILL_CODES] = ("int64", [self.num_tokens])
        if self.action_dim:
            cols[M.HAS_ACTION] = ("bool", [1])
        cols[M.SOURCE_TIME] = ("float64", [1])
        cols[M.SOURCE_FRAME] = ("int64", [1])
        return cols

    def features(self) -> dict[str, Any]:
        feats: dict[str, Any] = {}
        for key in self.video_keys():
            feats[key] = {"dtype": "video", "shape": [self.height, self.width, 3],
                          "names": ["height", "width", "channels"],
                          "info": M.video_info(self.height, self.width, self.fps, self.codec, self.pix_fmt)}
        for name, (dtype, shape) in self.columns().items():
            feats[name] = {"dtype": dtype, "shape": shape, "names": None}
        for name in M.INDEX_COLUMNS:
            feats[name] = {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1], "names": None}
        return feats

    def hf_features(self):
        """The columns as Hugging Face ``datasets`` features, mapped as LeRobot's ``create()`` maps them:
        shape [1] a Value, [n] a fixed-length List, 2-D to 5-D an Array2D..Array5D (not nested lists)."""
        import datasets

        arrays = {2: datasets.Array2D, 3: datasets.Array3D, 4: datasets.Array4D, 5: datasets.Array5D}
        feats: dict[str, Any] = {"timestamp": datasets.Value("float32")}
        feats.update({n: datasets.Value("int64") for n in M.INDEX_COLUMNS[1:]})
        for name, (dtype, shape) in self.columns().items():
            if shape == [1]:
                feats[name] = datasets.Value(dtype)
            elif len(shape) == 1:
                feats[name] = datasets.List(datasets.Value(dtype), length=shape[0])
            else:
                feats[name] = arrays[len(shape)](shape=tuple(shape), dtype=dtype)
        return datasets.Features(feats)

    def schema(self):
        return self.hf_features().arrow_schema


def _column(x: np.ndarray, t):
    """(m, ...) numpy -> an Arrow column of type ``t`` (a Value, a fixed-size list, or an ArrayND extension)."""
    import pyarrow as pa

    if isinstance(t, pa.ExtensionType):
        storage = pa.array(np.ascontiguousarray(x).reshape(-1))
        for d in reversed(x.shape[1:]):
            storage = pa.ListArray.from_arrays(np.arange(0, len(storage) + 1, d, dtype=np.int32), storage)
        return pa.ExtensionArray.from_storage(t, storage.cast(t.storage_type))
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t):
        return _fixed_list(x).cast(t)
    return pa.array(x.reshape(len(x)), t)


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
    """Reads the whole flow version once: (field (m,2,R,R), valid (m,), rows (m,), colour scale)."""
    from sofdata.skills.segments import resize_flow

    index = ep.flow_index(spec.flow)
    first = {}
    for j, a in enumerate(index[:, 0].tolist()):
        first.setdefault(a, j)
    rows = np.array([first.get(int(s), -1) for s in src], np.int64)
    field_ = np.zeros((len(src), 2, spec.flow_size, spec.flow_size), np.float32)
    scales = [1e-6]
    for start in range(0, len(index), _SPAN):
        chunk = ep.flow(spec.flow, start, start + _SPAN)  # reads (and so checks) every chunk
        if len(chunk) != min(_SPAN, len(index) - start):
            raise ProductError(f"flow {spec.flow!r} holds fewer fields than its index ({len(index)})")
        scales.append(float(np.percentile(np.linalg.norm(chunk, axis=-1), 99)))
        ks = np.flatnonzero((rows >= start) & (rows < start + len(chunk)))
        if len(ks):
            field_[ks] = resize_flow(chunk[rows[ks] - start], spec.flow_size).transpose(0, 3, 1, 2)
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


def episode_task(ep: Episode) -> str:
    """The episode's LeRobot task: its language, else its task, else a name for it (LeRobot's language-conditioned
    policies tokenize the task; an empty one reads as no instruction). The store's own language goes in
    ``sofdata/language`` so a round trip restores an empty one."""
    return ep.language or ep.task or f"{ep.meta.get('source_kind') or 'unlabeled'} episode"


def gather(ep: Episode, store: Store, spec: _Spec) -> _Payload:
    """First pass over an episode: plan, columns, stats; raises on anything unreadable."""
    with reading("timestamps"):
        ts = ep.timestamps()
        src, method, err = resample_plan(ts, spec.fps, spec.timing)
    m = len(src)
    cols: dict[str, np.ndarray] = {}
    with reading("actions"):
        actions = ep.actions()
    if spec.action_dim:
        if actions is not None and actions.shape[1] != spec.action_dim:
            raise ConfigError(f"action dim {actions.shape[1]} but the dataset has {spec.action_dim}; "
                              "export it to another --out")
        # LeRobot has no missing value: frames without an action (an action-free episode, the last of T frames
        # with T-1 actions) hold a placeholder, the previous action (zeros where there is none), and
        # sofdata.has_action false.
        full = np.zeros((m, spec.action_dim), np.float32)
        ok = src < (len(actions) if actions is not None else 0)
        if actions is not None and len(actions):
            full[ok] = actions[src[ok]]
            full[~ok] = actions[-1]
        cols[M.ACTION] = full
        cols[M.HAS_ACTION] = ok
    with reading("states"):
        raw_states = ep.states()
    keys = spec.state_keys or {M.state_feature(k): k for k in raw_states if M.state_feature(k) in spec.states}
    extra = sorted(k for k in raw_states if k not in keys.values())
    if extra:
        raise ConfigError(f"state {extra[0]!r} is not a feature of the dataset; export it to another --out")
    for name, dim in spec.states.items():
        full = np.zeros((m, dim), np.float32)  # a state the episode lacks: zeros (LeRobot has no missing value)
        v = raw_states.get(keys.get(name, ""))
        if v is not None:
            if v.shape[1] != dim:
                raise ConfigError(f"state {name!r} has dim {v.shape[1]} but the dataset has {dim}")
            ok = src < len(v)
            full[ok] = v[src[ok]]
            if len(v):
                full[~ok] = v[-1]
        cols[name] = full
    flow_rows, scale, dropped = None, 1.0, 0
    if spec.flow:
        with reading(f"flow version {spec.flow!r}"):
            cols[M.FLOW_FIELD], cols[M.FLOW_VALID], flow_rows, scale = _flow_pass(ep, spec, src)
    if spec.skills:
        with reading(f"skills version {spec.skills!r}"):
            cols[M.SKILL_CODES], dropped = _skill_pass(ep, store, spec, src)
    rel = np.asarray(ts, np.float64) - float(ts[0])
    cols[M.SOURCE_TIME] = rel[src]
    cols[M.SOURCE_FRAME] = src.astype(np.int64)
    img = M.ImageStats()
    with reading("frames"):
        for k0, k1 in _spans(src):
            img.add(_read_frames(ep, src, k0, k1))  # checks every frame chunk before anything is encoded
    stats = {spec.camera: img.result(m)}
    k = np.arange(m)
    index_cols = {"timestamp": (k / spec.fps).astype(np.float32), "frame_index": k}  # episode_index, index and
    # task_index depend on where the episode lands: _Batch.add adds theirs
    for name, x in {**cols, **index_cols}.items():
        stats[name] = M.array_stats(x)
    prov = {"episode_id": ep.id, "source": ep.source, "source_fps": float(ep.fps or 0.0),
            "source_frames": ep.num_frames, "resample": method, "max_time_error_s": err,
            "has_actions": actions is not None, "language": ep.language,
            "skill_segments_dropped": int(dropped),
            "resized_from": "" if (ep.height, ep.width) == (spec.height, spec.width) else f"{ep.height}x{ep.width}",
            "fingerprint": episode_fingerprint(ep, spec)}
    return _Payload(ep, src, method, err, episode_task(ep), cols, flow_rows, scale, stats, prov)


def episode_fingerprint(ep: Episode, spec: _Spec) -> str:
    """The episode and the products it contributes, as committed (changes when any is rewritten)."""
    parts: dict[str, Any] = {"id": ep.id, "committed_at": ep.meta.get("committed_at")}
    for kind, name in (("flow", spec.flow), ("skills", spec.skills)):
        if name:
            parts[kind] = (ep.product_lineage(kind, name) or {}).get("committed_at")
    return config_hash(parts)


def _flow_colors(ep: Episode, spec: _Spec, flow_rows: np.ndarray, scale: float, k0: int, k1: int) -> np.ndarray:
    """(k1-k0,H,W,3) colour-wheel renderings of the flow at output frames k0..k1 (white where none)."""
    import cv2

    from sofdata.flow.viz import flow_to_color

    out = np.full((k1 - k0, spec.height, spec.width, 3), 255, np.uint8)
    rows = flow_rows[k0:k1]
    ks = np.flatnonzero(rows >= 0)
    if len(ks):
        lo, hi = int(rows[ks].min()), int(rows[ks].max()) + 1
        chunk = ep.flow(spec.flow, lo, hi)
        for k in ks:
            color = flow_to_color(chunk[rows[k] - lo], max_magnitude=scale)
            out[k] = cv2.resize(color, (spec.width, spec.height), interpolation=cv2.INTER_LINEAR)
    return out


def encode(p: _Payload, spec: _Spec, videos: dict[str, VideoWriter]) -> None:
    """Second pass: the episode's frames (and flow renderings, whose stats it adds) appended to the video files."""
    flow_img = M.ImageStats()
    for k0, k1 in _spans(p.src):
        videos[spec.camera].write(fit_frames(_read_frames(p.ep, p.src, k0, k1), (spec.height, spec.width)))
        if spec.flow:
            colors = _flow_colors(p.ep, spec, p.flow_rows, p.flow_scale, k0, k1)  # type: ignore[arg-type]
            flow_img.add(colors)
            videos[M.FLOW_COLOR].write(colors)
    if spec.flow:
        p.stats[M.FLOW_COLOR] = flow_img.result(len(p.src))


def frame_table(p: _Payload, spec: _Spec, episode_index: int, index0: int, task_index: int):
    """The episode's rows of the data parquet, typed and annotated as LeRobot's writer types them."""
    import pyarrow as pa

    schema = spec.schema()
    m = len(p.src)
    k = np.arange(m)
    values = {"timestamp": (k / spec.fps).astype(np.float32), "frame_index": k,
              "episode_index": np.full(m, episode_index), "index": index0 + k, "task_index": np.full(m, task_index)}
    for name, (dtype, _shape) in spec.columns().items():
        values[name] = np.asarray(p.columns[name]).astype(dtype)
    arrays = [_column(values[f.name], f.type) for f in schema]
    return pa.Table.from_arrays(arrays, schema=schema)
