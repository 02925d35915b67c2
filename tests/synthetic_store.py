"""A small store of smooth moving frames, written directly (no source file needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import sofdata


def frames_store(root: Path, episodes: int = 2, t: int = 8, size: int = 24) -> Path:
    """``episodes`` episodes ep0.. of ``t`` smooth frames (size x size) that move a little each step."""
    store = sofdata.create_store(root)
    yy, xx = np.mgrid[0:size, 0:size]
    for e in range(episodes):
        frames = np.empty((t, size, size, 3), np.uint8)
        for i in range(t):
            frames[i, ..., 0] = (127 + 100 * np.sin((xx + i + e) / 4)).astype(np.uint8)
            frames[i, ..., 1] = (127 + 100 * np.cos((yy + i) / 5)).astype(np.uint8)
            frames[i, ..., 2] = ((xx + yy) * 4 % 256).astype(np.uint8)
        with store.episode_writer(f"ep{e}", {"language": "move", "task": "move", "source": "synthetic"}) as w:
            w.append_frames(frames, np.arange(t) / 10)
            w.commit()
    return Path(root)
