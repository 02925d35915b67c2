"""Store and Episode handles: the read side of the layout described in ``layout``."""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from sofdata.errors import DamagedDataError, ProductError, StoreError, item_line
from sofdata.store import index as store_index
from sofdata.store import layout
from sofdata.store.frame_codec import FrameCodec, PackedFrames, frame_layout, read_frames
from sofdata.store.frames import as_hw, resize_frames
from sofdata.store.index import Catalog
from sofdata.store.integrity import CheckedArray, open_checked, read_json
from sofdata.store.writer import (
    EpisodeWriter,
    ProductWriter,
    clean_stale_staging,
    require_schema,
)

log = logging.getLogger(__name__)


def _read_attrs(group_dir: Path) -> dict[str, Any] | None:
    """Read ``attrs['sofdata']`` of a zarr v3 group straight from its zarr.json (fast listing).

    None when there is no zarr.json; DamagedDataError (one line) when it is not readable JSON metadata.
    """
    meta_file = layout.group_meta(group_dir)
    try:
        doc = read_json(meta_file)
    except (FileNotFoundError, NotADirectoryError):
        return None
    attrs = doc.get("attributes", {}) if isinstance(doc, dict) else None
    meta = attrs.get(layout.META_KEY) if isinstance(attrs, dict) else None
    if not isinstance(doc, dict) or not isinstance(attrs, dict) or (meta is not None and not isinstance(meta, dict)):
        raise DamagedDataError(f"{meta_file}: corrupt metadata (not a zarr group document)")
    return meta


@dataclass(frozen=True)
class ProductVersion:
    """A named flow or skill version recorded at store level."""

    kind: str
    name: str
    record: dict[str, Any]


class Episode:
    """A committed episode. Arrays are read lazily from the store."""

    def __init__(self, store: Store, episode_id: str, meta: dict[str, Any]) -> None:
        self.store = store
        self.id = episode_id
        self.meta = meta
        self._frames_dir: str | None = None
        self._packed: PackedFrames | None | bool = False  # False: the frames' zarr.json not read yet
        self._raw_frames: CheckedArray | None = None
        self._proxies: dict[tuple[int, int], CheckedArray | None] = {}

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

    @property
    def embodiment(self) -> dict[str, Any] | None:
        """The arm that made the episode, where its source records one (``extra.embodiment``: robot,
        gripper, controller, action space and dimension, control rate), else None."""
        emb = (self.meta.get("extra") or {}).get("embodiment")
        return emb if isinstance(emb, dict) else None

    def _array(self, name: str) -> CheckedArray:
        """An array of the episode whose reads fail (DamagedDataError naming it) on missing or corrupt chunks."""
        record = (self.meta.get(layout.INTEGRITY_KEY) or {}).get("arrays", {})
        return open_checked(self.path / name, f"episode {self.id}: {name}",
                            record.get(name, {}) if record else None)

    @property
    def frame_codec(self) -> str:
        """How the frames are stored: raw (Blosc array; stores before schema 2), png, jpeg:Q or source."""
        return str(self.meta.get("frame_codec", "raw"))

    def frames(self, start: int = 0, stop: int | None = None, size: int | tuple[int, int] | None = None) -> np.ndarray:
        """(T,H,W,3) uint8 RGB frames in true orientation (or the slice ``start:stop``).

        ``size`` (h = w, or (h, w)): the frames resized with INTER_AREA, as ``resize_frames`` does;
        JPEG-coded frames then decode at a reduced scale first (``frame_codec.decode_image_at``),
        several times faster when the size is a fraction of the camera's. Readers that want frames
        at a working size pass it here, so every loader sees the same pixels. Where the episode
        has frame proxies at that size (``sofdata proxies``), they are read instead: the same
        pixels, without decoding camera-size frames.
        """
        hw = as_hw(size)
        if hw == (self.height, self.width):
            hw = None
        if hw is not None:
            proxy = self.proxy(hw)
            if proxy is not None:
                return proxy[start:stop]
        return self.decoded_frames(start, stop, hw)

    def proxy(self, hw: tuple[int, int]) -> CheckedArray | None:
        """The committed, current frame proxies at (h, w), or None (looked up once per Episode handle,
        until ``forget_proxies``)."""
        hw = as_hw(hw)
        if hw not in self._proxies:
            self._proxies[hw] = None
            name = layout.proxy_name(hw)
            lineage = self._tree_lineage(layout.PROXIES, name)
            if (lineage is not None and lineage.get("episode_committed_at") == self.meta.get("committed_at")
                    and lineage.get("num_frames") == self.num_frames):
                record = (lineage.get(layout.INTEGRITY_KEY) or {}).get("arrays", {})
                path = layout.product_dir(self.store.root, self.id, layout.PROXIES, name) / layout.FRAMES
                self._proxies[hw] = open_checked(path, f"episode {self.id}: proxies {name}/frames",
                                                 record.get(layout.FRAMES, {}) if record else None)
        return self._proxies[hw]

    def forget_proxies(self) -> None:
        """Look the proxies up again on the next sized read (after ``sofdata proxies`` wrote some)."""
        self._proxies.clear()

    def frame_chunk(self, size: int | tuple[int, int] | None) -> int:
        """Frames one storage read of ``frames(size=size)`` decodes: a proxy chunk, a raw chunk, or one image."""
        hw = as_hw(size)
        if hw is not None and hw != (self.height, self.width) and self.proxy(hw) is not None:
            return layout.proxy_chunk_t(hw)
        return 1 if self.frame_codec != "raw" else layout.FRAME_CHUNK_T

    def decoded_frames(self, start: int = 0, stop: int | None = None,
                       hw: tuple[int, int] | None = None) -> np.ndarray:
        """``frames`` from the stored frames themselves, never from proxies."""
        if self.frame_codec == "raw":
            if self._raw_frames is None:  # opened once per Episode (metadata parsing cost about 1 ms a read)
                self._raw_frames = self._array(layout.FRAMES)
            return resize_frames(self._raw_frames[start:stop], hw)
        lo, hi, _ = slice(start, stop).indices(self.num_frames)
        packed = self._packed_frames()
        if packed is not None:
            return packed.read(lo, max(lo, hi), (self.height, self.width), hw)
        return read_frames(self._frames_dir, (self.height, self.width), lo, max(lo, hi), hw)

    def _packed_frames(self) -> PackedFrames | None:
        """The reader of packed image frames (their shard indices cached), None for one file per frame;
        which one, the frames array's zarr.json says (read once per Episode handle)."""
        if self._packed is False:
            if self._frames_dir is None:  # the path arithmetic cost about 50 us per read, as much as the file read
                self._frames_dir = str(self.path / layout.FRAMES)
            try:
                shard_t = frame_layout(self._frames_dir)
            except DamagedDataError as err:
                raise DamagedDataError(f"episode {self.id}: {err}") from None
            self._packed = None if shard_t is None else \
                PackedFrames(self._frames_dir, shard_t, self.num_frames, f"episode {self.id}")
        return self._packed  # type: ignore[return-value]

    def frame_bytes(self, t: int) -> bytes:
        """The stored JPEG/PNG bytes of frame ``t`` of an image-coded episode (``source``: the source's own)."""
        if self.frame_codec == "raw":
            raise StoreError(f"episode {self.id}: frames are stored raw (Blosc), not as images")
        if not 0 <= t < self.num_frames:
            raise IndexError(f"episode {self.id}: frame {t} of {self.num_frames}")
        packed = self._packed_frames()
        if packed is not None:
            return packed.frame_bytes(t)
        from sofdata.store.frame_codec import chunk_path

        try:
            return chunk_path(Path(self._frames_dir), t).read_bytes()  # type: ignore[arg-type]
        except FileNotFoundError:
            raise DamagedDataError(f"episode {self.id}: frame {t} is missing from the store") from None

    def iter_frames(self, batch: int = layout.FRAME_CHUNK_T) -> Iterator[np.ndarray]:
        for s in range(0, self.num_frames, batch):
            yield self.frames(s, s + batch)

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
        if self.store._index is not None:
            return sorted(self.store._index.products(self.id, kind))
        base = self.path / kind
        if not base.is_dir():
            return []
        return sorted(p.name for p in base.iterdir() if layout.is_group(p))

    def product_lineage(self, kind: str, version: str) -> dict[str, Any] | None:
        """The product's lineage; None when absent or damaged (a damaged product is then computed again)."""
        try:
            return self.store._attrs(self.id, kind, version)
        except DamagedDataError as err:
            log.warning("%s: the %s product is treated as absent (run `sofdata verify`)", err, kind)
            return None

    def _tree_lineage(self, kind: str, version: str) -> dict[str, Any] | None:
        """The product's lineage read from its zarr.json (reads of its arrays: what is there now, with its
        chunk record), None when absent or damaged."""
        try:
            return _read_attrs(layout.product_dir(self.store.root, self.id, kind, version))
        except (DamagedDataError, NotADirectoryError):
            return None

    def has_product(self, kind: str, version: str) -> bool:
        return self.product_lineage(kind, version) is not None

    def _product_array(self, kind: str, name: str | None, array: str) -> CheckedArray:
        version = self.store.resolve_product(kind, name)
        path = layout.product_dir(self.store.root, self.id, kind, version)
        if not path.is_dir():
            raise ProductError(
                f"episode {self.id} has no {kind} version {version!r}; run the {kind} stage first"
            )
        try:
            lineage = _read_attrs(path) or {}
        except DamagedDataError as err:
            raise DamagedDataError(f"episode {self.id}: {kind} {version}: {err}") from None
        record = (lineage.get(layout.INTEGRITY_KEY) or {}).get("arrays", {})
        return open_checked(path / array, f"episode {self.id}: {kind} {version}/{array}",
                            record.get(array, {}) if record else None)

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
        self._index = Catalog(root, _read_attrs, _read_source) if store_index.enabled() else None

    def _attrs(self, episode_id: str, kind: str | None = None, version: str = "") -> dict[str, Any] | None:
        """``attrs['sofdata']`` of an episode (``kind`` None) or of its ``kind`` product ``version``, from the
        episode index (``store/index.py``) when it is on, else from its zarr.json. The group's Path is built
        only for the tree: where the index answers, pathlib cost about 30 us per call (half of `status`'s
        CPU at 2,000 episodes)."""
        if self._index is None:
            if kind is None:
                return _read_attrs(layout.episode_dir(self.root, episode_id))
            return _read_attrs(layout.product_dir(self.root, episode_id, kind, version))
        if kind is None:
            return self._index.episode(episode_id)
        return self._index.products(episode_id, kind).get(version)


    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    # episodes ---------------------------------------------------------
    def episode_ids(self) -> list[str]:
        if self._index is not None:
            self._index.refresh()
            return sorted(eid for eid in self._index.listing() if layout.is_valid_id(eid) and self._has(eid))
        base = self.root / layout.EPISODES
        return sorted(p.name for p in base.iterdir() if layout.is_group(p))

    def _has(self, eid: str) -> bool:
        try:
            return self._index.episode(eid) is not None  # type: ignore[union-attr]
        except DamagedDataError:
            return True  # a group all the same (its zarr.json is there)

    def episodes(self, ids: list[str] | None = None, *, errors: list[str] | None = None) -> list[Episode]:
        """The committed episodes (or those of ``ids``). An episode whose metadata is damaged is left out
        with one line in ``errors`` when that list is given; else, listing all, with one warning naming it
        (`sofdata verify` reports it); asked for by id without ``errors``, it is an error."""
        out = []
        if self._index is not None and ids is None:
            self._index.refresh()
            listed = sorted(eid for eid in self._index.listing() if layout.is_valid_id(eid))
        else:
            listed = self.episode_ids() if ids is None else None
        for eid in ids if ids is not None else listed:
            try:
                meta = self._attrs(eid)
            except StoreError as err:
                if errors is not None:
                    errors.append(item_line(f"episode {eid}", str(err)))
                elif ids is not None or not isinstance(err, DamagedDataError):
                    raise
                else:
                    log.warning("episode %s left out: %s (run `sofdata verify %s`)", eid, err, self.root)
                continue
            if meta is None:
                if ids is not None:
                    raise StoreError(f"no episode {eid!r} in {self.root}")
                continue
            out.append(Episode(self, eid, meta))
        if self._index is not None and listed is not None:  # a whole listing: what it had to read from the
            self._index.forget_missing()                    # tree is written to the index
            self._index.save()
        return out

    def save_index(self) -> None:
        """Fold the commits made since into the episode index (a whole listing does it itself; stages at
        their end): the next listing reads a few files, not one per episode."""
        if self._index is not None:
            self._index.refresh()
            self._index.save()

    def drop_index(self) -> None:
        """Forget the episode index (``sofdata verify`` does, having read the tree): the next listing
        rebuilds it from the tree."""
        store_index.drop(self.root)
        if self._index is not None:
            self._index = Catalog(self.root, _read_attrs, _read_source)

    def episode(self, episode_id: str) -> Episode:
        if not layout.is_valid_id(episode_id):
            raise StoreError(f"invalid episode id {episode_id!r}")
        return self.episodes([episode_id])[0]

    def has_episode(self, episode_id: str) -> bool:  # the tree: the writer's own check before reading a unit
        return layout.is_group(layout.episode_dir(self.root, episode_id))

    def __len__(self) -> int:
        return len(self.episode_ids())

    # writing ----------------------------------------------------------
    def episode_writer(self, episode_id: str, meta: dict[str, Any], *, frame_codec: str | FrameCodec = "source",
                       lossy_fallback: str | None = None) -> EpisodeWriter:
        """``frame_codec``: raw | png | jpeg[:Q] | source (the source's JPEG/PNG bytes where it has them,
        else ``lossy_fallback`` for frames decoded from lossy video, else raw); see ``frame_codec``."""
        return EpisodeWriter(self.root, episode_id, meta, frame_codec=frame_codec, lossy_fallback=lossy_fallback)

    def require_schema(self, version: int) -> None:
        """Raise the store's schema_version to ``version`` (see ``writer.require_schema``)."""
        if int(self.meta.get("schema_version") or 1) >= version:
            return
        meta = require_schema(self.root, version)
        if meta is not None:
            self.meta = meta

    def product_writer(self, episode_id: str, kind: str, version: str) -> ProductWriter:
        return ProductWriter(self.root, episode_id, kind, version)

    def clean_staging(self) -> list[str]:
        return clean_stale_staging(self.root)

    def delete_episode(self, episode_id: str) -> None:
        path = layout.episode_dir(self.root, episode_id)
        if path.is_dir():
            record = {"what": "episode", "episode": episode_id, "stamp": None, "value": None, "busy": None}
            trash = self.root / layout.TRASH / f"{episode_id}.deleted.{os.getpid()}.{uuid.uuid4().hex[:8]}"
            trash.parent.mkdir(parents=True, exist_ok=True)
            os.rename(path, trash)  # gone at once, for every reader
            shutil.rmtree(trash, ignore_errors=True)
            store_index.committed(self.root, record)

    # source records (incremental ingest) -------------------------------
    def _source_file(self, key: str) -> Path:
        return self.root / layout.SOURCES / f"{key}.json"

    def source_record(self, key: str) -> dict[str, Any] | None:
        """The record of a fully ingested source, None if absent; StoreError (one line) if damaged: the
        ingest stage then says so and reads the source again."""
        if self._index is not None:
            return self._index.source(key)
        return _read_source(self._source_file(key))

    def source_records(self) -> dict[str, dict[str, Any] | None]:
        """Every source record by key (None where damaged)."""
        base = self.root / layout.SOURCES
        if not base.is_dir():
            return {}
        out: dict[str, dict[str, Any] | None] = {}
        for f in sorted(base.glob("*.json")):
            try:
                rec = read_json(f)
            except DamagedDataError:
                rec = None
            out[f.stem] = rec if isinstance(rec, dict) else None
        return out

    def forget_source(self, key: str) -> None:
        """Drop a source record: the next ingest reads that source again."""
        self._source_file(key).unlink(missing_ok=True)
        # source records have no intent record: the index's copy is checked against the file's stamp, and
        # in trust mode a stale copy only makes ingest check the unit's episodes, which are gone here
        store_index.committed(self.root, {"what": "source", "key": key, "stamp": None, "value": None, "busy": None})

    def write_source_record(self, key: str, record: dict[str, Any]) -> None:
        """Write-then-rename; the episode index of this process takes it (a cache of a cache: a source
        record only lets ingest skip a unit whose fingerprint and episodes match)."""
        path = self._source_file(key)
        value = {**record, "written_at": time.time()}
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:6]}.tmp")
        try:
            tmp.write_text(json.dumps(value, indent=2, sort_keys=True, default=str))
        except FileNotFoundError:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(value, indent=2, sort_keys=True, default=str))
        os.replace(tmp, path)
        if self._index is not None or store_index._LIVE:  # this process's catalogs take it (saved at the end)
            store_index.committed(self.root, {"what": "source", "key": key, "stamp": store_index._file_stamp(path),
                                              "value": json.loads(json.dumps(value, default=str)), "busy": None})

    # products ---------------------------------------------------------
    def product_versions(self, kind: str) -> list[ProductVersion]:
        base = self.root / layout.PRODUCTS / kind
        if not base.is_dir():
            return []
        out = []
        for p in sorted(base.iterdir()):
            try:
                record = _read_attrs(p)
            except DamagedDataError as err:  # registered again by the next run of its stage
                log.warning("%s: %s version %s left out (run `sofdata verify`)", err, kind, p.name)
                continue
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
        try:
            _read_attrs(path)
        except DamagedDataError:
            (path / "zarr.json").unlink()  # a damaged record is replaced by this one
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
                    "embodiment": ep.embodiment,
                    "frame_codec": ep.frame_codec,
                    "flows": ep.product_names(layout.FLOW),
                    "skills": ep.product_names(layout.SKILLS),
                    "proxies": ep.product_names(layout.PROXIES),
                }
            )
        self.save_index()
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
        """Bytes of every file under the store (one scandir per folder and one lstat per file, no pathlib:
        the walk with ``Path.rglob`` took 19 ms per episode of 25 files). With the episode index, the
        episodes' and products' bytes are its figures (recorded at each commit), the rest is walked."""
        if self._index is None:
            return store_index.tree_bytes(str(self.root))
        self._index.refresh()
        total = self._index.disk_bytes()
        self._index.save()
        with os.scandir(self.root) as it:
            for entry in it:
                if entry.name == layout.EPISODES and entry.is_dir(follow_symlinks=False):
                    total += store_index.tree_bytes(entry.path, skip=frozenset(self._index.listing()))
                elif entry.is_dir(follow_symlinks=False):
                    total += store_index.tree_bytes(entry.path)
                elif entry.is_file(follow_symlinks=False):
                    total += entry.stat(follow_symlinks=False).st_size
        return total


def _read_source(path: Path) -> dict[str, Any] | None:
    """A source record from its file; None if absent; StoreError (one line) if damaged."""
    try:
        record = read_json(path)
    except FileNotFoundError:
        return None
    except DamagedDataError as err:  # the caller says so and reads the source again
        raise StoreError(f"{path}: corrupt source record ({str(err).split(': ', 1)[-1]})") from err
    if not isinstance(record, dict):
        raise StoreError(f"{path}: corrupt source record (not a JSON object)")
    return record


def _check_meta(root: Path, meta: dict[str, Any] | None) -> dict[str, Any]:
    if meta is None:
        raise StoreError(f"{root} is not a sofdata store (no sofdata metadata in zarr.json)")
    version = meta.get("schema_version")
    if version not in layout.READABLE_SCHEMA_VERSIONS:
        newer = isinstance(version, int) and version > layout.SCHEMA_VERSION
        raise StoreError(
            f"{root} has store schema_version {version!r}; this sofdata reads versions "
            f"{', '.join(map(str, layout.READABLE_SCHEMA_VERSIONS))}. "
            + ("Upgrade sofdata to read it." if newer else "Re-create the store.")
        )
    return meta


def is_store(path: str | Path) -> bool:
    """Does ``path`` hold a store (or at least a Zarr root group)? Cheap: nothing is read."""
    return layout.is_group(Path(path).expanduser())
def _check_dir(root: Path) -> None:
    if root.exists() and not root.is_dir():
        raise StoreError(f"{root} is a file, not a store directory; pass the NAME.zarr folder")


def create_store(path: str | Path, *, exist_ok: bool = True) -> Store:
    """Create a store directory (or open it if it exists and ``exist_ok``)."""
    root = Path(path).expanduser().resolve()
    _check_dir(root)
    if layout.is_group(root):
        if not exist_ok:
            raise StoreError(f"{root} already exists")
        return open_store(root)
    if root.exists() and any(root.iterdir()):
        if (root / "zarr.json").exists():  # created meanwhile by another process
            return open_store(root)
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
        try:
            root.rmdir()  # the empty directory checked above
        except OSError:
            pass  # filled meanwhile by another process: the rename below fails and sorts it out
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
    _check_dir(root)
    if not layout.is_group(root):
        if create:
            return create_store(root)
        raise StoreError(f"no sofdata store at {root}; create one with `sofdata ingest ... --store {path}`")
    return Store(root, _check_meta(root, _read_attrs(root)))
