"""RLDS / TFDS datasets (Open X-Embodiment, DROID, BridgeData V2's RLDS release, RT-1 fractal), no TensorFlow.

A TFDS dataset is a folder ``<name>/<version>/`` with ``dataset_info.json``, ``features.json`` and
TFRecord shards ``<name>-<split>.tfrecord-NNNNN-of-MMMMM``; each record is one episode, a
``tf.train.Example`` whose step features are concatenated over the steps under ``steps/<path>``
and whose episode features sit under ``episode_metadata/<path>``.

The unit of incremental ingest and of parallel work is one (shard, record): listing reads only the
12-byte record headers, a rerun reads 16 bytes of each record already ingested (its length and
stored CRC are its fingerprint), and a Dask cluster spreads the records. A record is read whole
(both CRCs checked), one at a time; its frames are decoded lazily, one at a time, each yielded as the
array the decoder returned (chunks of one frame: no copy into a block).

How a record maps onto an episode (see docs/tutorials/rlds.md):

- frames: the ``--camera`` image feature (default: the layout's, else ``observation/image``, else the
  first colour image by name), every JPEG/PNG checked and decoded by ``sources.images``; the JPEG
  bytes are kept by ``--frame-codec source``. ``--cameras all`` writes every other camera as a
  companion episode ``<episode>.<camera>`` (frames and language, ``extra.view_of`` naming the main
  episode); by default only the flow camera is written and the others are listed in ``extra.cameras``;
- actions: ``--action`` (default ``action``); a dict action is flattened in ``ACTION_ORDER``: the RT-1
  keys ``world_vector``, ``rotation_delta``, ``gripper_closedness_action`` first where present, then
  every other component by name, each row-major; ``extra.action_layout`` names the columns;
- states: every other numeric step tensor (``observation/state`` -> ``observation.state``, DROID's
  ``action_dict/joint_velocity`` -> ``action_dict.joint_velocity``, ``reward``, ...);
- language: the first non-empty step instruction of the layout's text feature; other instructions
  in ``extra.language_alternatives``;
- ``is_first`` / ``is_last`` start and end episodes: a record whose steps hold another ``is_first``
  (or steps after an ``is_last``) becomes several episodes ``e0``, ``e1``, ...; ``extra`` records
  whether the episode ended on ``is_last`` and whether it was ``is_terminal``;
- ``episode_metadata/...`` goes to ``extra.episode_metadata``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sofdata.errors import ConfigError, SourceError
from sofdata.sources.base import EpisodeFailure, EpisodeRecord, Unit, register
from sofdata.sources.images import (
    check_bytes,
    check_policy,
    decode_checked,
    decode_with_policy,
)
from sofdata.sources.rlds.features import Features, Leaf, load_features
from sofdata.sources.rlds.tfrecord import (
    RecordError,
    parse_example,
    read_record,
    record_stamp,
    scan,
)
from sofdata.store.frame_codec import DECODE_BGR, DECODE_FLAGS, EncodedFrames
from sofdata.store.layout import is_valid_id, sanitize_id

ACTION_ORDER = ("world_vector", "rotation_delta", "gripper_closedness_action")
FLAGS = ("is_first", "is_last", "is_terminal")
_SHARD_RE = re.compile(r"^(?P<name>.+)-(?P<split>[^-]+)\.(?P<fmt>tfrecord|array_record|riegeli)-(?P<i>\d+)-of-(?P<n>\d+)$")
_MAX_METADATA_VALUES = 4096
MAX_STATE_VALUES = 4096  # a step tensor with more values is not a low-dimensional state (depth maps as tensors)
# OpenCV >= 4.10 decodes JPEG/PNG straight to RGB: the frame the decoder returns is the frame yielded. The
# store's own decode call (frame_codec.decode_image), so the frames are marked ``store_decoded``: the writer
# does not decode an episode's first frame again to check that its decoder agrees with this one
_DECODE_FLAGS = DECODE_FLAGS


@dataclass(frozen=True)
class Layout:
    """What a known dataset family calls its flow camera and instruction, and its control rate."""

    name: str
    cameras: tuple[str, ...]
    fps: float
    language: tuple[str, ...]
    about: str


LAYOUTS = {
    "bridge": Layout("bridge", ("observation/image_0", "observation/image"), 5.0,
                     ("language_instruction", "observation/natural_language_instruction"),
                     "BridgeData V2 (RLDS release: observation/image_0..3, observation/state, action [7]; "
                     "Open-X copy: observation/image, RT-1 style action dict)"),
    "droid": Layout("droid", ("observation/exterior_image_1_left",), 15.0,
                    ("language_instruction", "language_instruction_2", "language_instruction_3"),
                    "DROID: exterior_image_{1,2}_left, wrist_image_left, action [7], action_dict"),
    "fractal": Layout("fractal", ("observation/image",), 3.0, ("observation/natural_language_instruction",),
                      "RT-1 fractal: observation/image, natural_language_instruction, action dict"),
    "openx": Layout("openx", ("observation/image",), 10.0,
                    ("language_instruction", "observation/natural_language_instruction"),
                    "common Open-X features: observation/image, observation/wrist_image, language_instruction, action"),
}


def detect_layout(name: str, features: Features) -> Layout:
    paths = {f.path for f in features.steps}
    low = name.lower()
    if "droid" in low or "r2d2" in low or "observation/exterior_image_1_left" in paths:
        return LAYOUTS["droid"]
    if "fractal" in low:
        return LAYOUTS["fractal"]
    if "bridge" in low:
        return LAYOUTS["bridge"]
    return LAYOUTS["openx"]  # RT-1 style action dicts of other Open-X datasets flatten the same way


@dataclass(frozen=True)
class RecordUnit(Unit):
    """One record of one shard (``path`` = ``<shard>#record<i>``), or a dataset-level problem (``problem``)."""

    dataset: str = ""
    offset: int = -1
    index: int = -1
    first: bool = False  # the split's first record: dataset-level warnings are reported with it
    problem: str = ""

    @property
    def shard(self) -> Path:
        return Path(self.shard_file)

    @property
    def shard_file(self) -> str:
        return self.path.rsplit("#", 1)[0]


@dataclass
class Dataset:
    root: Path
    name: str
    features: Features
    features_hash: str
    layout: Layout
    info: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _version_key(p: Path) -> tuple:
    return tuple(int(x) if x.isdigit() else -1 for x in re.split(r"[.\-]", p.name))


def _is_dataset_dir(p: Path) -> bool:
    if (p / "features.json").exists() or (p / "dataset_info.json").exists():
        return True
    return any(_SHARD_RE.match(q.name) for q in p.iterdir() if q.is_file())


def find_datasets(path: Path) -> list[Path]:
    """TFDS version folders at or under ``path``: the folder itself, else the highest version of a
    ``<name>/`` folder, else every dataset below (the highest version of each)."""
    if not path.is_dir():
        return [path]
    if _is_dataset_dir(path):
        return [path]
    found: dict[Path, list[Path]] = {}
    for marker in sorted(path.rglob("*")):
        if marker.name in ("features.json", "dataset_info.json") and marker.is_file():
            found.setdefault(marker.parent.parent, []).append(marker.parent)
    return sorted(max(set(v), key=_version_key) for v in found.values())


@lru_cache(maxsize=32)
def _load_dataset(root: str, _stamp: tuple) -> Dataset:
    base = Path(root)
    warnings: list[str] = []
    info: dict[str, Any] = {}
    info_path = base / "dataset_info.json"
    if info_path.exists():
        try:
            info = json.loads(info_path.read_text("utf-8"))
            if not isinstance(info, dict):
                raise ValueError("not an object")  # noqa: TRY004 - caught below as unreadable
        except (OSError, UnicodeDecodeError, ValueError) as err:
            warnings.append(f"{info_path}: unreadable ({type(err).__name__}: {str(err)[:100]}); shard lengths "
                            "are not checked")
            info = {}
    features, raw = load_features(base)
    names = {m.group("name") for q in base.iterdir() if (m := _SHARD_RE.match(q.name))}
    name = str(info.get("name") or (min(names) if names else base.parent.name or base.name))
    for key, what in features.unknown:
        warnings.append(f"{base / 'features.json'}: feature {key}: {what}; left out")
    for leaf in features.steps:
        if leaf.kind == "tensor" and leaf.encoding not in ("none", ""):
            warnings.append(f"{base / 'features.json'}: feature {features.steps_key}/{leaf.path}: tensor encoding "
                            f"{leaf.encoding!r} is not supported; left out")
        elif leaf.kind == "tensor" and leaf.size is not None and leaf.size > MAX_STATE_VALUES:
            warnings.append(f"{base / 'features.json'}: feature {features.steps_key}/{leaf.path}: {leaf.size} values "
                            f"a step (a depth map or point cloud?), more than a low-dimensional state "
                            f"({MAX_STATE_VALUES}); left out")
    return Dataset(base, name, features, hashlib.sha256(raw).hexdigest()[:16], detect_layout(name, features),
                   info, warnings)


def load_dataset(root: Path | str, *, resolved: bool = False) -> Dataset:
    """The dataset at ``root`` (cached while its features.json is unchanged); ``resolved``: ``root`` is
    already an absolute path without symlinks (a unit's dataset), so it is not resolved again."""
    name = str(root) if resolved else str(Path(root).resolve())
    try:
        st = os.stat(os.path.join(name, "features.json"))
        stamp: tuple = (st.st_size, st.st_mtime_ns)
    except OSError:
        stamp = ()
    return _load_dataset(name, stamp)


def _key(text: str) -> str:
    key = text.replace("/", ".")
    return key if is_valid_id(key) else sanitize_id(key)


class RLDSSource:
    """``sofdata ingest rlds``: TFDS dataset folders, one unit per (shard, record)."""

    name = "rlds"

    def __init__(self, split: str = "train", camera: str | None = None, fps: float | None = None,
                 cameras: str = "main", action: str | None = None, layout: str = "auto",
                 on_corrupt_frame: str = "fail") -> None:
        if not split or not re.fullmatch(r"[A-Za-z0-9_]+", split):
            raise ConfigError(f"--split {split!r}: expected a split name such as train, val, test")
        if layout != "auto" and layout not in LAYOUTS:
            raise ConfigError(f"--layout {layout!r}: expected auto or one of {', '.join(LAYOUTS)}")
        if cameras not in ("main", "all"):
            raise ConfigError(f"--cameras {cameras!r}: expected main or all")
        self.split, self.camera, self.fps, self.cameras = split, camera, fps, cameras
        self.action, self.layout = action, layout
        self.on_corrupt_frame = check_policy(on_corrupt_frame)

    # --- discovery ------------------------------------------------------------------------------------
    def _problem(self, root: Path, reason: str) -> RecordUnit:
        tag = hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:6]
        return RecordUnit(self.name, str(root), f"{sanitize_id(root.name)}-{tag}", dataset=str(root), problem=reason)

    def units(self, paths: list[Path]) -> list[Unit]:
        units: list[Unit] = []
        for p in map(Path, paths):
            p = p.expanduser()
            if not p.exists():
                units.append(self._problem(p, "not found"))
                continue
            if not p.is_dir():
                units.append(self._problem(p, "not a TFDS dataset folder (pass the <name>/<version>/ folder)"))
                continue
            roots = find_datasets(p)
            if not roots:
                units.append(self._problem(p, "no TFDS dataset here (no features.json / dataset_info.json found)"))
            for root in roots:
                units += self._dataset_units(root)
        return units

    def _dataset_units(self, root: Path) -> list[Unit]:
        root = root.resolve()
        try:
            ds = load_dataset(root)
        except SourceError as err:
            return [self._problem(root, str(err))]
        if not ds.features.cameras:
            have = ", ".join(f"{ds.features.steps_key}/{f.path}" for f in ds.features.steps) or "none"
            return [self._problem(root, f"no video streams: features.json has no colour image feature "
                                        f"(step features: {have[:300]})")]
        try:
            self.pick_camera(ds)
            self.action_leaves(ds)
        except SourceError as err:
            return [self._problem(root, str(err))]
        fmt = str(ds.info.get("fileFormat", "tfrecord") or "tfrecord")
        shards: dict[int, tuple[Path, int]] = {}
        other_splits: set[str] = set()
        for q in root.iterdir():
            m = _SHARD_RE.match(q.name)
            if not m or not q.is_file():
                continue
            if m.group("split") != self.split:
                other_splits.add(m.group("split"))
                continue
            if m.group("fmt") != "tfrecord":
                return [self._problem(root, f"{m.group('fmt')} shards are not supported (TFRecord only; TFDS "
                                            "writes TFRecord by default)")]
            shards[int(m.group("i"))] = (q, int(m.group("n")))
        if fmt != "tfrecord" and not shards:
            return [self._problem(root, f"fileFormat {fmt!r} is not supported (TFRecord only)")]
        if not shards:
            return [self._problem(root, f"no shards of split {self.split!r} (splits here: "
                                        f"{', '.join(sorted(other_splits)) or 'none'}; pass --split)")]
        lengths = self._shard_lengths(ds)
        tag = hashlib.sha256(str(root).encode()).hexdigest()[:6]
        prefix = sanitize_id(ds.name)
        units: list[Unit] = []
        total = max(n for _, n in shards.values())
        expected = [i for i in range(total)] if lengths is None else list(range(len(lengths)))
        for i in sorted(set(shards) | set(expected)):
            if i not in shards:
                units.append(RecordUnit(self.name, str(root / f"{ds.name}-{self.split}.tfrecord-{i:05d}-of-{total:05d}"),
                                        f"{prefix}-{self.split}-{i:05d}-{tag}", dataset=str(root),
                                        problem="shard missing (dataset_info.json / the shard names count it)"))
                continue
            shard, _n = shards[i]
            framing = scan(shard)
            # indices: framed records and damaged places, in file order
            merged = sorted([(off, "", 0) for off, _len in framing.records]
                            + [(off, why, 1) for _idx, off, why in framing.problems])
            items = [(k, off, why) for k, (off, why, _) in enumerate(merged)]
            want = lengths[i] if lengths is not None and i < len(lengths) else None
            if want is not None and len(items) < want and not framing.problems:
                items.append((len(items), framing.size, (f"truncated shard: dataset_info.json lists {want} records, "
                                                         f"{len(items)} are there")))
            for k, off, why in items:
                units.append(RecordUnit(self.name, f"{shard}#record{k}", f"{prefix}-{self.split}-{i:05d}-{k:05d}-{tag}",
                                        dataset=str(root), offset=off, index=k, first=(not units), problem=why))
        return units

    def _shard_lengths(self, ds: Dataset) -> list[int] | None:
        for split in ds.info.get("splits", []) or []:
            if isinstance(split, dict) and split.get("name") == self.split:
                try:
                    return [int(x) for x in split.get("shardLengths", [])] or None
                except (TypeError, ValueError):
                    return None
        return None

    def fingerprint(self, unit: Unit) -> str:
        u = _as_record_unit(unit)
        if u.problem:
            raise SourceError(u.problem)
        ds = load_dataset(u.dataset, resolved=True)
        with open(u.shard_file, "rb") as f:
            stamp = record_stamp(f, u.offset, os.fstat(f.fileno()).st_size)
        return hashlib.sha256(f"{ds.features_hash}:{stamp}".encode()).hexdigest()[:24]

    # --- mapping ---------------------------------------------------------------------------------------
    def pick_camera(self, ds: Dataset) -> Leaf:
        cams = ds.features.cameras
        if self.camera:
            want = self.camera.removeprefix(f"{ds.features.steps_key}/")
            for c in cams:
                if want in (c.path, c.path.rsplit("/", 1)[-1]):
                    return c
            raise SourceError(f"no camera {self.camera!r} (cameras: {', '.join(c.path for c in cams)}; pass --camera)")
        layout = self._layout(ds)
        for pref in (*layout.cameras, "observation/image"):
            for c in cams:
                if c.path == pref:
                    return c
        return min(cams, key=lambda c: c.path)

    def _layout(self, ds: Dataset) -> Layout:
        return LAYOUTS[self.layout] if self.layout != "auto" else ds.layout

    def action_leaves(self, ds: Dataset) -> tuple[str, list[Leaf]]:
        """(action feature path, its numeric leaves in the documented flattening order)."""
        want = self.action or "action"
        steps = ds.features.steps
        leaf = ds.features.step(want)
        if leaf is not None:
            if leaf.kind != "tensor":
                raise SourceError(f"--action {want!r} is a {leaf.kind} feature, not a tensor")
            return want, [leaf]
        parts = [f for f in steps if f.path.startswith(want + "/") and f.kind == "tensor"]
        if not parts and self.action:
            raise SourceError(f"no action feature {want!r} (step tensors: "
                              f"{', '.join(f.path for f in steps if f.kind == 'tensor')})")

        def order(f: Leaf) -> tuple[int, str]:
            name = f.path[len(want) + 1 :]
            return (ACTION_ORDER.index(name) if name in ACTION_ORDER else len(ACTION_ORDER), name)

        return want, sorted(parts, key=order)

    def language_leaves(self, ds: Dataset) -> list[Leaf]:
        texts = [f for f in ds.features.steps if f.kind == "text"]
        layout = self._layout(ds)
        first = [f for name in layout.language for f in texts if f.path == name]
        rest = sorted((f for f in texts if f not in first and "instruction" in f.path), key=lambda f: f.path)
        return first + rest

    def read(self, unit: Unit) -> Iterator[EpisodeRecord | EpisodeFailure]:
        u = _as_record_unit(unit)
        if u.problem:
            raise SourceError(u.problem)
        ds = load_dataset(u.dataset, resolved=True)
        with open(u.shard_file, "rb") as f:
            # the record is held whole while its episode is written: it counts against the episode budget
            data = read_record(f, u.offset, os.fstat(f.fileno()).st_size,
                               check=lambda n: check_bytes(n, f"record of {n} bytes at offset {u.offset}"))
        example = parse_example(data)
        del data
        yield from self._episodes(u, ds, example)

    def _episodes(self, u: RecordUnit, ds: Dataset, ex: dict[str, tuple[str, Any]]) -> Iterator[EpisodeRecord]:
        sk = ds.features.steps_key
        cam = self.pick_camera(ds)
        warnings = list(ds.warnings) if u.first else []
        images = _bytes_of(ex, f"{sk}/{cam.path}")
        if images is None:
            raise RecordError(f"feature {sk}/{cam.path}: missing from the record (a camera)")
        n = len(images)
        flags = {}
        for flag in FLAGS:
            v = ex.get(f"{sk}/{flag}")
            if v is not None and v[0] == "int":
                if len(v[1]) != n:
                    raise RecordError(f"feature {sk}/{flag}: {len(v[1])} values for {n} steps of {sk}/{cam.path}")
                flags[flag] = v[1].astype(bool)
        if n == 0:
            raise RecordError("the episode has no steps")
        # numeric step features
        action_key, action_parts = self.action_leaves(ds)
        arrays: dict[str, np.ndarray] = {}
        for leaf in ds.features.steps:
            if (leaf.kind != "tensor" or leaf.path in FLAGS or leaf.encoding not in ("none", "")
                    or (leaf.size is not None and leaf.size > MAX_STATE_VALUES)):
                continue
            arr, why = _tensor(ex, f"{sk}/{leaf.path}", leaf, n)
            if arr is None:
                warnings.append(f"feature {sk}/{leaf.path}: {why}; left out")
                continue
            arrays[leaf.path] = arr
        action_cols, layout_cols = [], []
        col = 0
        for leaf in action_parts:
            if leaf.path not in arrays:
                action_cols = []
                warnings.append(f"feature {sk}/{leaf.path}: unreadable, so the episode has no actions")
                break
            a = arrays[leaf.path]
            action_cols.append(a)
            layout_cols.append([leaf.path, col, col + a.shape[1]])
            col += a.shape[1]
        action_paths = {leaf.path for leaf in action_parts}
        states = {_key(p): a for p, a in arrays.items() if p not in action_paths}
        actions = np.concatenate(action_cols, axis=1) if action_cols else None
        texts = {leaf.path: _texts(ex, f"{sk}/{leaf.path}") for leaf in self.language_leaves(ds)}
        metadata = _episode_metadata(ex, ds.features)
        # segments: is_first starts an episode, is_last ends one
        starts = {0}
        if "is_first" in flags:
            starts |= {int(t) for t in np.flatnonzero(flags["is_first"])}
        if "is_last" in flags:
            starts |= {int(t) + 1 for t in np.flatnonzero(flags["is_last"]) if t + 1 < n}
        bounds = sorted(starts) + [n]
        segments = [(a, b) for a, b in itertools.pairwise(bounds) if b > a]
        fps_given = self.fps is not None
        fps = float(self.fps or self._layout(ds).fps)
        cams = {c.path: c.describe() for c in ds.features.cameras}
        for k, (a, b) in enumerate(segments):
            key = "" if len(segments) == 1 else f"e{k}"
            language, alternatives = _language(texts, a, b)
            extra: dict[str, Any] = {
                "layout": self._layout(ds).name, "dataset": ds.name, "dataset_dir": str(ds.root),
                "version": ds.root.name, "split": self.split, "shard": os.path.basename(u.shard_file), "record": u.index,
                "camera_key": f"{sk}/{cam.path}", "cameras": cams, "fps_assumed": not fps_given,
                "is_first": bool(flags["is_first"][a]) if "is_first" in flags else None,
                "is_last": bool(flags["is_last"][b - 1]) if "is_last" in flags else None,
                "is_terminal": bool(flags["is_terminal"][a:b].any()) if "is_terminal" in flags else None,
                "episode_metadata": metadata,
            }
            if len(segments) > 1:
                extra["steps"] = [a, b]
            if actions is not None:
                extra["action_key"] = action_key
                extra["action_layout"] = layout_cols
            if alternatives:
                extra["language_alternatives"] = alternatives
            seg_states = {name: v[a:b] for name, v in states.items()}
            yield self._record(key, images[a:b], cam, f"feature {sk}/{cam.path}", a, fps, language, extra,
                               actions[a:b] if actions is not None else None, seg_states, warnings if k == 0 else [])
            if self.cameras == "all":
                for other in ds.features.cameras:
                    if other.path == cam.path:
                        continue
                    data = _bytes_of(ex, f"{sk}/{other.path}")
                    if data is None or len(data) != n:
                        got = "missing" if data is None else f"{len(data)} images for {n} steps"
                        yield EpisodeFailure(_join(key, _key(other.path)), f"feature {sk}/{other.path}: {got}")
                        continue
                    view = {**extra, "camera_key": f"{sk}/{other.path}", "view_of": key or "(the record's episode)"}
                    view.pop("action_layout", None)
                    yield self._record(_join(key, _key(other.path)), data[a:b], other,
                                       f"feature {sk}/{other.path}", a, fps, language, view, None, {}, [])

    def _record(self, key: str, images: list[bytes], cam: Leaf, where: str, first_step: int, fps: float,
                language: str, extra: dict[str, Any], actions: np.ndarray | None, states: dict[str, np.ndarray],
                warnings: list[str]) -> EpisodeRecord:
        n = len(images)
        stamps = np.arange(n, dtype=np.float64) / fps
        skipped: list[int] = []
        frame_warnings: list[str] = []
        policy = self.on_corrupt_frame

        def chunks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            # each frame is checked and decoded once, by the shared decoder (sources.images: structure, pixel
            # budget, decoder warnings), straight to RGB where OpenCV can (IMREAD_COLOR_RGB); that decoded
            # frame is what is yielded, as a chunk of one frame (no copy into a block), with its source bytes
            shape: tuple | None = None
            for t in range(n):
                data = images[t]

                def decode(data: bytes = data, want: tuple | None = shape) -> np.ndarray:
                    img = decode_checked(data, _DECODE_FLAGS, f"{cam.encoding or 'encoded'} image")
                    if want is not None and img.shape != want:
                        raise SourceError(f"{img.shape[0]}x{img.shape[1]} image, the episode's first is "
                                          f"{want[0]}x{want[1]}")
                    return img

                img = decode_with_policy(decode, f"{where} step {first_step + t}", policy, t, skipped,
                                         frame_warnings)
                if img is None:
                    continue
                if DECODE_BGR:  # an OpenCV without IMREAD_COLOR_RGB decodes to BGR (as decode_image does)
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
                shape = img.shape
                yield EncodedFrames.wrap(img[None], [data], store_decoded=True), stamps[t : t + 1]
            if n and len(skipped) == n:
                raise SourceError(f"{where}: no decodable image ({n} damaged)")

        def finish(record: EpisodeRecord, _times: np.ndarray) -> None:
            record.warnings += frame_warnings
            if skipped:
                record.extra["skipped_frames"] = list(skipped)
                if record.actions is not None:
                    record.actions = np.delete(record.actions, skipped, axis=0)
                for name in list(record.states):
                    record.states[name] = np.delete(record.states[name], skipped, axis=0)

        return EpisodeRecord(key=key, chunks=chunks(), language=language, task=language, fps=fps, camera=cam.path,
                             actions=actions, states=states, extra=extra, warnings=list(warnings), finish=finish)

    # --- listing ---------------------------------------------------------------------------------------
    def describe(self, path: Path) -> list[str]:
        """What ``ingest rlds --list`` prints: per dataset, its layout, splits, cameras and features."""
        lines: list[str] = []
        for root in find_datasets(Path(path).expanduser()):
            try:
                ds = load_dataset(root)
            except SourceError as err:
                lines.append(f"{root}: {err}")
                continue
            lines.append(f"{root}: dataset {ds.name}, layout {self._layout(ds).name} "
                         f"({self._layout(ds).about}), default fps {self._layout(ds).fps:g}")
            for split in ds.info.get("splits", []) or []:
                if isinstance(split, dict):
                    shard_lengths = split.get("shardLengths", []) or []
                    try:
                        count = sum(int(x) for x in shard_lengths)
                    except (TypeError, ValueError):
                        count = -1
                    lines.append(f"  split {split.get('name')}: {len(shard_lengths)} shard(s), {count} episode(s)")
            try:
                main = self.pick_camera(ds).path if ds.features.cameras else None
            except SourceError as err:
                main, _ = None, lines.append(f"  {err}")
            for c in ds.features.cameras:
                lines.append(f"  camera {c.path}: {c.describe()}{'  <- flow camera' if c.path == main else ''}")
            if not ds.features.cameras:
                lines.append("  no video streams (no colour image feature)")
            try:
                key, parts = self.action_leaves(ds)
                lines.append(f"  actions: {key} = " + (" + ".join(f"{p.path} [{p.size}]" for p in parts) or "none"))
            except SourceError as err:
                lines.append(f"  actions: {err}")
            langs = self.language_leaves(ds)
            lines.append(f"  language: {', '.join(f.path for f in langs) or 'none'}")
            lines += [f"  {line}" for line in ds.features.describe()]
        return lines


def _as_record_unit(unit: Unit) -> RecordUnit:
    if isinstance(unit, RecordUnit):
        return unit
    raise SourceError(f"{unit.path}: not an RLDS record unit")


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _bytes_of(ex: dict[str, tuple[str, Any]], key: str) -> list[bytes] | None:
    v = ex.get(key)
    if v is None:
        return None
    if v[0] == "empty":
        return []
    if v[0] != "bytes":
        raise RecordError(f"feature {key}: holds {v[0]} values, expected encoded images (bytes)")
    return v[1]


def _tensor(ex: dict[str, tuple[str, Any]], key: str, leaf: Leaf, n: int) -> tuple[np.ndarray | None, str]:
    """(n, d) float32 of a numeric step tensor, or (None, why)."""
    v = ex.get(key)
    if v is None:
        return None, "missing from the record"
    if leaf.encoding not in ("none", ""):
        return None, f"tensor encoding {leaf.encoding!r} is not supported"
    kind, values = v
    if kind == "empty":
        values = np.zeros(0, np.float32)
    elif kind not in ("float", "int"):
        return None, f"holds {kind} values, expected numbers ({leaf.dtype})"
    size = leaf.size
    if size is None:
        if len(values) % n:
            return None, f"{len(values)} values do not split into {n} steps"
        size = len(values) // n
    if len(values) != n * size:
        return None, f"{len(values)} values for {n} steps of shape {list(leaf.shape)}"
    if size > MAX_STATE_VALUES:
        return None, f"{size} values a step, more than a low-dimensional state ({MAX_STATE_VALUES})"
    return np.asarray(values, dtype=np.float32).reshape(n, max(size, 1) if size else 0), ""


def _texts(ex: dict[str, tuple[str, Any]], key: str) -> list[str]:
    v = ex.get(key)
    if v is None or v[0] != "bytes":
        return []
    return [b.decode("utf-8", "replace") for b in v[1]]


def _language(texts: dict[str, list[str]], a: int, b: int) -> tuple[str, list[str]]:
    seen: list[str] = []
    for values in texts.values():
        for s in values[a:b]:
            s = s.strip()
            if s and s not in seen:
                seen.append(s)
    return (seen[0], seen[1:]) if seen else ("", [])


def _episode_metadata(ex: dict[str, tuple[str, Any]], features: Features) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for leaf in features.episode:
        v = ex.get(leaf.path)
        if v is None or leaf.kind == "image":
            continue
        kind, values = v
        if kind == "bytes":
            vals: list[Any] = [x.decode("utf-8", "replace") for x in values[:_MAX_METADATA_VALUES]]
        elif kind in ("float", "int"):
            arr = values[:_MAX_METADATA_VALUES]
            if leaf.dtype == "bool":
                vals = [bool(x) for x in arr]
            elif kind == "int":
                vals = [int(x) for x in arr]
            else:
                vals = [float(x) if math.isfinite(x) else str(x) for x in arr]
        else:
            vals = []
        out[leaf.path.removeprefix("episode_metadata/")] = vals[0] if len(vals) == 1 and not leaf.shape else vals
    return out


register("rlds")(RLDSSource)
