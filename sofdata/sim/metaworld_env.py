"""MetaWorld (v3, MuJoCo) behind one small wrapper: deterministic episodes and fast offscreen frames.

Rendering goes through one ``mujoco.Renderer`` per environment, closed
explicitly: several gymnasium viewers in one process silently render black or
stale frames. Fast settings (no multisampling, shadows or reflections) render
at ~60 fps at 128x128 on one CPU core.
"""

from __future__ import annotations

import logging
import os
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from sofdata.errors import ConfigError

log = logging.getLogger(__name__)

PAPER_TASKS = (
    "door-open", "door-close", "bin-picking", "box-close", "drawer-open",
    "faucet-close", "faucet-open", "handle-press", "assembly",
)
CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
MAX_STEPS = 500
TRAIN_SEED_BASE = 0
EVAL_SEED_BASE = 1_000_000  # reset seeds of evaluation rollouts never overlap training ones

INSTRUCTIONS = {
    "door-open": "open the door", "door-close": "close the door", "bin-picking": "pick the puck and place it in the bin",
    "box-close": "put the lid on the box", "drawer-open": "open the drawer", "drawer-close": "close the drawer",
    "faucet-close": "turn the faucet closed", "faucet-open": "turn the faucet open",
    "handle-press": "press the handle down", "assembly": "put the ring on the peg",
    "button-press": "press the button", "hammer": "hammer the nail", "basketball": "put the ball in the hoop",
    "reach": "reach the goal", "push": "push the puck to the goal", "pick-place": "pick the puck and place it at the goal",
    "window-open": "open the window", "window-close": "close the window", "peg-insert-side": "insert the peg",
}


_EGL_PROBE = (
    "import os; os.environ['MUJOCO_GL'] = 'egl'\n"
    "from mujoco.egl import GLContext\n"
    "c = GLContext(8, 8); c.make_current(); c.free()\n"
)


def gl_backend() -> str:
    """Pick MUJOCO_GL before mujoco is imported: the user's choice, else egl if it works, else osmesa.

    EGL is probed in a child process: mujoco reads MUJOCO_GL once, at import, so a failed EGL
    start cannot be undone inside this process. The choice is exported for worker processes.
    """
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    import subprocess
    import sys

    try:
        ok = subprocess.run([sys.executable, "-c", _EGL_PROBE], capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    os.environ["MUJOCO_GL"] = "egl" if ok else "osmesa"
    log.info("MuJoCo offscreen rendering: %s", os.environ["MUJOCO_GL"])
    return os.environ["MUJOCO_GL"]


def canonical_task(name: str) -> str:
    base = name[:-3] if name.endswith("-v3") else name
    return base


def instruction(task: str) -> str:
    return INSTRUCTIONS.get(task, task.replace("-", " "))


def camera_transform(camera: str) -> str:
    """The corner cameras render upside down: a 180-degree rotation makes them upright."""
    return "rot180" if camera.startswith("corner") else "none"


@dataclass
class EpisodeSim:
    actions: np.ndarray  # (T,4) float32
    states: np.ndarray  # (T+1,39) float32
    success: bool
    goal_index: int
    reset_seed: int


class MetaWorldTask:
    """One MetaWorld task: goals from MT1, the scripted expert, and an offscreen renderer."""

    def __init__(self, task: str, seed: int = 0, camera: str = "corner", size: int = 128,
                 split: str = "train") -> None:
        gl_backend()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import metaworld
            from metaworld.policies import ENV_POLICY_MAP
        self.task = canonical_task(task)
        env_name = f"{self.task}-v3"
        if env_name not in ENV_POLICY_MAP:
            known = sorted(n[:-3] for n in ENV_POLICY_MAP)
            raise ConfigError(f"unknown MetaWorld task {task!r}; known: {', '.join(known)}")
        if camera not in CAMERAS:
            raise ConfigError(f"unknown camera {camera!r}; expected one of {', '.join(CAMERAS)}")
        self.camera, self.size, self.seed, self.split = camera, size, seed, split
        # MT1 ships no test goals: evaluation draws its 50 goals from a disjoint MT1 seed.
        mt = metaworld.MT1(env_name, seed=seed if split == "train" else EVAL_SEED_BASE + seed)
        self.goals = mt.train_tasks
        self.env = mt.train_classes[env_name]()
        self.expert = ENV_POLICY_MAP[env_name]()
        self.dt = float(getattr(self.env, "dt", 0.0125))
        self._renderer = None

    # simulation -------------------------------------------------------
    def reset(self, goal_index: int, reset_seed: int) -> np.ndarray:
        self.env.set_task(self.goals[goal_index % len(self.goals)])
        obs, _ = self.env.reset(seed=reset_seed)
        return np.asarray(obs, dtype=np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        obs, _, _, _, info = self.env.step(np.clip(np.asarray(action, dtype=np.float64), -1, 1))
        return np.asarray(obs, dtype=np.float32), bool(info.get("success", 0.0))

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.asarray(self.expert.get_action(obs), dtype=np.float32)

    def simulate_expert(self, goal_index: int, reset_seed: int, max_steps: int = MAX_STEPS,
                        action_noise: float = 0.0) -> EpisodeSim:
        """State-only rollout of the scripted expert, stopping at the first success.

        ``action_noise`` > 0: Gaussian noise of that std (seeded by ``reset_seed``) is added to every
        expert action before it is applied (DART-style), so the episode drifts off the expert's path and
        shows the expert's corrections; the recorded actions are the ones applied."""
        obs = self.reset(goal_index, reset_seed)
        actions, states, success = [], [obs], False
        rng = np.random.default_rng(reset_seed) if action_noise > 0 else None
        for _ in range(max_steps):
            # The env clips to [-1, 1] anyway; record what is actually applied.
            action = self.expert_action(obs)
            if rng is not None:
                action = action + rng.normal(0.0, action_noise, action.shape).astype(np.float32)
            action = np.clip(action, -1.0, 1.0)
            obs, success = self.step(action)
            actions.append(action)
            states.append(obs)
            if success:
                break
        return EpisodeSim(np.stack(actions), np.stack(states), success, goal_index, reset_seed)

    def copy_state_to(self, other: "MetaWorldTask") -> None:
        """Put ``other`` (the same task, reset to the same goal and seed) in this simulator's exact
        state: joint positions and velocities, the mocap target that drives the arm, the previous
        observation folded into the next one. Its step counter restarts (its own episode)."""
        import mujoco

        src, dst = self.env, other.env
        dst.data.qpos[:] = src.data.qpos
        dst.data.qvel[:] = src.data.qvel
        dst.data.mocap_pos[:] = src.data.mocap_pos
        dst.data.mocap_quat[:] = src.data.mocap_quat
        mujoco.mj_forward(dst.model, dst.data)
        dst._prev_obs = np.copy(src._prev_obs)
        dst.curr_path_length = 0

    def expert_future(self, obs: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The scripted expert from the current state (``obs``) for ``steps`` steps, rendered:
        frames (steps+1,H,W,3) from the current one on, and the (steps,4) actions applied."""
        frames, actions = [self.render()], []
        for _ in range(steps):
            action = np.clip(self.expert_action(obs), -1.0, 1.0)
            obs, _ = self.step(action)
            actions.append(action)
            frames.append(self.render())
        return np.stack(frames), np.stack(actions).astype(np.float32)

    # rendering --------------------------------------------------------
    def _get_renderer(self):
        import mujoco

        if self._renderer is None:
            model = self.env.model
            model.vis.quality.offsamples = 0
            self._renderer = mujoco.Renderer(model, self.size, self.size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return self._renderer

    def render(self) -> np.ndarray:
        """(size,size,3) uint8 RGB, upright."""
        r = self._get_renderer()
        r.update_scene(self.env.data, camera=self.camera)
        img = r.render()
        if camera_transform(self.camera) == "rot180":
            img = img[::-1, ::-1]
        return np.ascontiguousarray(img)

    def replay(self, sim: EpisodeSim, chunk: int = 32):
        """Re-run a simulated episode with rendering; yields (frames, step indices) chunks.

        Replay is deterministic; a diverging state is an error, never silently kept.
        """
        obs = self.reset(sim.goal_index, sim.reset_seed)
        frames, idx = [self.render()], [0]
        for t, action in enumerate(sim.actions, 1):
            obs, _ = self.step(action)
            frames.append(self.render())
            idx.append(t)
            if len(frames) == chunk:
                yield np.stack(frames), np.array(idx)
                frames, idx = [], []
        if not np.allclose(obs, sim.states[-1], atol=1e-5):
            raise ConfigError(f"{self.task}: replay of goal {sim.goal_index} diverged from its simulation")
        if frames:
            yield np.stack(frames), np.array(idx)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()

    def __enter__(self) -> "MetaWorldTask":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
