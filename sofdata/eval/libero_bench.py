"""Closed-loop evaluation in LIBERO with the suites' own init states and ``check_success()``.

Same policy interface as the MetaWorld bench (``policy(obs) -> actions (K,7)``, optional
``policy.reset(task)``) and the same ``EvalResult``. ``obs.image`` is the upright agentview frame
(the official datasets' rows flipped, exactly what ``ingest libero`` stores), ``obs.task`` and
``obs.language`` are the task's instruction (the task key of a store ingested from LIBERO files),
and ``obs.sim`` the environment, for the privileged scripted policy only. Episode ``i`` of a task
starts from init state ``i % init_states``; an episode ends at success or the suite's step limit.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.eval.bench import EvalResult, Observation, TaskResult, run_episode


@dataclass
class LiberoObservation(Observation):
    sim: Any = None  # the LiberoTask (privileged: scripted policies only)


class LiberoScriptedPolicy:
    """The scripted LIBERO-GOAL plans (privileged simulator poses): the sanity anchor."""

    def __init__(self) -> None:
        self._plan = None

    def reset(self, task: str) -> None:
        self._plan = None

    def __call__(self, obs: LiberoObservation) -> np.ndarray:
        from sofdata.sim.libero_scripted import ScriptedLibero, plan_for

        if self._plan is None:
            self._plan = ScriptedLibero(obs.sim, plan_for(obs.sim.task))
        return self._plan()[None]


class LiberoRandomPolicy:
    """Uniform random 7-D actions (the floor)."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: Observation) -> np.ndarray:
        return self.rng.uniform(-1, 1, (1, 7)).astype(np.float32)


def evaluate_libero(
    policy: Any, suite: str, tasks: list[str] | None = None, *, init_states: int = 50, episodes: int | None = None,
    method: str = "policy", camera: str = "agentview", size: int = 128, max_steps: int | None = None,
    video_dir: Path | None = None, videos_per_task: int = 0, assets: str | Path | None = None,
    on_episode: Callable[[str, int, bool], None] | None = None, render: str = "official",
) -> EvalResult:
    """``episodes`` rollouts per task (default: one per init state) over the first ``init_states``
    init states of the suite; returns success rates with standard errors."""
    from sofdata.media.video import write_video
    from sofdata.sim.libero_env import LiberoTask, resolve_tasks

    infos = resolve_tasks(suite, tasks, assets)
    start = time.perf_counter()
    results, videos = [], []
    for info in infos:
        res = TaskResult(info.name, [], [])
        if hasattr(policy, "seed_task"):
            policy.seed_task(info.language)
        with LiberoTask(suite, info.name, size=size, camera=camera, assets=assets, quality=render) as env:
            k = max(1, min(init_states, len(env.init_states)))
            limit = max_steps or env.max_steps
            for i in range(episodes or k):
                env.reset(init_index=i % k)
                if hasattr(policy, "reset"):
                    policy.reset(env.language)
                record = video_dir is not None and i < videos_per_task
                success, step, frames = run_episode(
                    policy, env.render,
                    lambda image, t: LiberoObservation(image, env.get_state().astype(np.float32), env.language,
                                                       env.language, t, sim=env),
                    lambda action: env.step(action)[1], limit, policy_ms=res.policy_ms, record=record,
                    success=env.check_success())
                if record:
                    path = Path(video_dir) / f"{method}-{info.name}-{i:02d}.mp4"
                    write_video(path, frames, fps=20)
                    videos.append(str(path))
                res.successes.append(bool(success))
                res.steps.append(step)
                if on_episode:
                    on_episode(info.name, i, bool(success))
        results.append(res)
    return EvalResult(method, results, time.perf_counter() - start, videos)


__all__ = ["LiberoObservation", "LiberoRandomPolicy", "LiberoScriptedPolicy", "evaluate_libero"]
