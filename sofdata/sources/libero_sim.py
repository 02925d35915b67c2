"""Scripted LIBERO demonstrations as a built-in source, written through the official files' path.

Per task: the scripted plan (``sofdata.sim.libero_scripted``) is simulated state-only from seeded
random placements (never the suite's evaluation init states) until ``episodes`` successes are
found; only those are rendered, by setting each recorded simulator state (exact, no replay drift),
and written as a LIBERO-layout HDF5 file (``<hdf5_dir>/<suite>/<task>_demo.hdf5``, raw OpenGL rows,
``macros_image_convention = opengl``), which is then read by the ``libero`` reader like any
downloaded file. ``labeled`` episodes per task keep their actions as training labels (the paper's
D_act); the others are action-free videos whose actions are kept apart (``heldout_actions``).
A file whose generator settings match is reused, so a rerun simulates nothing.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from sofdata.errors import ConfigError
from sofdata.sources.base import EpisodeFailure, EpisodeRecord, Unit, file_unit, path_tag, register
from sofdata.sources.libero import LiberoSource, write_demo_file
from sofdata.store.lineage import config_hash

log = logging.getLogger(__name__)

MAX_ATTEMPT_FACTOR = 3
TRAIN_SEED_BASE = 0


class LiberoSimSource:
    name = "libero-sim"

    def __init__(self, hdf5_dir: str | Path | None = None, suite: str = "libero_goal", tasks: list[str] | None = None,
                 episodes: int = 10, labeled: int = 0, size: int = 128, seed: int = 0,
                 eye_in_hand: bool = False, assets: str | Path | None = None, render: str = "official") -> None:
        from sofdata.sim.libero_env import RENDER_QUALITIES, SUITES

        if render not in RENDER_QUALITIES:
            raise ConfigError(f"libero-sim render {render!r}: expected one of {', '.join(RENDER_QUALITIES)}")

        if not hdf5_dir:
            raise ConfigError("libero-sim needs hdf5_dir: the folder its LIBERO-layout HDF5 files are written to")
        if suite not in SUITES:
            raise ConfigError(f"unknown LIBERO suite {suite!r}; expected one of {', '.join(SUITES)}")
        if episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {episodes}")
        if not 0 <= labeled <= episodes:
            raise ConfigError(f"--labeled must be in 0..{episodes} (the episodes per task), got {labeled}")
        if not 16 <= size <= 1024:
            raise ConfigError(f"--size must be in 16..1024, got {size}")
        self.hdf5_dir, self.suite = Path(hdf5_dir).expanduser(), suite
        self.episodes, self.labeled, self.size, self.seed = episodes, labeled, size, seed
        self.eye_in_hand, self.assets, self.render = eye_in_hand, assets, render
        self._tasks = list(tasks) if tasks else None

    def task_names(self) -> list[str]:
        from sofdata.sim.libero_env import resolve_tasks
        from sofdata.sim.libero_scripted import scripted_tasks

        if self._tasks is None:
            return [t for t in scripted_tasks() if t in {i.name for i in resolve_tasks(self.suite, None, self.assets)}]
        names = [t.name for t in resolve_tasks(self.suite, self._tasks, self.assets)]
        missing = [t for t in names if t not in scripted_tasks()]
        if missing:
            raise ConfigError(f"no scripted policy for {', '.join(missing)}; scripted: {', '.join(scripted_tasks())}")
        return names

    def _config(self, task: str) -> dict:
        import importlib.metadata as md

        return {"suite": self.suite, "task": task, "seed": self.seed, "size": self.size, "episodes": self.episodes,
                "eye_in_hand": self.eye_in_hand, "libero": md.version("libero"), "robosuite": md.version("robosuite"),
                "generator": 1, **({"render": self.render} if self.render != "official" else {})}

    def file_of(self, task: str) -> Path:
        return self.hdf5_dir / self.suite / f"{task}_demo.hdf5"

    def units(self, paths: list[Path]) -> list[Unit]:
        out = []
        for task in self.task_names():
            path = self.file_of(task).resolve()
            tag = path_tag(path)  # the file units' tag, which portable_id removes again
            out.append(Unit(source=self.name, path=str(path), name=f"ls-{task}-{tag}"))
        return out

    def _task_of(self, unit: Unit) -> str:
        name = Path(unit.path).name
        return name[: -len("_demo.hdf5")]

    def fingerprint(self, unit: Unit) -> str:
        return config_hash({**self._config(self._task_of(unit)), "labeled": self.labeled})

    def episode_fingerprint(self, task: str, labeled: bool) -> str:
        return config_hash({**self._config(task), "labeled": labeled})

    # generation -------------------------------------------------------
    def _matches(self, path: Path, cfg: dict) -> bool:
        try:
            with h5py.File(path, "r") as f:
                return json.loads(str(f["data"].attrs.get("sofdata_generator", "{}"))) == cfg
        except (OSError, KeyError, ValueError):
            return False

    def generate(self, task: str) -> Path:
        """Simulate, render and write the task's file unless a matching one is there; -> its path."""
        from sofdata.sim.libero_env import DATASET_CAMERA, LiberoTask, low_dim_obs, robot_state
        from sofdata.sim.libero_scripted import simulate_scripted

        path, cfg = self.file_of(task), self._config(task)
        if path.exists() and self._matches(path, cfg):
            return path
        demos, seeds, t_sim, t_render, tried = [], [], 0.0, 0.0, 0
        with LiberoTask(self.suite, task, size=self.size, assets=self.assets, quality=self.render) as env:
            attempts = self.episodes * MAX_ATTEMPT_FACTOR
            for attempt in range(attempts):
                if len(demos) == self.episodes:
                    break
                seed = TRAIN_SEED_BASE + self.seed * 100_000 + attempt
                t0 = time.perf_counter()
                tried += 1
                ep = simulate_scripted(env, seed)
                t_sim += time.perf_counter() - t0
                if not ep.success:
                    log.info("%s: seed %d failed (reached phase %s)", task, seed, ep.phase)
                    continue
                t0 = time.perf_counter()
                states = ep.states[:-1]  # one observation per action, as in the official files
                cams = ["agentview"] + (["robot0_eye_in_hand"] if self.eye_in_hand else [])
                images = {DATASET_CAMERA[c]: [] for c in cams}
                for s in states:
                    env.show_state(s)
                    for c in cams:
                        images[DATASET_CAMERA[c]].append(env.render_raw(c))
                t_render += time.perf_counter() - t0
                lows = [low_dim_obs(o) for o in ep.obs[:-1]]
                obs = {k: np.stack([lo[k] for lo in lows]) for k in lows[0]}
                obs.update({k: np.stack(v) for k, v in images.items()})
                demos.append({"actions": ep.actions, "states": states, "obs": obs,
                              "robot_states": np.stack([robot_state(o) for o in ep.obs[:-1]]),
                              "model_file": env.raw.sim.model.get_xml()})
                seeds.append(seed)
            if len(demos) < self.episodes:
                raise ConfigError(f"{task}: only {len(demos)} successful scripted episodes in {tried} attempts")
            env_args = {"type": 1, "env_name": env.raw.__class__.__name__, "problem_name": env.env.problem_name,
                        "bddl_file": str(env.info.bddl_file),
                        "env_kwargs": {"camera_heights": self.size, "camera_widths": self.size,
                                       "camera_names": cams, "control_freq": 20, "controller": "OSC_POSE"}}
            log.info("%s: %d/%d scripted successes; state-only %.2fs/attempt, rendering %.2fs/episode",
                     task, len(demos), tried, t_sim / tried, t_render / max(1, len(demos)))
            write_demo_file(path, demos, language=env.language, attrs={
                "problem_info": {"problem_name": env.env.problem_name, "domain_name": env.env.domain_name},
                "env_name": env_args["env_name"], "env_args": env_args, "bddl_file_name": str(env.info.bddl_file),
                "sofdata_generator": json.dumps(cfg, sort_keys=True),
                "sofdata_stats": {"attempts": tried, "successes": len(demos), "seeds": seeds,
                                  "seconds_state_only": t_sim, "seconds_render": t_render}})
        return path

    def read(self, unit: Unit) -> Iterator[EpisodeRecord | EpisodeFailure]:
        task = self._task_of(unit)
        path = self.generate(task)
        with h5py.File(path, "r") as f:
            seeds = json.loads(str(f["data"].attrs.get("sofdata_stats", "{}"))).get("seeds", [])
        reader = LiberoSource()
        for i, item in enumerate(reader.read(file_unit("libero", path))):
            if isinstance(item, EpisodeFailure):
                yield item
                continue
            labeled = i < self.labeled
            item.actions_heldout = not labeled
            item.fingerprint = self.episode_fingerprint(task, labeled)
            item.extra.update({"env": "libero", "suite": self.suite, "libero_task": task, "seed": self.seed,
                               "reset_seed": seeds[i] if i < len(seeds) else None, "labeled": labeled,
                               "hdf5": str(path), "success": True})
            yield item


register("libero-sim")(LiberoSimSource)
