"""Training data streamed from the store: an index of samples, a bounded chunk cache, prefetching.

The in-memory loaders (``segments.load_segments``, ``policy.train.load_tokens`` /
``load_actions``) read every flow field and frame of the store before the first
step. The streaming ones here build the same sample index table from the
store's small arrays only (flow ``index``, skill ``codes``/``starts``, actions),
and give the batch functions lazy per-episode views in place of the arrays:

- ``LazyFlow``: an episode's flow at the working resolution, read from the store
  in chunks of ``FLOW_CHUNK_T`` steps (resized like ``resize_flow``, per field);
- ``LazyFrames``: an episode's frames at the working size, read one frame at a
  time (one JPEG decode for an image-coded store).

Both go through one ``ChunkCache``: an LRU bounded in bytes, shared by the train
and validation views. Indexing a view gives exactly the values the in-memory
arrays hold, so a seed draws the same rows (the loop's ``step_rng``) and the
same samples, and training ends with the same weights.

``Prefetcher`` predicts the rows of the next steps (the same ``step_rng`` the
loop uses, sharded like ``ddp.shard`` under torchrun, so each rank reads only its
own share of the index) and builds their batches in worker threads while the
current step trains; the step then takes its batch as built (each batch is built
once, by the same function on the same rows, so the values are the same).

``LoaderConfig`` (``SOFDATA_LOADER=stream|memory``, ``SOFDATA_CACHE_MB``,
``SOFDATA_LOADER_WORKERS``) picks the loader; streaming is the default.
"""

from __future__ import annotations

import logging
import os
import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable, Hashable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from sofdata.errors import ConfigError, ProductError
from sofdata.skills.segments import SegmentData, load_segments, resize_flow
from sofdata.store import Episode, Store
from sofdata.store.layout import FLOW_CHUNK_T
from sofdata.train.runs import step_rng

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoaderConfig:
    """How training stages read the store: ``stream`` (bounded cache) or ``memory`` (load everything)."""

    mode: str = "stream"
    cache_mb: float = 512.0
    workers: int = 2
    depth: int = 3  # steps prefetched ahead

    def __post_init__(self) -> None:
        if self.mode not in ("stream", "memory"):
            raise ConfigError(f"loader {self.mode!r}: expected stream or memory")
        if self.cache_mb <= 0 or self.workers < 0 or self.depth < 0:
            raise ConfigError("loader cache_mb must be > 0, workers and depth >= 0")

    @property
    def streaming(self) -> bool:
        return self.mode == "stream"

    @classmethod
    def from_env(cls) -> LoaderConfig:
        try:
            return cls(mode=os.environ.get("SOFDATA_LOADER", "stream"),
                       cache_mb=float(os.environ.get("SOFDATA_CACHE_MB", "512")),
                       workers=int(os.environ.get("SOFDATA_LOADER_WORKERS", "2")))
        except ValueError as err:
            raise ConfigError(f"SOFDATA_CACHE_MB / SOFDATA_LOADER_WORKERS: {err}") from err


def _nbytes(value: Any) -> int:
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, (tuple, list)):
        return sum(_nbytes(v) for v in value)
    return 64


class ChunkCache:
    """Thread-safe LRU of decoded chunks, bounded by ``budget_bytes`` (at least one entry is kept)."""

    def __init__(self, budget_bytes: int) -> None:
        self.budget = int(budget_bytes)
        self._items: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._lock = threading.Lock()
        self.bytes = self.peak_bytes = 0
        self.hits = self.misses = 0

    def get(self, key: Hashable, load: Callable[[], Any]) -> Any:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return item[0]
            self.misses += 1
        value = load()  # outside the lock: loads run in parallel
        size = _nbytes(value)
        with self._lock:
            if key not in self._items:
                self._items[key] = (value, size)
                self.bytes += size
                while self.bytes > self.budget and len(self._items) > 1:
                    _, (_, freed) = self._items.popitem(last=False)
                    self.bytes -= freed
                self.peak_bytes = max(self.peak_bytes, self.bytes)
        return value

    def __len__(self) -> int:
        return len(self._items)

    def stats(self) -> dict[str, float]:
        total = self.hits + self.misses
        return {"cache_mb": self.bytes / 2**20, "cache_peak_mb": self.peak_bytes / 2**20,
                "cache_budget_mb": self.budget / 2**20, "hit_rate": self.hits / total if total else 0.0}


class StoreReader:
    """Reads flow chunks and single frames of a store's episodes through one cache."""

    def __init__(self, store: Store, flow_version: str | None, cache: ChunkCache) -> None:
        self.store, self.flow_version, self.cache = store, flow_version, cache
        self.root = str(store.root)
        self._episodes: dict[str, Episode] = {}
        self._flow_arrays: dict[str, Any] = {}

    def episode(self, eid: str) -> Episode:
        ep = self._episodes.get(eid)
        if ep is None:
            ep = self._episodes[eid] = self.store.episode(eid)
        return ep

    def flow_array(self, eid: str):
        """The episode's flow array, opened once (opening it, metadata and lineage, cost as much as reading
        a chunk); the store is read-only while a training stage runs."""
        arr = self._flow_arrays.get(eid)
        if arr is None:
            arr = self._flow_arrays[eid] = self.episode(eid)._product_array("flow", self.flow_version, "flow")
        return arr

    def flow_chunk(self, eid: str, chunk: int, resolution: int) -> np.ndarray:
        def load() -> np.ndarray:
            lo = chunk * FLOW_CHUNK_T
            flow = resize_flow(self.flow_array(eid)[lo : lo + FLOW_CHUNK_T].astype(np.float32, copy=False), resolution)
            flow.setflags(write=False)
            return flow

        return self.cache.get(("flow", self.root, self.flow_version, eid, chunk, resolution), load)

    def frame(self, eid: str, t: int, size: int | tuple[int, int] | None) -> np.ndarray:
        """Frame ``t`` at ``size``, cached by storage chunk: one frame of an image-coded episode
        (one JPEG decode), a Blosc chunk of a raw one or of the episode's proxies at ``size``."""
        ep = self.episode(eid)
        per = ep.frame_chunk(size)
        chunk = t // per

        def load() -> np.ndarray:
            block = np.array(ep.frames(chunk * per, (chunk + 1) * per, size=size))
            block.setflags(write=False)  # shared by every batch that hits the cache
            return block

        # the chunking is in the key: proxies made since an entry was cached change it for the same frames
        return self.cache.get(("frames", self.root, eid, per, chunk, size), load)[t - chunk * per]


class LazyFlow:
    """(T',R,R,2) float32 flow of one episode at the working resolution, read on indexing."""

    def __init__(self, reader: StoreReader, eid: str, length: int, resolution: int) -> None:
        self.reader, self.eid, self.length, self.resolution = reader, eid, int(length), int(resolution)

    def __len__(self) -> int:
        return self.length

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (self.length, self.resolution, self.resolution, 2)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    ndim = 4
    dtype = np.dtype(np.float32)

    def __getitem__(self, idx: Any) -> np.ndarray:
        if isinstance(idx, slice):
            idx = np.arange(*idx.indices(self.length))
        scalar = np.ndim(idx) == 0
        flat = np.asarray(idx, dtype=np.int64).reshape(-1)
        flat = np.where(flat < 0, flat + self.length, flat)
        if flat.size and (flat.min() < 0 or flat.max() >= self.length):
            raise IndexError(f"flow index out of range for {self.eid} (length {self.length})")
        out = np.empty((len(flat), self.resolution, self.resolution, 2), np.float32)
        chunks = {c: self.reader.flow_chunk(self.eid, int(c), self.resolution) for c in np.unique(flat // FLOW_CHUNK_T)}
        for j, i in enumerate(flat):
            out[j] = chunks[i // FLOW_CHUNK_T][i % FLOW_CHUNK_T]
        if scalar:
            return out[0]
        return out.reshape(*np.shape(idx), self.resolution, self.resolution, 2)

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        """The whole episode (bypasses the cache: one pass over the episode, nothing kept)."""
        ep = self.reader.episode(self.eid)
        flow = resize_flow(ep.flow(self.reader.flow_version), self.resolution)
        return flow if dtype is None else flow.astype(dtype)

    def reshape(self, *shape: Any) -> np.ndarray:
        return np.asarray(self).reshape(*shape)


class LazyFrames:
    """Frames of one episode at the working size; ``index`` maps positions to frame numbers."""

    def __init__(self, reader: StoreReader, eid: str, size: int | None, index: np.ndarray | None = None,
                 length: int | None = None) -> None:
        self.reader, self.eid, self.size_hw = reader, eid, size
        self.index = None if index is None else np.asarray(index, dtype=np.int64)
        self.length = len(self.index) if self.index is not None else int(length or 0)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: Any) -> np.ndarray:
        if np.ndim(i) != 0:
            return np.stack([self[j] for j in np.asarray(i).reshape(-1)])
        i = int(i)
        if i < 0:
            i += self.length
        if not 0 <= i < self.length:
            raise IndexError(f"frame {i} out of range for {self.eid} (length {self.length})")
        t = int(self.index[i]) if self.index is not None else i
        return self.reader.frame(self.eid, t, self.size_hw)


_CACHES: weakref.WeakValueDictionary[tuple[str, int], ChunkCache] = weakref.WeakValueDictionary()


def shared_cache(store: Store, loader: LoaderConfig) -> ChunkCache:
    """One cache per store and budget while any reader uses it: a stage's train and
    validation data share the budget; it is freed with them."""
    budget = int(loader.cache_mb * 2**20)
    key = (str(store.root), budget)
    cache = _CACHES.get(key)
    if cache is None:
        cache = ChunkCache(budget)
        _CACHES[key] = cache
    return cache


def _reader(store: Store, flow_version: str | None, cache: ChunkCache | None, loader: LoaderConfig) -> StoreReader:
    return StoreReader(store, flow_version, cache if cache is not None else shared_cache(store, loader))


def flow_pairs(ep: Episode, flow_version: str) -> np.ndarray:
    """(T',2) the frame pair behind each flow step of ``ep``'s flow version, as ``ep.flow_index`` reads it
    from the product's index array, but made from its lineage where that says how the flow stage chose
    the pairs (``frame_pairs`` of the episode's frames, the stride and gap it records) and the episode
    is the one the flow was computed on: a loader's start then opens no array of any episode (with the
    episode index, the lineage is read from it: 1.1 of the 1.45 ms per episode of the start went to
    opening the index array)."""
    lineage = ep.product_lineage("flow", flow_version) or {}
    stride, gap = lineage.get("stride"), lineage.get("gap")
    if (type(stride) is int and type(gap) is int and stride >= 1 and gap >= 1 and lineage.get("kind") == "flow"
            and lineage.get("episode_committed_at") == ep.meta.get("committed_at") is not None):
        from sofdata.flow.stage import frame_pairs

        return frame_pairs(ep.num_frames, stride, gap)
    return ep.flow_index(flow_version)


def stream_segments(store: Store, flow_version: str, resolution: int, image_size: int, *,
                    episodes: list[str] | None = None, cache: ChunkCache | None = None,
                    loader: LoaderConfig | None = None) -> SegmentData:
    """``load_segments`` without loading: the same index table, lazy flows and start frames."""
    loader = loader or LoaderConfig.from_env()
    eps = [ep for ep in store.episodes(episodes) if ep.has_product("flow", flow_version)]
    if not eps:
        raise ProductError(f"no episode of {store.root} has flow version {flow_version!r}; run `sofdata flow` first")
    reader = _reader(store, flow_version, cache, loader)
    ids, tasks, langs, flows, images, samples = [], [], [], [], [], []
    for pos, ep in enumerate(eps):
        reader._episodes[ep.id] = ep
        index = flow_pairs(ep, flow_version)
        ids.append(ep.id)
        tasks.append(ep.task or ep.language)
        langs.append(ep.language)
        flows.append(LazyFlow(reader, ep.id, len(index), resolution))
        images.append(LazyFrames(reader, ep.id, image_size, index[:, 0]))
        samples.append(np.stack([np.full(len(index), pos), np.arange(len(index))], 1))
    data = SegmentData(ids, tasks, langs, flows, images, np.concatenate(samples).astype(np.int64))
    data.reader = reader  # type: ignore[attr-defined]
    return data


def training_segments(store: Store, flow_version: str, resolution: int, image_size: int,
                      loader: LoaderConfig | None = None) -> SegmentData:
    """The tokenizer's data: streamed (default) or loaded, by ``loader`` / the environment."""
    loader = loader or LoaderConfig.from_env()
    if loader.streaming:
        return stream_segments(store, flow_version, resolution, image_size, loader=loader)
    return load_segments(store, flow_version, resolution, image_size)


def _world() -> tuple[int, int]:
    """(rank, size) as ``ddp.setup`` will see them (torchrun's environment)."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if "RANK" not in os.environ or size < 2:
        return 0, 1
    return int(os.environ["RANK"]), size


class Prefetcher:
    """Builds the batches of the next ``depth`` steps while the current step trains.

    ``build(rows)`` makes a batch of ``rows`` on the CPU. Calling the prefetcher with a step's rows
    returns that batch: the one a worker built ahead, or ``build(rows)`` now if none was (the first
    step, rows off the schedule). The rows of step s are the loop's own (``step_rng(seed, s)``, this
    rank's shard), so prefetching never changes what is trained on: a wrong guess only costs time.
    """

    def __init__(self, build: Callable[[np.ndarray], Any], *, num_samples: int, batch: int, seed: int,
                 steps: int, workers: int = 2, depth: int = 3) -> None:
        self.build, self.n, self.batch, self.seed, self.steps = build, num_samples, batch, seed, steps
        self.depth = depth if workers > 0 else 0
        self.rank, self.size = _world()
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sofdata-prefetch") if workers else None
        self.futures: dict[int, Future] = {}
        self.next_step: int | None = None
        self.prefetched = self.built_here = 0
        if self.pool is not None:  # idle threads go when the training stage drops its batch function
            weakref.finalize(self, self.pool.shutdown, False, cancel_futures=True)

    def rows(self, step: int) -> np.ndarray:
        rows = step_rng(self.seed, step).integers(0, self.n, self.batch)
        return rows[self.rank :: self.size] if self.size > 1 else rows

    def _find(self, rows: np.ndarray) -> int | None:
        for s in range(self.steps):
            if np.array_equal(self.rows(s), rows):
                return s
        return None

    def observe(self, rows: np.ndarray) -> Future | None:
        """Called with each step's rows before its batch is needed: schedules the next steps' batches and
        returns the pending build of this step's (None if there is none)."""
        if self.pool is None or self.depth == 0:
            return None
        if self.next_step is not None and self.next_step < self.steps and np.array_equal(self.rows(self.next_step), rows):
            step = self.next_step
        else:
            found = self._find(rows)  # first call (or a resumed run): where in the schedule are we?
            if found is None:
                return None
            step = found
        pending = self.futures.pop(step, None)
        for s in [s for s in self.futures if s < step]:
            self.futures.pop(s).cancel()
        self.next_step = step + 1
        for s in range(step + 1, min(step + 1 + self.depth, self.steps)):
            if s not in self.futures:
                self.futures[s] = self.pool.submit(self.build, self.rows(s))
        return pending

    def __call__(self, rows: np.ndarray) -> Any:
        pending = self.observe(rows)
        if pending is not None and not pending.cancelled():
            self.prefetched += 1
            return pending.result()
        self.built_here += 1
        return self.build(rows)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


def is_streamed(data: Any) -> bool:
    """Does ``data`` (SegmentData, TokenData, ActionData) hold lazy views into the store?"""
    for name in ("flows", "images", "frames"):
        items = getattr(data, name, None)
        if items and isinstance(items[0], (LazyFlow, LazyFrames)):
            return True
    return False


def prefetching(build: Callable[[np.ndarray], Any], data: Any, *, num_samples: int, batch: int, seed: int,
                steps: int, loader: LoaderConfig | None = None) -> Callable[[np.ndarray], Any]:
    """The batch function ``build`` (rows -> a CPU batch) with prefetching in front when ``data`` is
    streamed; ``build`` itself for in-memory data (a batch costs about a millisecond there)."""
    loader = loader or LoaderConfig.from_env()
    if not is_streamed(data) or not loader.workers:
        return build
    fetch = Prefetcher(build, num_samples=num_samples, batch=batch, seed=seed, steps=steps,
                       workers=loader.workers, depth=loader.depth)
    data.prefetcher = fetch
    return fetch
