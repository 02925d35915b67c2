"""LIBERO and generic robomimic HDF5 files (one file per task, ``data/demo_<i>`` groups).

Facts (see the robomimic dataset docs and LIBERO's released files):
``data/demo_i/obs/<camera>`` (T,H,W,3) uint8, ``actions`` (T,A), low-dim
``obs/*`` keys; ``data.attrs['problem_info']`` JSON with
``language_instruction``; ``data.attrs['macros_image_convention']`` "opengl"
means rows are stored bottom-up (robosuite's default), so we flip them upright
and record the flip.

Held in memory at once: one chunk of frames (64, fewer past ``images.CHUNK_BYTES``) and the demo's
actions and low-dim states. The shapes the file claims are checked before anything is read: a camera
dataset's frame size against ``--max-frame-pixels``, every array against the episode budget.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from sofdata.errors import SourceError
from sofdata.sources.base import (
    EpisodeFailure,
    EpisodeRecord,
    FileSource,
    Unit,
    expand_paths,
    file_unit,
    register,
)
from sofdata.sources.images import check_shape, chunk_frames

DEFAULT_CAMERA = "agentview_rgb"
# robomimic's own datasets call the same camera agentview_image.
_CAMERA_ALIASES = {"agentview_rgb": ("agentview_image",), "eye_in_hand_rgb": ("robot0_eye_in_hand_image",)}
LIBERO_FPS = 20.0  # robosuite control frequency used for LIBERO demos
_SCENE_PREFIX = re.compile(r"^(?:[A-Z_]+_)?SCENE\d+_")
_DEMO_RE = re.compile(r"^demo_(\d+)$")


def _text(value: object) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _text(value.item())
    return str(value)


def language_from_filename(path: Path) -> str:
    """LIBERO-GOAL ``open_the_drawer_demo.hdf5`` and LIBERO-10/90 ``KITCHEN_SCENE3_turn_on_..._demo.hdf5``."""
    stem = path.name
    for suffix in (".hdf5", ".h5"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    if stem.endswith("_demo"):
        stem = stem[: -len("_demo")]
    stem = _SCENE_PREFIX.sub("", stem)
    return stem.replace("_", " ").strip()


def language_of(data: h5py.Group, path: Path) -> str:
    info = data.attrs.get("problem_info")
    if info is not None:
        try:
            text = json.loads(_text(info)).get("language_instruction", "")
        except (json.JSONDecodeError, AttributeError):
            text = ""
        if isinstance(text, list):
            text = " ".join(map(str, text))
        if text:
            return str(text).strip()
    return language_from_filename(path)


def demo_names(data: h5py.Group) -> list[str]:
    """Demo groups in numeric order (``demo_2`` before ``demo_10``)."""
    names = [k for k in data.keys() if _DEMO_RE.match(k)]
    return sorted(names, key=lambda k: int(_DEMO_RE.match(k).group(1)))  # type: ignore[union-attr]


class LiberoSource(FileSource):
    name = "libero"

    def __init__(self, camera: str | None = None, fps: float | None = None) -> None:
        self.camera = camera
        self.fps = fps

    def units(self, paths: list[Path]) -> list[Unit]:
        return [file_unit(self.name, p) for p in expand_paths(paths, (".hdf5", ".h5"))]

    def _camera_key(self, obs: h5py.Group) -> str:
        wanted = self.camera or DEFAULT_CAMERA
        for key in (wanted, *(() if self.camera else _CAMERA_ALIASES.get(wanted, ()))):
            if key in obs:
                return key
        images = [k for k, v in obs.items() if isinstance(v, h5py.Dataset) and v.ndim == 4]
        raise SourceError(f"no camera {wanted!r} (image keys here: {', '.join(images) or 'none'}; pass --camera)")

    def read(self, unit: Unit) -> Iterator[EpisodeRecord | EpisodeFailure]:
        path = Path(unit.path)
        try:
            f = h5py.File(path, "r")
        except OSError as err:
            kind = "not an HDF5 file or truncated" if path.exists() else "file not found"
            raise SourceError(f"{kind} ({err})") from err
        with f:
            if "data" not in f:
                raise SourceError("no 'data' group: not a LIBERO/robomimic file")
            data = f["data"]
            language = language_of(data, path)
            convention = _text(data.attrs.get("macros_image_convention", "opengl")).lower()
            flip = convention == "opengl"
            names = demo_names(data)
            if not names:
                raise SourceError("no demo_<i> groups under 'data'")
            for name in names:
                try:
                    yield self._demo(data[name], name, language, flip, convention)
                except (SourceError, KeyError, OSError, ValueError) as err:
                    yield EpisodeFailure(name, str(err).splitlines()[0])

    def _demo(self, demo: h5py.Group, name: str, language: str, flip: bool, convention: str) -> EpisodeRecord:
        if "obs" not in demo:
            raise SourceError("no 'obs' group")
        obs = demo["obs"]
        cam = self._camera_key(obs)
        images = obs[cam]
        t = images.shape[0]
        if images.ndim != 4 or images.shape[-1] != 3:
            raise SourceError(f"obs/{cam} has shape {images.shape}, expected (T,H,W,3)")
        check_shape(images.shape, images.dtype.itemsize, f"obs/{cam}", frames=True)
        if "num_samples" in demo.attrs:
            try:
                n = int(_text(demo.attrs["num_samples"]))
            except ValueError:
                n = t
            if n != t:
                raise SourceError(f"num_samples={n} but obs/{cam} has {t} frames")
        actions = None
        if "actions" in demo:
            check_shape(demo["actions"].shape, 4, "actions")
            actions = np.asarray(demo["actions"], dtype=np.float32)
            if len(actions) != t:
                raise SourceError(f"{t} frames but {len(actions)} actions")
        states = {}
        for key, ds in obs.items():
            if isinstance(ds, h5py.Dataset) and ds.ndim <= 2 and ds.dtype.kind == "f" and ds.shape[0] == t:
                check_shape(ds.shape, 4, f"obs/{key}")
                states[key] = np.asarray(ds, dtype=np.float32)
        fps = self.fps or LIBERO_FPS

        step = chunk_frames(images.shape[1], images.shape[2], images.shape[3], 64)

        def chunks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            for s in range(0, t, step):
                block = np.asarray(images[s : s + step], dtype=np.uint8)
                if flip:
                    block = np.ascontiguousarray(block[:, ::-1])
                yield block, np.arange(s, s + len(block)) / fps

        return EpisodeRecord(
            key=name,
            chunks=chunks(),
            language=language,
            fps=fps,
            camera=cam,
            task=language,
            transform="vflip" if flip else "none",
            actions=actions,
            states=states,
            extra={"image_convention": convention, "fps_assumed": self.fps is None},
        )


register("libero")(LiberoSource)


def write_demo_file(path: Path, demos: list[dict], *, language: str, attrs: dict | None = None,
                    image_convention: str = "opengl") -> Path:
    """Write a LIBERO-layout HDF5 file (``data/demo_<i>``), atomically (a temporary file, then a rename).

    Each demo is a dict with ``actions`` (T,7), ``states`` (T,S), ``robot_states`` (T,9), ``obs``
    (a dict of (T,...) arrays: ``agentview_rgb`` (T,H,W,3) uint8 in ``image_convention`` rows,
    low-dim keys float64) and optional ``model_file``. ``attrs`` go on ``data`` beside LIBERO's own.
    """
    path = Path(path)
    attrs = dict(attrs or {})
    info = {"language_instruction": language, **attrs.pop("problem_info", {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    total = 0
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            for i, demo in enumerate(demos):
                g = data.create_group(f"demo_{i}")
                t = len(demo["actions"])
                g.create_dataset("actions", data=np.asarray(demo["actions"], dtype=np.float64))
                g.create_dataset("states", data=np.asarray(demo["states"], dtype=np.float64))
                g.create_dataset("robot_states", data=np.asarray(demo["robot_states"], dtype=np.float64))
                done = np.zeros(t, dtype=np.uint8)
                done[-1] = 1
                g.create_dataset("rewards", data=done.copy())
                g.create_dataset("dones", data=done)
                obs = g.create_group("obs")
                for key, arr in demo["obs"].items():
                    arr = np.asarray(arr)
                    if len(arr) != t:
                        raise ValueError(f"demo {i}: obs/{key} has {len(arr)} rows for {t} actions")
                    if arr.dtype == np.uint8 and arr.ndim == 4:
                        obs.create_dataset(key, data=arr, chunks=(1, *arr.shape[1:]), compression="gzip",
                                           compression_opts=4)
                    else:
                        obs.create_dataset(key, data=arr.astype(np.float64))
                g.attrs["num_samples"] = t
                g.attrs["init_state"] = np.asarray(demo["states"][0], dtype=np.float64)
                g.attrs["model_file"] = demo.get("model_file", "")
                total += t
            data.attrs["problem_info"] = json.dumps(info)
            data.attrs["macros_image_convention"] = image_convention
            data.attrs["num_demos"] = len(demos)
            data.attrs["total"] = total
            for key, value in attrs.items():
                data.attrs[key] = value if isinstance(value, (str, int, float)) else json.dumps(value)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
