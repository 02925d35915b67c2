"""The one shape every reader produces, and the registry of readers.

A *source* turns user paths into *units* (one file or folder each: the unit of
incremental bookkeeping and of parallel work) and reads each unit into
``EpisodeRecord`` objects. Frames are streamed as (frames, timestamps) chunks,
so a reader never needs to hold a whole recording in memory.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sofdata.errors import SourceError
from sofdata.store.layout import sanitize_id
from sofdata.store.lineage import file_fingerprint

FrameChunks = Iterable[tuple[np.ndarray, np.ndarray]]


@dataclass
class EpisodeRecord:
    """One episode as read from a source, before it is written to the store.

    ``chunks`` yields ``(frames (t,H,W,3) uint8 RGB upright, timestamps (t,) s)``;
    it is consumed once, lazily, so skipping an episode costs no decoding.
    """

    key: str
    chunks: FrameChunks
    language: str = ""
    fps: float | None = None
    camera: str = ""
    task: str = ""
    transform: str = "none"
    actions: np.ndarray | None = None
    actions_heldout: bool = False
    states: dict[str, np.ndarray] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    # Per-episode fingerprint where a unit's episodes can change independently
    # (a simulator job); None means the unit's fingerprint.
    fingerprint: str | None = None
    # Frames decoded from lossy video (mp4, webm): the ``source`` frame codec stores them as high-quality
    # JPEG rather than raw, so the store stays near the source's size.
    lossy_source: bool = False
    # Problems a reader handled by its policy (e.g. a corrupt frame skipped): printed as warnings.
    warnings: list[str] = field(default_factory=list)
    # Called with the (T,) frame timestamps after all chunks were consumed, to attach
    # what is known only then (e.g. a bag's action topic aligned to the frames).
    finish: Callable[["EpisodeRecord", np.ndarray], None] | None = None

    @classmethod
    def from_arrays(cls, key: str, frames: np.ndarray, timestamps: np.ndarray, **kw: Any) -> "EpisodeRecord":
        def chunks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            for s in range(0, len(frames), 64):
                yield np.asarray(frames[s : s + 64]), np.asarray(timestamps[s : s + 64])

        return cls(key=key, chunks=chunks(), **kw)


@dataclass(frozen=True)
class EpisodeFailure:
    """An episode of a unit that could not be read; the rest of the unit goes on."""

    key: str
    reason: str


@dataclass(frozen=True)
class Unit:
    """One input file or folder (or a simulator job) handled as a whole."""

    source: str
    path: str
    name: str  # prefix of the episode ids it yields

    @property
    def key(self) -> str:
        return hashlib.sha256(f"{self.source}:{self.path}".encode()).hexdigest()[:20]


class Source(Protocol):
    """A reader plugin: discover units in user paths and read them into episodes."""

    name: str

    def units(self, paths: list[Path]) -> list[Unit]: ...

    def fingerprint(self, unit: Unit) -> str: ...

    def read(self, unit: Unit) -> Iterator[EpisodeRecord | EpisodeFailure]: ...


class FileSource:
    """Base of the readers whose unit is one file or folder: its fingerprint is the path's content
    fingerprint (``file_fingerprint``), and a missing path is a SourceError named ``missing``."""

    missing = "file not found"

    def fingerprint(self, unit: Unit) -> str:
        path = Path(unit.path)
        if not path.exists():
            raise SourceError(self.missing)
        return file_fingerprint(path)


def path_tag(path: str | Path) -> str:
    """The short hash of a resolved source path that file units put in their episode ids (so two files
    of the same name in different folders get different ids)."""
    return hashlib.sha256(str(path).encode()).hexdigest()[:6]


def portable_id(episode_id: str, source: str | None) -> str:
    """An episode id without the hash of its source's absolute path: the same files read from another
    folder (or machine) give the same portable id. Ids with no such tag (simulated sources) are returned
    as they are."""
    if not source:
        return episode_id
    tag = f"-{path_tag(source)}"
    head, dot, rest = episode_id.partition(".")
    return (head.replace(tag, "", 1) + dot + rest) if tag in head else episode_id


def file_unit(source: str, path: Path) -> Unit:
    """A unit for a file: id prefix = sanitized stem + a short hash of the absolute path (``path_tag``)."""
    path = path.expanduser().resolve()
    tag = path_tag(path)
    stem = path.name.split(".")[0] if path.is_file() else path.name
    return Unit(source=source, path=str(path), name=f"{sanitize_id(stem)}-{tag}")


def expand_paths(paths: list[Path], suffixes: tuple[str, ...]) -> list[Path]:
    """Files given directly, plus files with one of ``suffixes`` found under given folders.

    Missing paths are kept so the ingest reports them as errors by name.
    """
    out: list[Path] = []
    for p in paths:
        p = Path(p).expanduser()
        if p.is_dir():
            out.extend(sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in suffixes))
        else:
            out.append(p)
    seen: set[Path] = set()
    unique = []
    for p in out:
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            unique.append(p)
    return unique


_REGISTRY: dict[str, Callable[..., Source]] = {}


def register(name: str) -> Callable[[Callable[..., Source]], Callable[..., Source]]:
    def deco(factory: Callable[..., Source]) -> Callable[..., Source]:
        _REGISTRY[name] = factory
        return factory

    return deco


def get_source(name: str, **options: Any) -> Source:
    import sofdata.sources  # noqa: F401  (registers the built-in readers)

    if name not in _REGISTRY:
        from sofdata.errors import ConfigError

        raise ConfigError(f"unknown source {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**options)


def available_sources() -> list[str]:
    import sofdata.sources  # noqa: F401

    return sorted(_REGISTRY)
