"""Flow segments in memory: loading at the working resolution, the split, and batching.

Segments start at every flow step of every episode (one sample per time
step, as QueST). A segment running past the episode's end is padded by
repeating the last flow field, and its ``valid`` mask marks the padding.
"""

from __future__ import annotations

import logging
import zlib
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from sofdata.errors import DamagedDataError, ProductError
from sofdata.sources.base import portable_id
from sofdata.store import Episode, Store
from sofdata.store.frames import take_padded

log = logging.getLogger(__name__)


def split_episodes(episodes: list[Episode], val_fraction: float = 0.1, seed: int = 0) -> tuple[list[str], list[str]]:
    """Seeded episode-level split, per task, keeping at least one episode in each side.

    Each episode gets a key from (seed, portable episode id) alone (the id without the hash of its
    source file's absolute path, ``sources.base.portable_id``: the same files under another folder split
    the same way, and both lists come in portable-id order), and a task's lowest-key episodes are held out.
    So the splits of two models with the same seed are nested: the episodes held out from the skill policy
    (all episodes, 10%) that are labeled are a prefix of those held out from Flow2Action and BC (labeled
    episodes, 20%), or the other way round, and the offline decomposition can score episodes held out from
    every model. Adding episodes never moves an existing one from validation to training unless the task's
    validation count changes.

    A task with a single episode goes to training only; if no episode ends in
    validation at all, one training episode is moved there (when there are two or more).
    """
    by_task: dict[str, list[str]] = defaultdict(list)
    portable: dict[str, str] = {}
    for ep in episodes:
        by_task[ep.task or ep.language].append(ep.id)
        portable[ep.id] = portable_id(ep.id, ep.meta.get("source"))

    def order_key(i: str) -> tuple[str, str]:
        return portable[i], i

    train, val = [], []
    for task in sorted(by_task):
        order = sorted(by_task[task], key=lambda i: (zlib.crc32(f"{seed}\0{portable[i]}".encode()), *order_key(i)))
        n_val = max(1, int(round(val_fraction * len(order)))) if len(order) >= 2 else 0
        val += order[:n_val]
        train += order[n_val:]
    if not val and len(train) >= 2:
        val.append(train.pop())
    if not train and val:
        train.append(val.pop())
    return sorted(train, key=order_key), sorted(val, key=order_key)


def resize_flow(flow: np.ndarray, size: int) -> np.ndarray:
    """(T,h,w,2) pixels -> (T,size,size,2) in pixels of the new size (displacements rescaled)."""
    t, h, w, _ = flow.shape
    if (h, w) == (size, size):
        return flow.astype(np.float32)
    out = np.empty((t, size, size, 2), np.float32)
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    for i in range(t):
        out[i] = cv2.resize(flow[i].astype(np.float32), (size, size), interpolation=interp)
    out[..., 0] *= size / w
    out[..., 1] *= size / h
    return out


@dataclass
class SegmentData:
    """Per-episode flow (T',R,R,2) px and start frames (T',S,S,3), plus the flat sample index."""

    episode_ids: list[str]
    tasks: list[str]
    languages: list[str]
    flows: list[np.ndarray]
    images: list[np.ndarray]
    samples: np.ndarray  # (N,2) int64: (episode position, start step)

    def __len__(self) -> int:
        return len(self.samples)

    def subset(self, ids: set[str]) -> "SegmentData":
        keep = [i for i, e in enumerate(self.episode_ids) if e in ids]
        remap = {old: new for new, old in enumerate(keep)}
        mask = np.isin(self.samples[:, 0], keep)
        samples = self.samples[mask].copy()
        samples[:, 0] = [remap[i] for i in samples[:, 0]]
        pick = lambda xs: [xs[i] for i in keep]  # noqa: E731
        return SegmentData(pick(self.episode_ids), pick(self.tasks), pick(self.languages), pick(self.flows),
                           pick(self.images), samples)

    def batch(self, rows: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> flow (B,H,2,R,R) float32 px, valid (B,H) bool, first frames (B,3,S,S) uint8."""
        flows, valid, images = [], [], []
        for ep, start in self.samples[rows]:
            segment, ok = take_padded(self.flows[ep], start, horizon)
            flows.append(segment)
            valid.append(ok)
            images.append(self.images[ep][start])
        flow = np.stack(flows).transpose(0, 1, 4, 2, 3)
        return np.ascontiguousarray(flow), np.stack(valid), np.stack(images).transpose(0, 3, 1, 2)


def load_segments(
    store: Store, flow_version: str, resolution: int, image_size: int, *, episodes: list[str] | None = None,
    on_episode: Callable[[str], None] | None = None,
) -> SegmentData:
    """Read a flow version (and the frame at each flow start) into memory at the working sizes."""
    eps = store.episodes(episodes)
    eps = [ep for ep in eps if ep.has_product("flow", flow_version)]
    if not eps:
        raise ProductError(f"no episode of {store.root} has flow version {flow_version!r}; run `sofdata flow` first")
    ids, tasks, langs, flows, images, samples = [], [], [], [], [], []
    for ep in eps:
        try:
            flow = resize_flow(ep.flow(flow_version), resolution)
            index = ep.flow_index(flow_version)
            frames = ep.frames(size=image_size)[index[:, 0]]
        except DamagedDataError as err:  # one line, and train on the others
            log.warning("%s: left out of training", err)
            continue
        pos = len(ids)
        ids.append(ep.id)
        tasks.append(ep.task or ep.language)
        langs.append(ep.language)
        flows.append(flow)
        images.append(frames)
        samples.append(np.stack([np.full(len(flow), pos), np.arange(len(flow))], 1))
        if on_episode:
            on_episode(ep.id)
    if not ids:
        raise ProductError(f"every episode with flow version {flow_version!r} in {store.root} is damaged; "
                           "run `sofdata verify --repair`")
    return SegmentData(ids, tasks, langs, flows, images, np.concatenate(samples).astype(np.int64))
