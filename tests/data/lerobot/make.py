"""Writes the LeRobot datasets in this folder with LeRobot's own writer (run once, with lerobot 0.6.1 on Python 3.12:
``/work/lerobot-venv/bin/python tests/data/lerobot/make.py``).

Three v3.0 datasets made with ``LeRobotDataset.create()`` + ``add_frame`` + ``save_episode`` + ``finalize``:

- ``v30_state_action``: one camera ``observation.images.front``, ``observation.state`` (3), ``action`` (2), two
  episodes (7 and 5 frames) with different tasks;
- ``v30_two_cameras``: cameras ``observation.images.left`` and ``observation.images.right``, ``action`` (2),
  ``observation.field`` (4, 4, 2) float32 (an ``Array3D``), two episodes of 6 frames;
- ``v30_video_only``: one camera and nothing else but the task, one episode of 6 frames.

Frame t of episode e is ``pattern(e, t)`` below; actions and states are the numbers below: the tests rebuild both
(tests/sources/test_lerobot_written.py) and compare.
"""

import shutil
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
H, W, FPS = 48, 64, 10


def pattern(e: int, t: int, cam: int = 0) -> np.ndarray:
    """A smooth gradient that moves with t: survives the video codec within a few grey levels."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    img = np.stack([(xx * 3 + t * 9 + e * 40 + cam * 70) % 256, (yy * 4 + t * 5) % 256,
                    np.full_like(xx, 60 + 30 * e + 50 * cam)], -1)
    return img.astype(np.uint8)


def action(e: int, t: int) -> np.ndarray:
    return np.array([e + t / 8, -t / 3], np.float32)


def state(e: int, t: int) -> np.ndarray:
    return np.array([t, e, t * 0.25], np.float32)


def field(e: int, t: int) -> np.ndarray:
    return (np.arange(32, dtype=np.float32).reshape(4, 4, 2) + t + 10 * e) / 7


def cam(name: str) -> dict:
    return {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]}


def build(name: str, features: dict, episodes: list[tuple[int, str]], cameras: list[str], extra) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = HERE / name
    shutil.rmtree(root, ignore_errors=True)
    ds = LeRobotDataset.create(f"sofdata/{name}", FPS, features, root=root, robot_type="synthetic_arm")
    for e, (n, task) in enumerate(episodes):
        for t in range(n):
            frame = {"task": task, **{c: pattern(e, t, i) for i, c in enumerate(cameras)}, **extra(e, t)}
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


def main() -> None:
    import lerobot

    build("v30_state_action",
          {"observation.images.front": cam("front"),
           "observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]},
           "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]}},
          [(7, "pick the cube"), (5, "push the cube")], ["observation.images.front"],
          lambda e, t: {"observation.state": state(e, t), "action": action(e, t)})
    build("v30_two_cameras",
          {"observation.images.left": cam("left"), "observation.images.right": cam("right"),
           "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
           "observation.field": {"dtype": "float32", "shape": (4, 4, 2), "names": None}},
          [(6, "open the door"), (6, "close the door")], ["observation.images.left", "observation.images.right"],
          lambda e, t: {"action": action(e, t), "observation.field": field(e, t)})
    build("v30_video_only", {"observation.images.front": cam("front")}, [(6, "")], ["observation.images.front"],
          lambda e, t: {})
    print("lerobot", lerobot.__version__, file=sys.stderr)


if __name__ == "__main__":
    main()
