"""Store and Episode handles: the read side of the layout described in ``layout``."""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from sofdata.errors import ProductError, StoreError
from sofdata.store import layout
from sofdata.store.writer import (
    EpisodeWriter,
    ProductWriter,
    clean_stale_staging,
    write_json_atomic,
)

log = logging.getLogger(__name__)


def _read_attrs(group_dir: Path) -> dict[str, Any] | None:
    """Read ``attrs['sofdata']`` of a zarr v3 group straight from its zarr.json (fast listing)."""
    meta_file = layout.group_meta(group_dir)
    try:
        doc = json.loads(meta_file.read_text())
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StoreError(f"{meta_file}: corrupt metadata ({err})") from err
    except OSError as err:
        raise StoreError(f"{meta_file}: unreadable metadata ({err})") from err
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    meta = attrs.get(layout.META_KEY) if isinstance(attrs, dict) else None
    if meta is None and not (isinstance(doc, dict) and isinstance(attrs, dict | None)):
        raise StoreError(f"{meta_file}: corrupt metadata (not a zarr group document)")
    if meta is not None and not isinstance(meta, dict):
        raise StoreError(f"{meta_file}: corrupt metadata ({layout.META_KEY!r} is not a mapping)")
    return meta


@dataclass(frozen=True)
class ProductVersion:
    """A named flow or skill version recorded at store level."""

    kind: str
    name: str
    record: dict[str, Any]


class Episode:
    """A committed episode. Arrays are read lazily from the store."""

    def __init__(self, store: "Store", episode_id: str, meta: dict[str, Any]) -> None:
        self.store = store
        self.id = episode_id
        self.meta = meta

    def __repr__(self) -> str:
        return f"Episode({self.id!r}, frames={self.num_frames}, {self.height}x{self.width})"

    @property
    def path(self) -> Path:
        return layout.episode_dir(self.store.root, self.id)

    language = property(lambda self: self.meta.get("language", ""))
    num_frames = property(lambda self: int(self.meta["num_frames"]))
    height = property(lambda self: int(self.meta["height"]))
    width = property(lambda self: int(self.meta["width"]))
    fps = property(lambda self: self.meta.get("fps"))
    source = property(lambda self: self.meta.get("source", ""))
    task = property(lambda self: self.meta.get("task", ""))
    has_actions = property(lambda self: bool(self.meta.get("has_actions")))

    def _array(self, name: str) -> zarr.Array:
        return zarr.open_array(str(self.path / name), mode="r")

    def frames(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(T,H,W,3) uint8 RGB frames in true orientation (or the slice ``start:stop``)."""
        return self._array(layout.FRAMES)[start:stop]

    def iter_frames(self, batch: int = layout.FRAME_CHUNK_T) -> Iterator[np.ndarray]:
        arr = self._array(layout.FRAMES)
        for s in range(0, arr.shape[0], batch):
            yield arr[s : s + batch]

    def timestamps(self) -> np.ndarray:
        return self._array(layout.TIMESTAMPS)[:]

    def actions(self) -> np.ndarray | None:
        """(T,A) float32 actions of an action-labeled episode, else None."""
        return self._array(layout.ACTIONS)[:] if self.has_actions else None

    def heldout_actions(self) -> np.ndarray | None:
        """Actions withheld from training (action-free videos of simulated sources)."""
        if not self.meta.get("has_heldout_actions"):
            return None
        return self._array(layout.HELDOUT_ACTIONS)[:]

    def states(self) -> dict[str, np.ndarray]:
        return {k: self._array(f"{layout.STATES}/{k}")[:] for k in self.meta.get("state_keys", [])}

    # products ---------------------------------------------------------
    def product_names(self, kind: str) -> list[str]:
        base = self.path / kind
        if not base.is_dir():
            return []
        return sorted(p.name for p in base.iterdir() if layout.is_group(p))

    def product_lineage(self, kind: str, version: str) -> dict[str, Any] | None:
        return _read_attrs(layout.product_dir(self.store.root, self.id, kind, version))

    def has_product(self, kind: str, version: str) -> bool:
        return self.product_lineage(kind, version) is not None

    def _product_array(self, kind: str, name: str | None, array: str) -> zarr.Array:
        version = self.store.resolve_product(kind, name)
        path = layout.product_dir(self.store.root, self.id, kind, version)
        if not path.is_dir():
            raise ProductError(
                f"episode {self.id} has no {kind} version {version!r}; run the {kind} stage first"
            )
        return zarr.open_array(str(path / array), mode="r")

    def flow(self, name: str | None = None, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(T-1,h,w,2) float32 forward flow in pixels of (h,w); channel 0 = x."""
        return self._product_array(layout.FLOW, name, layout.FLOW)[start:stop].astype(np.float32)

    def flow_index(self, name: str | None = None) -> np.ndarray:
        """(T',2) int32: the frame pair (a, b) behind each stored flow field."""
        return self._product_array(layout.FLOW, name, layout.FLOW_INDEX)[:]

    def skills(self, name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(codes (S,n) int16, starts (S,) int32) of a skill version."""
        codes = self._product_array(layout.SKILLS, name, layout.CODES)[:]
        starts = self._product_array(layout.SKILLS, name, layout.STARTS)[:]
        return codes, starts


class Store:
    """Handle on a sofdata store directory. Create with ``create_store`` or ``open_store``."""

    def __init__(self, root: Path, meta: dict[str, Any]) -> None:
        self.root = root
        self.meta = meta

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    # episodes ---------------------------------------------------------
    def episode_ids(self) -> list[str]:
        base = self.root / layout.EPISODES
        return sorted(p.name for p in base.iterdir() if layout.is_group(p))

    def episodes(self, ids: list[str] | None = None, *, errors: list[str] | None = None) -> list[Episode]:
        """The committed episodes (all, or ``ids``). With an ``errors`` list, an episode whose metadata
        cannot be read is left out with one line there instead of failing the listing."""
        out = []
        for eid in ids if ids is not None else self.episode_ids():
            try:
                meta = _read_attrs(layout.episode_dir(self.root, eid))
            except StoreError as err:
                if errors is None:
                    raise
                errors.append(f"episode {eid}: {err}")
                continue
            if meta is None:
                if ids is not None:
                    raise StoreError(f"no episode {eid!r} in {self.root}")
                continue
            out.append(Episode(self, eid, meta))
        return out

    def episode(self, episode_id: str) -> Episode:
        if not layout.is_valid_id(episode_id):
            raise StoreError(f"invalid episode id {episode_id!r}")
        return self.episodes([episode_id])[0]

    def has_episode(self, episode_id: str) -> bool:
        return layout.is_group(layout.episode_dir(self.root, episode_id))

    def __len__(self) -> int:
        return len(self.episode_ids())

    # writing ----------------------------------------------------------
    def episode_writer(self, episode_id: str, meta: dict[str, Any]) -> EpisodeWriter:
        return EpisodeWriter(self.root, episode_id, meta)

    def product_writer(self, episode_id: str, kind: str, version: str) -> ProductWriter:
        return ProductWriter(self.root, episode_id, kind, version)

    def clean_staging(self) -> list[str]:
        return clean_stale_staging(self.root)

    def delete_episode(self, episode_id: str) -> None:
        path = layout.episode_dir(self.root, episode_id)
        if path.is_dir():
            shutil.rmtree(path)

    # source records (incremental ingest) -------------------------------
    def _source_file(self, key: str) -> Path:
        return self.root / layout.SOURCES / f"{key}.json"

    def source_record(self, key: str) -> dict[str, Any] | None:
        path = self._source_file(key)
        try:
            record = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise StoreError(f"{path}: corrupt source record ({err})") from err
        if not isinstance(record, dict):
            raise StoreError(f"{path}: corrupt source record (not a JSON object)")
        return record

    def write_source_record(self, key: str, record: dict[str, Any]) -> None:
        write_json_atomic(self._source_file(key), {**record, "written_at": time.time()})

    # products ---------------------------------------------------------
    def product_versions(self, kind: str) -> list[ProductVersion]:
        base = self.root / layout.PRODUCTS / kind
        if not base.is_dir():
            return []
        out = []
        for p in sorted(base.iterdir()):
            record = _read_attrs(p)
            if record is not None:
                out.append(ProductVersion(kind, p.name, record))
        return out

    def product_version(self, kind: str, name: str) -> ProductVersion:
        for v in self.product_versions(kind):
            if v.name == name:
                return v
        raise ProductError(f"no {kind} version {name!r} in {self.root}")

    def register_product(self, kind: str, name: str, record: dict[str, Any]) -> None:
        """Record a product version at store level (written by the stage's coordinator)."""
        if not layout.is_valid_id(name):
            raise ProductError(f"invalid {kind} version name {name!r}")
        path = layout.product_record_dir(self.root, kind, name)
        group = zarr.open_group(str(path), mode="a")
        group.attrs[layout.META_KEY] = {**record, "name": name, "kind": kind}

    def unregister_product(self, kind: str, name: str) -> None:
        """Forget a version's store-level record (a run that committed nothing for it)."""
        if layout.is_valid_id(name):
            shutil.rmtree(layout.product_record_dir(self.root, kind, name), ignore_errors=True)

    def resolve_product(self, kind: str, name: str | None) -> str:
        """The version to use: ``name`` if given, else the only one; ambiguity is an error."""
        versions = [v.name for v in self.product_versions(kind)]
        if name is not None:
            if name not in versions:
                listed = ", ".join(versions) or "none"
                raise ProductError(f"no {kind} version {name!r} in {self.root} (have: {listed})")
            return name
        if len(versions) == 1:
            return versions[0]
        if not versions:
            raise ProductError(f"{self.root} holds no {kind} version yet; run `sofdata {kind}` first")
        raise ProductError(
            f"{self.root} holds {len(versions)} {kind} versions ({', '.join(versions)}): "
            f"pass --{kind} NAME to choose one"
        )

    # summaries --------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Machine-readable description (the `inspect --json` document)."""
        eps = []
        for ep in self.episodes():
            eps.append(
                {
                    "id": ep.id,
                    "source": ep.source,
                    "language": ep.language,
                    "task": ep.task,
                    "num_frames": ep.num_frames,
                    "height": ep.height,
                    "width": ep.width,
                    "fps": ep.fps,
                    "has_actions": ep.has_actions,
                    "flows": ep.product_names(layout.FLOW),
                    "skills": ep.product_names(layout.SKILLS),
                }
            )
        return {
            "schema_version": self.meta.get("schema_version"),
            "path": str(self.root),
            "products": {
                kind: [{"name": v.name, **v.record} for v in self.product_versions(kind)]
                for kind in layout.PRODUCT_KINDS
            },
            "episodes": eps,
        }

    def disk_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.rglob("*") if p.is_file())


def _check_meta(root: Path, meta: dict[str, Any] | None) -> dict[str, Any]:
    if meta is None:
        raise StoreError(f"{root} is not a sofdata store (no sofdata metadata in zarr.json)")
    version = meta.get("schema_version")
    if version != layout.SCHEMA_VERSION:
        raise StoreError(
            f"{root} has store schema_version {version!r}; this sofdata reads version "
            f"{layout.SCHEMA_VERSION}. Upgrade sofdata or re-create the store."
        )
    return meta


def is_store(path: str | Path) -> bool:
    """Does ``path`` hold a store (or at least a Zarr root group)? Cheap: nothing is read."""
    return layout.is_group(Path(path).expanduser())


def create_store(path: str | Path, *, exist_ok: bool = True) -> Store:
    """Create a store directory (or open it if it exists and ``exist_ok``)."""
    root = Path(path).expanduser().resolve()
    if layout.is_group(root):
        if not exist_ok:
            raise StoreError(f"{root} already exists")
        return open_store(root)
    if root.exists() and any(root.iterdir()):
        raise StoreError(f"{root} exists and is not a sofdata store; choose an empty or new path")
    from sofdata.store.lineage import code_version

    # Built beside its final place and renamed, so a crash never leaves a store without metadata.
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.with_name(f".{root.name}.creating.{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    group = zarr.open_group(str(tmp), mode="w")
    meta = {
        "format": "sofdata-store",
        "schema_version": layout.SCHEMA_VERSION,
        "created_at": time.time(),
        "sofdata_version": code_version(),
    }
    group.attrs[layout.META_KEY] = meta
    group.create_group(layout.EPISODES)
    group.create_group(layout.PRODUCTS)
    if root.exists():
        root.rmdir()  # the empty directory checked above
    try:
        os.rename(tmp, root)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if layout.is_group(root):  # created concurrently by another process
            return open_store(root)
        raise
    return Store(root, meta)


def open_store(path: str | Path, *, create: bool = False) -> Store:
    """Open an existing store (``create=True`` makes it when missing)."""
    root = Path(path).expanduser().resolve()
    if root.exists() and not root.is_dir():
        raise StoreError(f"{root} is a file, not a store directory (NAME.zarr)")
    if not layout.is_group(root):
        if create:
            return create_store(root)
        raise StoreError(f"no sofdata store at {root}; create one with `sofdata ingest ... --store {path}`")
    return Store(root, _check_meta(root, _read_attrs(root)))
