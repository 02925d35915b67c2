"""A store whose flow segments follow a few known motion patterns (written directly as a flow version)."""

from __future__ import annotations

import numpy as np

import sofdata

PATTERNS = {"right": (1.0, 0.0), "left": (-1.0, 0.0), "down": (0.0, 1.0), "up": (0.0, -1.0)}


def pattern_store(root, episodes_per_pattern: int = 3, t: int = 40, size: int = 16, seed: int = 0):
    """Each episode: random frames and a flow field moving in one direction, speed varying over time."""
    rng = np.random.default_rng(seed)
    store = sofdata.create_store(root)
    store.register_product("flow", "synthetic", {"estimator": {"name": "synthetic"}, "config_hash": "x"})
    for name, (dx, dy) in PATTERNS.items():
        for k in range(episodes_per_pattern):
            eid = f"{name}-{k}"
            frames = rng.integers(0, 255, (t, size, size, 3), dtype=np.uint8)
            with store.episode_writer(eid, {"language": f"move {name}", "task": name, "source": "synthetic"}) as w:
                w.append_frames(frames, np.arange(t) / 10.0)
                w.commit()
            flow = np.zeros((t - 1, size, size, 2), np.float32)
            yy, xx = np.mgrid[0:size, 0:size]
            for i in range(t - 1):
                cy, cx = (size // 2 + 3 * np.sin(i / 5 + k)), (size // 2 + 3 * np.cos(i / 7 + k))
                blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 8.0)
                speed = 1.0 + 0.5 * np.sin(i / 4 + k)
                flow[i, ..., 0] = dx * speed * (0.5 + blob)
                flow[i, ..., 1] = dy * speed * (0.5 + blob)
            with store.product_writer(eid, "flow", "synthetic") as pw:
                pw.append("flow", flow.astype(np.float16))
                pw.write("index", np.stack([np.arange(t - 1), np.arange(1, t)], 1).astype(np.int32))
                pw.commit({"kind": "flow", "version": "synthetic"})
    return store
