"""The policy stages' data streamed from the store (``policy.train``'s in-memory loaders, lazily).

Skill tokens and actions are small and stay in memory; frames and flow are read on demand through the
shared byte-bounded cache of ``skills.sampler`` (see there), so nothing loads the whole store.
"""

from __future__ import annotations

import numpy as np

from sofdata.skills.sampler import ChunkCache, LazyFlow, LazyFrames, LoaderConfig, _reader
from sofdata.store import Episode


def stream_tokens(eps: list[Episode], version: str, flow: str, image_size: int, tasks: list[str],
                  cache: ChunkCache | None = None, loader: LoaderConfig | None = None):
    """``policy.train.load_tokens`` without loading frames (codes are small and stay in memory)."""
    from sofdata.policy.train import (
        TokenData,  # the data classes live beside the loaders they mirror
    )

    loader = loader or LoaderConfig.from_env()
    if not eps:
        return TokenData(tasks, [], [], [], np.zeros((0, 2), np.int64))
    reader = _reader(eps[0].store, flow, cache, loader)
    images, codes, tids, samples = [], [], [], []
    for pos, ep in enumerate(eps):
        reader._episodes[ep.id] = ep
        c, starts = ep.skills(version)
        images.append(LazyFrames(reader, ep.id, image_size, starts if flow is None else ep.flow_index(flow)[starts, 0]))
        codes.append(c)
        tids.append(tasks.index(ep.task or ep.language))
        samples.append(np.stack([np.full(len(c), pos), np.arange(len(c))], 1))
    data = TokenData(tasks, images, codes, tids, np.concatenate(samples))
    data.reader = reader  # type: ignore[attr-defined]
    return data


def stream_actions(eps: list[Episode], flow: str | None, resolution: int, image_size: int, tasks: list[str],
                   cache: ChunkCache | None = None, loader: LoaderConfig | None = None,
                   actions: dict[str, np.ndarray] | None = None):
    """``policy.train.load_actions`` without loading flow or frames (actions stay in memory; ``actions``: per
    episode id, instead of the store's)."""
    from sofdata.policy.train import ActionData, action_data

    loader = loader or LoaderConfig.from_env()
    if not eps:
        return ActionData([], [], [], [], [], np.zeros((0, 2), np.int64))
    reader = _reader(eps[0].store, flow, cache, loader)
    reader._episodes.update({ep.id: ep for ep in eps})
    data = action_data(eps, flow, tasks, flow_of=lambda ep, n: LazyFlow(reader, ep.id, n, resolution),
                       frames_of=lambda ep: LazyFrames(reader, ep.id, image_size, length=ep.num_frames),
                       actions=actions)
    data.reader = reader  # type: ignore[attr-defined]
    return data
