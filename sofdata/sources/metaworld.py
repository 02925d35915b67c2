"""MetaWorld scripted demonstrations as a built-in source (the paper's multi-task setting).

Per task: the scripted expert is simulated state-only over goals from MT1
until ``episodes`` successes are found; only those are rendered (replay is
deterministic). ``labeled`` episodes per task keep their actions as training
labels (the paper's D_act); the others are action-free videos whose actions
are stored apart as ``heldout_actions``, for evaluation only.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sofdata.errors import ConfigError
from sofdata.sources.base import EpisodeRecord, Unit, register
from sofdata.store.lineage import config_hash

MAX_ATTEMPT_FACTOR = 3


class MetaWorldSource:
    name = "metaworld"

    def __init__(self, tasks: list[str] | None = None, episodes: int = 10, camera: str = "corner",
                 size: int = 128, seed: int = 0, labeled: int = 0, keep_failures: bool = False,
                 action_noise: float = 0.0) -> None:
        from sofdata.sim.metaworld_env import CAMERAS, PAPER_TASKS, canonical_task

        if episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {episodes}")
        if not 0 <= labeled <= episodes:
            raise ConfigError(f"--labeled must be in 0..{episodes} (the episodes per task), got {labeled}")
        if camera not in CAMERAS:
            raise ConfigError(f"unknown camera {camera!r}; expected one of {', '.join(CAMERAS)}")
        if not 16 <= size <= 1024:
            raise ConfigError(f"--size must be in 16..1024, got {size}")
        self.tasks = [canonical_task(t) for t in (tasks or PAPER_TASKS)]
        self.episodes, self.camera, self.size = episodes, camera, size
        if not 0.0 <= action_noise <= 2.0:
            raise ConfigError(f"--action-noise must be in 0..2 (std of the noise on actions in [-1, 1]), got {action_noise}")
        self.seed, self.labeled, self.keep_failures = seed, labeled, keep_failures
        self.action_noise = float(action_noise)

    def _episode_config(self, task: str) -> dict:
        import importlib.metadata as md

        cfg = {"task": task, "seed": self.seed, "camera": self.camera, "size": self.size,
               "metaworld": md.version("metaworld"), "keep_failures": self.keep_failures}
        if self.action_noise:  # only when set: stores ingested without it keep their fingerprints
            cfg["action_noise"] = self.action_noise
        return cfg

    def units(self, paths: list[Path]) -> list[Unit]:
        noise = f"&action_noise={self.action_noise:g}" if self.action_noise else ""
        tag = f"-n{self.action_noise:g}" if self.action_noise else ""
        return [Unit(source=self.name, path=f"metaworld://{t}?seed={self.seed}&camera={self.camera}&size={self.size}{noise}",
                     name=f"mw-{t}-s{self.seed}{tag}") for t in self.tasks]

    def _task_of(self, unit: Unit) -> str:
        return unit.path.split("://", 1)[1].split("?", 1)[0]

    def fingerprint(self, unit: Unit) -> str:
        cfg = self._episode_config(self._task_of(unit))
        return config_hash({**cfg, "episodes": self.episodes, "labeled": self.labeled})

    def episode_fingerprint(self, task: str, labeled: bool) -> str:
        return config_hash({**self._episode_config(task), "labeled": labeled})

    def read(self, unit: Unit) -> Iterator[EpisodeRecord]:
        from sofdata.sim.metaworld_env import (
            TRAIN_SEED_BASE,
            MetaWorldTask,
            camera_transform,
            instruction,
        )

        task = self._task_of(unit)
        env = MetaWorldTask(task, seed=self.seed, camera=self.camera, size=self.size)
        try:
            kept = 0
            for attempt in range(self.episodes * MAX_ATTEMPT_FACTOR):
                if kept == self.episodes:
                    break
                sim = env.simulate_expert(attempt, TRAIN_SEED_BASE + self.seed * 100_000 + attempt,
                                          action_noise=self.action_noise)
                if not sim.success and not self.keep_failures:
                    continue
                labeled = kept < self.labeled
                kept += 1
                fps = 1.0 / env.dt

                def chunks(sim=sim) -> Iterator[tuple[np.ndarray, np.ndarray]]:
                    for frames, idx in env.replay(sim):
                        yield frames, idx * env.dt

                yield EpisodeRecord(
                    key=f"{attempt:03d}",
                    chunks=chunks(),
                    language=instruction(task),
                    fps=fps,
                    camera=self.camera,
                    task=task,
                    transform=camera_transform(self.camera),
                    actions=sim.actions,
                    actions_heldout=not labeled,
                    states={"obs": sim.states},
                    fingerprint=self.episode_fingerprint(task, labeled),
                    extra={"env": "metaworld", "renderer": os.environ.get("MUJOCO_GL", ""), "seed": self.seed, "goal_index": sim.goal_index,
                           "reset_seed": sim.reset_seed, "success": sim.success, "labeled": labeled,
                           **({"action_noise": self.action_noise} if self.action_noise else {})},
                )
            if kept < self.episodes:
                raise ConfigError(
                    f"{task}: only {kept} successful expert episodes in {self.episodes * MAX_ATTEMPT_FACTOR} attempts"
                )
        finally:
            env.close()


register("metaworld")(MetaWorldSource)
