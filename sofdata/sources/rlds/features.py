"""TFDS ``features.json``: which flattened Example keys are images, tensors and text.

``features.json`` is TFDS's ``FeaturesDict`` proto written as JSON (camelCase names, int64 as
strings). Each feature has ``pythonClassName`` and one content key:

- ``featuresDict: {features: {name: feature}}`` nests (``observation``, ``action`` dicts);
- ``sequence: {feature, length}`` (``dataset_feature.Dataset`` or ``sequence_feature.Sequence``):
  the RLDS ``steps``; every key below it is stored once per step, concatenated over the episode;
- ``image: {shape: {dimensions}, dtype, encodingFormat}``: one encoded JPEG/PNG per step;
- ``tensor: {shape: {dimensions}, dtype, encoding}`` (``Tensor`` and ``Scalar``): numbers
  (float_list / int64_list; bools as 0/1) or, dtype ``string``, bytes;
- ``text: {}``: UTF-8 bytes;
- ``classLabel: {numClasses}``: an int64.

The Example key of a feature is its path joined with ``/`` (``steps/observation/image``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sofdata.errors import SourceError


class FeaturesError(SourceError):
    """features.json is missing, not JSON, or not a TFDS FeaturesDict."""


@dataclass(frozen=True)
class Leaf:
    """One flattened feature: ``path`` below its root (``observation/image``), kind image | tensor | text."""

    path: str
    kind: str
    shape: tuple[int, ...] = ()  # -1 where unknown
    dtype: str = ""
    encoding: str = ""  # image: jpeg | png; tensor: none | bytes | zlib | gzip
    description: str = ""

    @property
    def size(self) -> int | None:
        """Values per step (None when the shape has an unknown dimension)."""
        return None if any(d < 0 for d in self.shape) else math.prod(self.shape)

    def describe(self) -> str:
        dims = "x".join("?" if d < 0 else str(d) for d in self.shape) or "scalar"
        if self.kind == "image":
            return f"image {dims} {self.encoding or '?'}"
        if self.kind == "text":
            return "text"
        return f"tensor {dims} {self.dtype}"


@dataclass
class Features:
    """The leaves of a dataset: per-step (``steps/...``) and per-episode (``episode_metadata/...`` and
    any other top-level feature), plus the features of a type this reader does not know."""

    steps: list[Leaf] = field(default_factory=list)
    episode: list[Leaf] = field(default_factory=list)
    unknown: list[tuple[str, str]] = field(default_factory=list)  # (key, what it is)
    steps_key: str = "steps"

    def step(self, path: str) -> Leaf | None:
        return next((f for f in self.steps if f.path == path), None)

    @property
    def cameras(self) -> list[Leaf]:
        """Colour image features (uint8, 3 channels or channels unknown): what can become frames."""
        return [f for f in self.steps if f.kind == "image" and f.dtype in ("", "uint8")
                and (len(f.shape) < 3 or f.shape[2] in (3, -1))]

    def describe(self) -> list[str]:
        out = [f"{self.steps_key}/{f.path}: {f.describe()}" for f in self.steps]
        out += [f"{f.path}: {f.describe()} (per episode)" for f in self.episode]
        out += [f"{key}: {what} (not read)" for key, what in self.unknown]
        return out


def _dims(node: Any) -> tuple[int, ...]:
    dims = (node or {}).get("dimensions", []) if isinstance(node, dict) else []
    try:
        return tuple(int(d) for d in dims)
    except (TypeError, ValueError):
        raise FeaturesError(f"shape dimensions {dims!r} are not integers") from None


def _class(node: dict) -> str:
    return str(node.get("pythonClassName", "")).rsplit(".", 1)[-1]


def _walk(node: Any, path: str, out: Features, in_steps: bool) -> None:
    if not isinstance(node, dict):
        raise FeaturesError(f"feature {path or '(root)'} is a {type(node).__name__}, not an object")
    desc = str(node.get("description", ""))
    target = out.steps if in_steps else out.episode
    if "featuresDict" in node:
        feats = (node["featuresDict"] or {}).get("features", {})
        if not isinstance(feats, dict):
            raise FeaturesError(f"feature {path or '(root)'}: featuresDict.features is not an object")
        for name, child in feats.items():
            _walk(child, f"{path}/{name}" if path else str(name), out, in_steps)
    elif "sequence" in node:
        seq = node["sequence"] if isinstance(node["sequence"], dict) else {}
        if in_steps or path.count("/"):
            out.unknown.append((path, "nested sequence"))
            return
        if out.steps:
            out.unknown.append((path, "a second sequence of steps"))
            return
        out.steps_key = path
        if "feature" not in seq:
            raise FeaturesError(f"sequence {path} has no feature")
        _walk(seq["feature"], "", out, True)
    elif "image" in node:
        img = node["image"] if isinstance(node["image"], dict) else {}
        target.append(Leaf(path, "image", _dims(img.get("shape")), str(img.get("dtype", "uint8")),
                           str(img.get("encodingFormat", "")).lower(), desc))
    elif "tensor" in node:
        t = node["tensor"] if isinstance(node["tensor"], dict) else {}
        dtype = str(t.get("dtype", ""))
        kind = "text" if dtype == "string" else "tensor"
        target.append(Leaf(path, kind, _dims(t.get("shape")), dtype, str(t.get("encoding", "none")).lower() or "none",
                           desc))
    elif "text" in node or _class(node) == "Text":
        target.append(Leaf(path, "text", (), "string", "", desc))
    elif "classLabel" in node:
        target.append(Leaf(path, "tensor", (), "int64", "none", desc))
    else:
        content = [k for k in node if k not in ("pythonClassName", "description", "valueRange")]
        what = _class(node) or (content[0] if content else "empty feature")
        out.unknown.append((path, f"unknown feature type {what!r}"))


def parse_features(doc: Any) -> Features:
    """A parsed features.json document -> Features (FeaturesError where it is not a FeaturesDict)."""
    if not isinstance(doc, dict) or "featuresDict" not in doc:
        raise FeaturesError("features.json: not a TFDS FeaturesDict (no featuresDict at the top)")
    out = Features()
    _walk(doc, "", out, False)
    return out


def load_features(version_dir: Path) -> tuple[Features, bytes]:
    """features.json of a dataset version folder -> (Features, its raw bytes)."""
    path = version_dir / "features.json"
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FeaturesError(f"{path}: missing (a TFDS dataset folder holds features.json beside its shards)") from None
    except OSError as err:
        raise FeaturesError(f"{path}: cannot be read ({err.strerror or err})") from None
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FeaturesError(f"{path}: not valid JSON ({type(err).__name__}: {str(err)[:120]})") from None
    except RecursionError:
        raise FeaturesError(f"{path}: nested too deeply") from None
    try:
        return parse_features(doc), raw
    except FeaturesError as err:
        raise FeaturesError(f"{path}: {str(err).removeprefix('features.json: ')}") from None
    except RecursionError:
        raise FeaturesError(f"{path}: nested too deeply") from None
