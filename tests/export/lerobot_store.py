"""A small store for export and viewer tests: two sources at 10 and 20 fps, one episode without actions,
a flow version and a skill version written with the store's own writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fixtures import gradient_frames

import sofdata

# id -> (source, fps, frames, has actions, language)
EPISODES = {
    "a-0": ("alpha", 10, 12, True, "pick the cube"),
    "a-1": ("alpha", 10, 9, True, "push the cube"),
    "b-0": ("beta", 20, 20, True, "pick the cube"),
    "c-0": ("alpha", 10, 8, False, ""),
}
FLOW, SKILLS = "synthetic", "toks"


def flow_field(t: int, h: int = 8, w: int = 8, seed: int = 0) -> np.ndarray:
    """(t,h,w,2): a rotating field, different per step."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.empty((t, h, w, 2), np.float32)
    for i in range(t):
        ang = 0.4 * i + seed
        out[i, ..., 0] = np.cos(ang) * (1 + xx / w)
        out[i, ..., 1] = np.sin(ang) * (1 + yy / h)
    return out


def add_episode(store, eid: str, source: str, fps: int, t: int, actions: bool, language: str, seed: int) -> None:
    with store.episode_writer(eid, {"source": source, "language": language, "task": language, "fps": fps,
                                    "camera": "cam0"}) as w:
        w.append_frames(gradient_frames(t, 32, 40, seed=seed), np.arange(t) / fps)
        if actions:
            w.set_actions(np.arange(t * 3, dtype=np.float32).reshape(t, 3) + 100 * seed)
        w.set_state("observation.state", np.stack([np.arange(t), np.full(t, seed)], 1).astype(np.float32))
        w.commit()


def add_products(store, eid: str, seed: int) -> None:
    t = store.episode(eid).num_frames
    with store.product_writer(eid, "flow", FLOW) as pw:
        pw.append("flow", flow_field(t - 1, seed=seed).astype(np.float16))
        pw.write("index", np.stack([np.arange(t - 1), np.arange(1, t)], 1).astype(np.int32))
        pw.commit({"kind": "flow", "committed_at": 0})
    starts = np.arange(0, t - 1, 2, dtype=np.int32)
    with store.product_writer(eid, "skills", SKILLS) as pw:
        pw.write("codes", (np.stack([starts, starts + 1], 1) % 16).astype(np.int16))
        pw.write("starts", starts)
        pw.commit({"kind": "skills"})


def build_store(path: Path, episodes: dict = EPISODES):
    store = sofdata.create_store(path)
    store.register_product("flow", FLOW, {"estimator": {"name": "synthetic", "version": "1", "params": {}}})
    store.register_product("skills", SKILLS, {"flow": FLOW, "num_tokens": 2, "vocab_size": 16, "horizon": 4})
    for seed, (eid, (source, fps, t, actions, language)) in enumerate(episodes.items()):
        add_episode(store, eid, source, fps, t, actions, language, seed)
        add_products(store, eid, seed)
    return sofdata.open_store(path)
