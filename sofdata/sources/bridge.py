"""BridgeData V2: the raw folder layout and the preprocessed numpy layout (``out.npy``).

Raw: ``.../raw/traj_group<k>/traj<j>/`` with ``images0/im_<t>.jpg`` (T+1 frames),
``policy_out.pkl`` (T actions: a list of dicts with ``actions``, or of plain
arrays in older data), ``obs_dict.pkl`` (T+1 states, ``time_stamp``) and an
optional ``lang.txt`` (instruction lines, then a ``confidence:`` line that is
dropped). Numpy: a pickled list of trajectory dicts (``observations`` with
``images0``, ``actions``, ``language``). Every pickle goes through the
restricted unpickler: these files are data, never code.

Held in memory at once -- raw layout: one chunk of decoded frames (32, fewer past
``images.CHUNK_BYTES``) with their encoded bytes, plus the trajectory's pickles; every image's size is
read from its header and checked against ``--max-frame-pixels`` before it is decoded. Numpy layout:
the whole ``out.npy`` (a pickle is read whole) and one trajectory's stacked frames, whose claimed
size (a pickle can repeat one array by reference thousands of times) is checked against the budget
before stacking.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sofdata.errors import BudgetError, SourceError
from sofdata.sources.base import (
    EpisodeFailure,
    EpisodeRecord,
    FileSource,
    Unit,
    file_unit,
    register,
)
from sofdata.sources.images import (
    CHUNK_BYTES,
    check_bytes,
    check_pixels,
    check_policy,
    decode_image_bytes,
    decode_with_policy,
)
from sofdata.sources.safe_pickle import safe_load
from sofdata.store.frame_codec import EncodedFrames
from sofdata.store.layout import sanitize_id

BRIDGE_FPS = 5.0  # WidowX teleoperation control rate
_IM_RE = re.compile(r"^im_(\d+)\.(jpg|jpeg|png)$")


def read_language(traj: Path) -> str:
    f = traj / "lang.txt"
    if not f.exists():
        return ""
    lines = [ln.strip() for ln in f.read_text(errors="replace").splitlines()]
    kept = [ln for ln in lines if ln and not ln.lower().startswith("confidence")]
    return kept[0] if kept else ""


def read_actions(traj: Path) -> np.ndarray | None:
    f = traj / "policy_out.pkl"
    if not f.exists():
        return None
    data = safe_load(f)
    if isinstance(data, dict) and "actions" in data:
        data = data["actions"]
    if not isinstance(data, (list, tuple, np.ndarray)):
        raise SourceError(f"{f}: holds {_kind(data)}, expected a list of actions (dicts with 'actions' or arrays)")
    try:
        rows = [d["actions"] if isinstance(d, dict) else d for d in data]
        return np.asarray(rows, dtype=np.float32).reshape(len(rows), -1)
    except (KeyError, TypeError, ValueError) as err:
        raise SourceError(f"{f}: not a list of equal-length numeric actions ({type(err).__name__}: {err})") from None


def read_states(f: Path, n: int) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """obs_dict.pkl -> (per-frame numeric (n, d) arrays, time stamps or None); other keys are ignored."""
    obs = safe_load(f)
    if not isinstance(obs, dict):
        raise SourceError(f"{f}: holds {_kind(obs)}, expected a dict of per-frame arrays")
    states, stamps = {}, None
    for key, value in obs.items():
        _check_claimed(value, f"{f}: {key!r}")
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError):  # ragged lists and other non-array values: not a state
            continue
        if key == "time_stamp" and arr.ndim == 1 and len(arr) == n and arr.dtype.kind in "fiu":
            stamps = arr.astype(np.float64) - float(arr[0])
        elif isinstance(key, str) and arr.dtype.kind in "fiu" and arr.ndim == 2 and len(arr) == n:
            states[key] = arr.astype(np.float32)
    return states, stamps


def _check_claimed(value: object, what: str) -> None:
    """A pickled list of arrays (or of lists) claims len x the first item's size once made one array: refused
    above the episode budget before numpy allocates it."""
    if isinstance(value, (list, tuple)) and value:
        first = value[0]
        size = first.nbytes if isinstance(first, np.ndarray) else 8 * (len(first) if isinstance(first, (list, tuple))
                                                                       else 1)
        check_bytes(len(value) * size, what)


def _kind(value: object) -> str:
    return f"a {type(value).__name__}" if value is not None else "None"


def find_trajectories(root: Path, camera: str) -> list[Path]:
    if (root / camera).is_dir() or (root / "policy_out.pkl").exists():
        return [root]
    return sorted({p.parent for p in root.rglob(camera) if p.is_dir() and p.parent.name.startswith("traj")},
                  key=lambda p: str(p))


class BridgeSource(FileSource):
    name = "bridge"
    missing = "not found"

    def __init__(self, camera: str = "images0", fps: float | None = None, on_corrupt_frame: str = "fail") -> None:
        self.camera = camera
        self.fps = fps or BRIDGE_FPS
        self.on_corrupt_frame = check_policy(on_corrupt_frame)

    def units(self, paths: list[Path]) -> list[Unit]:
        units = []
        for p in map(Path, paths):
            if p.is_file() and p.suffix == ".npy":
                units.append(file_unit(self.name, p))
            elif p.is_dir():
                npys = sorted(p.rglob("out.npy"))
                trajs = find_trajectories(p, self.camera)
                units += [self._traj_unit(t) for t in trajs] + [file_unit(self.name, q) for q in npys]
            else:
                units.append(file_unit(self.name, p))
        return units

    def _traj_unit(self, traj: Path) -> Unit:
        unit = file_unit(self.name, traj)
        # traj0 is not unique across groups: name episodes after group + trajectory
        # (sanitised like every id component: group folders may hold spaces or non-ASCII names)
        return Unit(unit.source, unit.path, f"{sanitize_id(traj.parent.name)}-{unit.name}")

    def read(self, unit: Unit) -> Iterator[EpisodeRecord | EpisodeFailure]:
        path = Path(unit.path)
        if path.is_file():
            yield from self._read_numpy(path)
        else:
            yield self._read_raw(path)

    def _read_raw(self, traj: Path) -> EpisodeRecord:
        cam = traj / self.camera
        if not cam.is_dir():
            have = sorted(p.name for p in traj.iterdir() if p.is_dir() and p.name.startswith("images"))
            raise SourceError(f"no camera folder {self.camera!r} (have: {', '.join(have) or 'none'}; pass --camera)")
        images = {}
        for f in cam.iterdir():
            m = _IM_RE.match(f.name)
            if m:
                images[int(m.group(1))] = f
        if not images:
            raise SourceError(f"{cam}: no im_<t>.jpg images")
        n = max(images) + 1
        missing = sorted(set(range(n)) - set(images))
        if missing:
            raise SourceError(f"{cam}: images missing for t = {missing[:5]}{'...' if len(missing) > 5 else ''}")
        actions = read_actions(traj)
        if actions is not None and len(actions) not in (n, n - 1):
            raise SourceError(f"{n} images but {len(actions)} actions (expected T+1 images for T actions)")
        states, stamps = {}, None
        if (traj / "obs_dict.pkl").exists():
            states, stamps = read_states(traj / "obs_dict.pkl", n)
        if stamps is None or not np.all(np.diff(stamps) > 0):
            stamps = np.arange(n) / self.fps

        skipped: list[int] = []
        warnings: list[str] = []

        def chunks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            block, kept, encoded, held = [], [], [], 0
            for t in range(n):
                f = images[t]
                data = f.read_bytes()
                img = decode_with_policy(lambda data=data, f=f: decode_image_bytes(data, f.name),
                                         f"{f} (frame {t})", self.on_corrupt_frame, t, skipped, warnings)
                if img is not None:
                    block.append(img)
                    kept.append(t)
                    encoded.append(data)
                    held += img.nbytes
                if block and (len(block) == 32 or held >= CHUNK_BYTES or t == n - 1):
                    # The JPEG/PNG bytes travel with the frames: the store keeps them as they are
                    # (--frame-codec source).
                    yield EncodedFrames.wrap(np.ascontiguousarray(np.stack(block)), encoded), stamps[kept]
                    block, kept, encoded, held = [], [], [], 0
            if len(skipped) == n:
                raise SourceError(f"{cam}: no decodable image ({n} corrupt)")

        def finish(record: EpisodeRecord, _frame_times: np.ndarray) -> None:
            # --on-corrupt-frame skip: the frames' time stamps keep the gap; the action leaving a dropped
            # frame goes with it, so actions stay one per kept transition
            record.warnings += warnings
            record.extra["skipped_frames"] = list(skipped)
            if skipped and record.actions is not None:
                drop = [t for t in skipped if t < len(record.actions)]
                record.actions = np.delete(record.actions, drop, axis=0)
            for key in list(record.states):
                record.states[key] = np.delete(record.states[key], skipped, axis=0)

        language = read_language(traj)
        return EpisodeRecord(key="", chunks=chunks(), language=language, task=language, fps=self.fps,
                             camera=self.camera, actions=actions, states=states, finish=finish,
                             extra={"layout": "raw", "date_folder": traj.parents[2].name if len(traj.parents) > 2 else ""})

    def _read_numpy(self, path: Path) -> Iterator[EpisodeRecord | EpisodeFailure]:
        data = safe_load(path)
        if not isinstance(data, (list, tuple, np.ndarray)) or (isinstance(data, np.ndarray) and data.ndim != 1):
            raise SourceError(f"{path}: holds {_kind(data)}, expected a list (object array) of trajectory dicts")
        for i, traj in enumerate(data):
            key = f"traj{i:04d}"
            try:
                obs = traj["observations"]
                images = [np.asarray(o[self.camera]) for o in obs]
                if images and images[0].ndim == 3:
                    check_pixels(images[0].shape[0], images[0].shape[1], f"{self.camera} frame 0")
                check_bytes(sum(im.size for im in images), f"{len(images)} {self.camera} frames")
                frames = np.stack([im.astype(np.uint8, copy=False) for im in images])
                if frames.ndim != 4 or frames.shape[-1] != 3:
                    raise SourceError(f"{self.camera} frames have shape {frames.shape}")
                actions = np.asarray(traj.get("actions", []), dtype=np.float32)
                language = traj.get("language", [""])
                language = str(language[0] if isinstance(language, (list, tuple, np.ndarray)) and len(language) else language)
                states = {}
                state = [o.get("state") for o in obs]
                if all(s is not None for s in state):
                    states["state"] = np.stack(state).astype(np.float32)
                yield EpisodeRecord.from_arrays(
                    key, frames, np.arange(len(frames)) / self.fps, language=language, task=language, fps=self.fps,
                    camera=self.camera, actions=actions if actions.size else None, states=states,
                    extra={"layout": "numpy", "index": i})
            except BudgetError as err:
                yield EpisodeFailure(key, str(err))
            except (KeyError, TypeError, ValueError, AttributeError, IndexError, SourceError) as err:
                yield EpisodeFailure(key, f"malformed trajectory ({type(err).__name__}: {err})")


register("bridge")(BridgeSource)
