"""Real input files written with the formats' own writers (h5py, PyAV)."""

from __future__ import annotations

import json
from pathlib import Path

import av
import h5py
import numpy as np


def gradient_frames(t: int, h: int = 32, w: int = 40, seed: int = 0) -> np.ndarray:
    """Smooth, moving, top-bottom asymmetric frames: (t,h,w,3) uint8. Row 0 is dark red-ish."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    frames = np.empty((t, h, w, 3), np.uint8)
    phase = rng.uniform(0, 2 * np.pi)
    for i in range(t):
        frames[i, ..., 0] = (yy * 255 // max(h - 1, 1)).astype(np.uint8)
        frames[i, ..., 1] = (127 + 100 * np.sin((xx + 2 * i) / 6 + phase)).astype(np.uint8)
        frames[i, ..., 2] = ((xx * 3 + i * 5) % 256).astype(np.uint8)
    return frames


def write_libero(
    path: Path, demos: dict[int, int], *, h: int = 32, w: int = 40, language: str | None = "open the drawer",
    convention: str | None = "opengl", camera: str = "agentview_rgb", num_samples_as_str: bool = False,
    bad_actions_demo: int | None = None, missing_camera_demo: int | None = None,
) -> dict[int, np.ndarray]:
    """A LIBERO-layout HDF5 file; returns the UPRIGHT frames per demo index."""
    upright = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if language is not None:
            data.attrs["problem_info"] = json.dumps({"language_instruction": language, "domain_name": "x"})
        if convention is not None:
            data.attrs["macros_image_convention"] = convention
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        data.attrs["num_demos"] = len(demos)
        for i, t in demos.items():
            g = data.create_group(f"demo_{i}")
            frames = gradient_frames(t, h, w, seed=i)
            upright[i] = frames
            stored = frames[:, ::-1] if convention in ("opengl", None) else frames
            if i != missing_camera_demo:
                g.create_dataset(f"obs/{camera}", data=stored)
            g.create_dataset("obs/eye_in_hand_rgb", data=stored)
            g.create_dataset("obs/joint_states", data=np.random.default_rng(i).normal(size=(t, 7)))
            g.create_dataset("obs/gripper_states", data=np.zeros((t, 2)))
            n_act = t - 1 if i == bad_actions_demo else t
            g.create_dataset("actions", data=np.linspace(-1, 1, n_act * 7).reshape(n_act, 7) + i)
            g.create_dataset("states", data=np.zeros((t, 11)))
            g.create_dataset("dones", data=np.eye(1, t, t - 1, dtype=np.uint8)[0])
            g.attrs["num_samples"] = str(t) if num_samples_as_str else t
            g.attrs["model_file"] = "<mujoco/>"
    return upright


def write_video(path: Path, frames: np.ndarray, fps: int = 10, codec: str = "ffv1") -> None:
    """Write frames with PyAV (ffv1 in .mkv/.avi is lossless: bit-exact round trips)."""
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height = frames.shape[2], frames.shape[1]
        s.pix_fmt = "bgr0" if codec == "ffv1" else "yuv420p"
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
