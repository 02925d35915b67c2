"""Scripted robosuite demonstrations on several arms as a built-in source (the cross-embodiment setting).

One unit per (robot, task). Per unit, the scripted plan (``sofdata.sim.robosuite_scripted``, the same
plan for every arm) is simulated state-only from seeds ``seed * 100000 + attempt`` until ``episodes``
successes are found; only those are rendered, from the recorded simulator states (exact, no replay
drift), through the third-person camera. An episode is therefore fixed by (robot, task, seed, its
attempt index), and a rerun with more ``episodes`` keeps the first ones and adds the next.
``labeled`` episodes per (robot, task) keep their actions as training labels (the paper's D_act); the
others are action-free videos whose actions are kept apart (``heldout_actions``).

Each episode records the arm that made it in ``extra.embodiment`` (robot, gripper, controller, action
space and dimension, action scale, control frequency), so stores mixing arms say which is which.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sofdata.errors import ConfigError
from sofdata.sources.base import EpisodeRecord, Unit, register
from sofdata.store.lineage import config_hash

log = logging.getLogger(__name__)

MAX_ATTEMPT_FACTOR = 3
GENERATOR_VERSION = 1


class RobosuiteSimSource:
    name = "robosuite-sim"

    def __init__(self, robots: list[str] | str | None = None, tasks: list[str] | None = None, episodes: int = 10,
                 labeled: int = 0, size: int = 64, seed: int = 0, camera: str = "agentview") -> None:
        from sofdata.sim.robosuite_env import CAMERAS, check_robot, check_task
        from sofdata.sim.robosuite_scripted import DEFAULT_TASKS, scripted_tasks

        if isinstance(robots, str):
            robots = [r for r in robots.split(",") if r]
        self.robots = [check_robot(r) for r in (robots or ["Panda"])]
        self.tasks = [check_task(t) for t in (tasks or DEFAULT_TASKS)]
        missing = [t for t in self.tasks if t not in scripted_tasks()]
        if missing:
            raise ConfigError(f"no scripted plan for robosuite task {', '.join(missing)}; "
                              f"scripted: {', '.join(scripted_tasks())}")
        if episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {episodes}")
        if not 0 <= labeled <= episodes:
            raise ConfigError(f"--labeled must be in 0..{episodes} (the episodes per robot and task), got {labeled}")
        if not 16 <= size <= 1024:
            raise ConfigError(f"--size must be in 16..1024, got {size}")
        if camera not in CAMERAS:
            raise ConfigError(f"unknown robosuite camera {camera!r}; expected one of {', '.join(CAMERAS)}")
        self.episodes, self.labeled, self.size, self.seed, self.camera = episodes, labeled, size, seed, camera

    def _config(self, robot: str, task: str) -> dict:
        import importlib.metadata as md

        return {"robot": robot, "task": task, "seed": self.seed, "size": self.size, "camera": self.camera,
                "robosuite": md.version("robosuite"), "mujoco": md.version("mujoco"), "generator": GENERATOR_VERSION}

    def units(self, paths: list[Path]) -> list[Unit]:
        out = []
        for robot in self.robots:
            for task in self.tasks:
                out.append(Unit(source=self.name,
                                path=f"robosuite://{task}?robot={robot}&seed={self.seed}&camera={self.camera}"
                                     f"&size={self.size}",
                                name=f"rs-{robot.lower()}-{task.lower()}-s{self.seed}"))
        return out

    @staticmethod
    def _parse(unit: Unit) -> tuple[str, str]:
        task, query = unit.path.split("://", 1)[1].split("?", 1)
        params = dict(p.split("=", 1) for p in query.split("&"))
        return params["robot"], task

    def fingerprint(self, unit: Unit) -> str:
        robot, task = self._parse(unit)
        return config_hash({**self._config(robot, task), "episodes": self.episodes, "labeled": self.labeled})

    def episode_fingerprint(self, robot: str, task: str, labeled: bool) -> str:
        return config_hash({**self._config(robot, task), "labeled": labeled})

    def read(self, unit: Unit) -> Iterator[EpisodeRecord]:
        from sofdata.sim.robosuite_env import TRAIN_SEED_BASE, RobosuiteTask
        from sofdata.sim.robosuite_scripted import simulate_scripted

        robot, task = self._parse(unit)
        env = RobosuiteTask(task, robot, size=self.size, camera=self.camera)
        try:
            kept, tried, t_sim, steps = 0, 0, 0.0, 0
            for attempt in range(self.episodes * MAX_ATTEMPT_FACTOR):
                if kept == self.episodes:
                    break
                reset_seed = TRAIN_SEED_BASE + self.seed * 100_000 + attempt
                t0 = time.perf_counter()
                sim = simulate_scripted(env, reset_seed)
                t_sim += time.perf_counter() - t0
                tried += 1
                steps += len(sim.actions)
                if not sim.success:
                    log.info("%s %s: seed %d failed (phase %s)", robot, task, reset_seed, sim.phase)
                    continue
                labeled = kept < self.labeled
                kept += 1

                def chunks(sim=sim) -> Iterator[tuple[np.ndarray, np.ndarray]]:
                    for s in range(0, len(sim.states), 32):
                        block = []
                        for state in sim.states[s : s + 32]:
                            env.set_state(state)
                            block.append(env.render())
                        yield np.stack(block), np.arange(s, s + len(block)) * env.dt

                yield EpisodeRecord(
                    key=f"{attempt:03d}",
                    chunks=chunks(),
                    language=env.language,
                    fps=1.0 / env.dt,
                    camera=self.camera,
                    task=task,
                    actions=sim.actions,
                    actions_heldout=not labeled,
                    states={k: v.astype(np.float32) for k, v in sim.proprio.items()},
                    fingerprint=self.episode_fingerprint(robot, task, labeled),
                    extra={"env": "robosuite", "robot": robot, "embodiment": env.embodiment,
                           "robosuite_task": task, "seed": self.seed, "reset_seed": reset_seed,
                           "success": True, "labeled": labeled, "steps": len(sim.actions)},
                )
            log.info("%s %s: %d/%d scripted successes, state-only %.1f ms/step", robot, task, kept, tried,
                     1000 * t_sim / max(1, steps))
            if kept < self.episodes:
                raise ConfigError(f"{robot} {task}: only {kept} successful scripted episodes in {tried} attempts")
        finally:
            env.close()


register("robosuite-sim")(RobosuiteSimSource)
