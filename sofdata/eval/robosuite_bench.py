"""Closed-loop evaluation in robosuite on a chosen arm: the cross-embodiment bench.

Same policy interface as the MetaWorld and LIBERO benches (``policy(obs) -> actions (K,7)``, optional
``policy.reset(task)`` and ``policy.seed_task(task)``) and the same ``EvalResult``. ``obs.image`` is the
third-person frame at the size the store holds (what ``ingest robosuite-sim`` stored: ``size``, ``camera``),
``obs.task`` the task's name (the task key of a robosuite-sim store: ``Lift``), ``obs.language`` its
instruction, ``obs.state`` the arm's end-effector position and ``obs.sim`` the environment (privileged:
scripted policies only).

Episode ``i`` of a task starts from reset seed ``EVAL_SEED_BASE + seed * 100000 + i`` on every arm (the
same object placements on each: paired across arms), disjoint from every training episode's seed. A
frame is rendered only when the policy plans (every ``execute_steps`` actions), and never for a policy
that reads no image (scripted, random) unless a video is recorded. An episode ends at the task's
success check or its step limit. Each result's task is named ``<robot>/<task>``, so one table holds
every (arm, task).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sofdata.eval.bench import (
    EvalResult,
    Observation,
    TaskResult,
    run_episode,
    tail_span,
)


@dataclass
class RobosuiteObservation(Observation):
    sim: Any = None  # the RobosuiteTask (privileged: scripted policies only)


def arm_task(name: str) -> tuple[str, str]:
    """``"Panda/Lift"`` -> (``"Panda"``, ``"Lift"``)."""
    robot, _, task = name.partition("/")
    return robot, task


class RobosuiteScriptedPolicy:
    """The scripted plans of ``sim.robosuite_scripted`` (privileged poses), one action per call: the anchor."""

    needs_image = False

    def __init__(self) -> None:
        self._plan = None

    def reset(self, task: str) -> None:
        self._plan = None

    def __call__(self, obs: RobosuiteObservation) -> np.ndarray:
        from sofdata.sim.robosuite_scripted import PLANS, PlanFailed, Tool

        if self._plan is None:
            self._plan = PLANS[obs.sim.task](Tool(obs.sim), {"phase": "start"})
        try:
            return np.asarray(next(self._plan), dtype=np.float32)[None]
        except (StopIteration, PlanFailed):
            return np.zeros((1, 7), np.float32)


def evaluate_robosuite(
    policy: Any, robot: str, tasks: Sequence[str], *, episodes: int = 10, method: str = "policy",
    camera: str = "agentview", size: int = 64, seed: int = 0, max_steps: int | None = None,
    video_dir: Path | None = None, videos_per_task: int = 0,
    on_episode: Callable[[str, int, bool], None] | None = None,
) -> EvalResult:
    """``episodes`` seeded rollouts of ``policy`` on ``robot`` per task; success rates with standard errors.
    ``max_steps`` None: the task's own limit (``robosuite_env.TASKS``)."""
    from sofdata.media.video import write_video
    from sofdata.sim.robosuite_env import EVAL_SEED_BASE, RobosuiteTask, check_robot, check_task

    check_robot(robot)
    for task in tasks:
        check_task(task)
    start = time.perf_counter()
    results, videos = [], []
    reads_image = getattr(policy, "needs_image", True)
    blank = np.zeros((size, size, 3), np.uint8)
    for task in tasks:
        name = f"{robot}/{task}"
        res = TaskResult(name, [], [])
        if hasattr(policy, "seed_task"):
            policy.seed_task(name)
        with RobosuiteTask(task, robot, size=size, camera=camera) as env:
            limit = max_steps or env.max_steps
            hand: list[np.ndarray] = []

            def step_env(action: np.ndarray, env: RobosuiteTask = env, hand: list = hand) -> bool:
                done = env.step(action)
                hand.append(env.eef_pos())
                return done

            def observe(image: np.ndarray, t: int, env: RobosuiteTask = env) -> RobosuiteObservation:
                return RobosuiteObservation(image, env.eef_pos().astype(np.float32), env.task, env.language, t,
                                            sim=env)

            for i in range(episodes):
                env.reset(EVAL_SEED_BASE + seed * 100_000 + i)
                hand[:] = [env.eef_pos()]
                if hasattr(policy, "reset"):
                    policy.reset(env.task)
                record = video_dir is not None and i < videos_per_task
                render = env.render if (reads_image or record) else (lambda: blank)
                success, steps, frames = run_episode(policy, render, observe, step_env, limit,
                                                     policy_ms=res.policy_ms, record=record,
                                                     success=env.check_success())
                if record:
                    path = Path(video_dir) / f"{method}-{robot}-{task}-{i:02d}.mp4"
                    write_video(path, frames, fps=20)
                    videos.append(str(path))
                res.successes.append(bool(success))
                res.steps.append(steps)
                res.tail_span_m.append(tail_span(np.stack(hand)))
                if on_episode:
                    on_episode(name, i, bool(success))
        results.append(res)
    return EvalResult(method, results, time.perf_counter() - start, videos)


def check_policy_runs(kind: str, robot: str, *, flow2action: Path | None, bc_run: Path | None) -> None:
    """Refuse (one line) a Flow2Action trained for another arm, or a BC of another action space, on ``robot``."""
    from sofdata.sim.robosuite_env import embodiment
    from sofdata.train.embodiment import check_runs_for

    if kind in ("sof", "oracle") and flow2action is not None:
        check_runs_for(robot, embodiment(robot), flow2action=flow2action)
    elif kind == "bc" and bc_run is not None:
        check_runs_for(robot, embodiment(robot), bc_run=bc_run)


__all__ = ["RobosuiteObservation", "RobosuiteScriptedPolicy", "arm_task",
           "check_policy_runs", "evaluate_robosuite"]
