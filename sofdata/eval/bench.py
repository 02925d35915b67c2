"""Closed-loop evaluation of any policy in MetaWorld, with fixed evaluation seeds.

A policy is a callable ``policy(obs) -> actions (K,4)``; the bench executes the
K actions, then asks again (action chunking). ``obs`` carries the upright
image, the low-dim state (for scripted experts only), the task and its
instruction. An optional ``policy.reset(task)`` is called before each episode, and an optional
``policy.seed_task(task)`` before each task's first one: a policy that samples reseeds there, so a
task's rollouts do not depend on which tasks ran before it (or in which process: ``evaluate --workers``).
Evaluation rollouts use MT1's test goals and reset seeds from
``EVAL_SEED_BASE`` on, disjoint from every training episode.
"""

from __future__ import annotations

import json
import math
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sofdata.sim.metaworld_env import EVAL_SEED_BASE, MAX_STEPS, MetaWorldTask, instruction


@dataclass
class Observation:
    image: np.ndarray  # (H,W,3) uint8 RGB, upright
    state: np.ndarray  # (39,) float32, for privileged (scripted) policies only
    task: str
    language: str
    step: int


class Policy(Protocol):
    def __call__(self, obs: Observation) -> np.ndarray: ...


# A failed rollout "ended stuck" when the hand spanned less than STUCK_METRES over its last STUCK_WINDOW
# steps (it stopped, or pushed against something); otherwise it wandered (kept moving without finishing).
# Two policies with the same success rate can fail in these two different ways.
STUCK_WINDOW = 100
STUCK_METRES = 0.01


def stuck_rule() -> str:
    """The rule in words, for every table and line that counts stuck failures."""
    return f"the hand spanned under {STUCK_METRES * 100:.0f} cm in its last {STUCK_WINDOW} steps; the rest wandered"


def tail_span(positions: np.ndarray, window: int = STUCK_WINDOW) -> float:
    """Diagonal (m) of the box the hand positions (T,3) of the last ``window`` steps span."""
    tail = np.asarray(positions, dtype=np.float64)[-window:]
    return float(np.linalg.norm(tail.max(0) - tail.min(0))) if len(tail) else 0.0


@dataclass
class TaskResult:
    task: str
    successes: list[bool]
    steps: list[int]
    policy_ms: list[float] = field(default_factory=list)
    tail_span_m: list[float] = field(default_factory=list)  # per rollout (MetaWorld): see STUCK_WINDOW

    @property
    def failures(self) -> int:
        return sum(not s for s in self.successes)

    @property
    def stuck_failures(self) -> int | None:
        """Failed rollouts whose hand ended still (None where hand positions were not recorded)."""
        if len(self.tail_span_m) != len(self.successes):
            return None
        return sum(not ok and span < STUCK_METRES for ok, span in zip(self.successes, self.tail_span_m))

    @property
    def rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0

    @property
    def stderr(self) -> float:
        n = len(self.successes)
        return math.sqrt(self.rate * (1 - self.rate) / n) if n else 0.0


@dataclass
class EvalResult:
    method: str
    tasks: list[TaskResult]
    seconds: float
    videos: list[str] = field(default_factory=list)

    @property
    def overall(self) -> float:
        return float(np.mean([t.rate for t in self.tasks])) if self.tasks else 0.0

    @property
    def overall_stderr(self) -> float:
        n = len(self.tasks)
        return math.sqrt(sum(t.stderr**2 for t in self.tasks)) / n if n else 0.0

    @property
    def stuck_failures(self) -> tuple[int, int] | None:
        """(failed rollouts that ended stuck, failed rollouts) over the tasks; None where not recorded."""
        stuck = [t.stuck_failures for t in self.tasks]
        if not stuck or any(s is None for s in stuck):
            return None
        return sum(stuck), sum(t.failures for t in self.tasks)

    @property
    def control_hz(self) -> float | None:
        """Median image-to-action frequency over all policy calls."""
        ms = [m for t in self.tasks for m in t.policy_ms]
        return 1000.0 / float(np.median(ms)) if ms and np.median(ms) > 0 else None

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method, "overall": self.overall, "overall_stderr": self.overall_stderr,
            "control_hz": self.control_hz, "seconds": self.seconds, "videos": self.videos,
            "tasks": {t.task: {"success_rate": t.rate, "stderr": t.stderr, "episodes": len(t.successes),
                               "successes": [bool(s) for s in t.successes], "steps": t.steps,
                               **({"tail_span_m": t.tail_span_m, "stuck_failures": t.stuck_failures}
                                  if t.stuck_failures is not None else {})} for t in self.tasks},
        }


def task_seed(task: str) -> int:
    """A stable per-task number for reseeding sampling policies (``seed_task``)."""
    return zlib.crc32(task.encode())


def run_episode(policy: Callable[[Any], np.ndarray], render: Callable[[], np.ndarray],
                observe: Callable[[np.ndarray, int], Any], step: Callable[[np.ndarray], bool], limit: int, *,
                policy_ms: list[float], record: bool = False, success: bool = False,
                on_plan: Callable[[np.ndarray, int, int], None] | None = None) -> tuple[bool, int, list]:
    """One closed-loop rollout: render, ask the policy for a chunk (timed into ``policy_ms``), execute it
    until success or ``limit`` steps, replan. Returns (success, steps, frames: empty unless ``record``).
    ``on_plan(image, step, k)`` sees the state of the k-th replanning point before the policy does."""
    frames: list[np.ndarray] = []
    steps = plans = 0
    while steps < limit and not success:
        image = render()
        if record:
            frames.append(image)
        if on_plan is not None:
            on_plan(image, steps, plans)
        plans += 1
        t0 = time.perf_counter()
        chunk = np.atleast_2d(policy(observe(image, steps)))
        policy_ms.append((time.perf_counter() - t0) * 1000)
        for action in chunk:
            success = step(action)
            steps += 1
            if success or steps >= limit:
                break
    if record:
        frames.append(render())
    return bool(success), steps, frames


def evaluate_policy(
    policy: Policy, tasks: list[str], *, episodes: int = 25, method: str = "policy", camera: str = "corner",
    size: int = 128, seed: int = 0, max_steps: int = MAX_STEPS, video_dir: Path | None = None,
    videos_per_task: int = 0, on_episode: Callable[[str, int, bool], None] | None = None,
    visited: Any = None,
) -> EvalResult:
    """Run ``episodes`` seeded rollouts per task; returns success rates with standard errors.
    ``visited`` (an ``eval.visited.VisitedSpec``): record the scripted expert's future from the visited
    states into its store (``eval.visited``)."""
    from sofdata.media.video import write_video

    start = time.perf_counter()
    results, videos = [], []
    for task in tasks:
        res = TaskResult(task, [], [])
        if hasattr(policy, "seed_task"):
            policy.seed_task(task)
        with MetaWorldTask(task, seed=seed, camera=camera, size=size, split="test") as env:
            now: dict[str, np.ndarray] = {}  # the latest low-dim state, for privileged (scripted) policies

            hand: list[np.ndarray] = []  # this rollout's hand positions (MetaWorld's state starts with them)

            def step_env(action: np.ndarray, env: MetaWorldTask = env, now: dict = now, hand: list = hand) -> bool:
                now["state"], done = env.step(action)
                hand.append(now["state"][:3])
                return done

            def observe(image: np.ndarray, t: int, env: MetaWorldTask = env, now: dict = now) -> Observation:
                return Observation(image, now["state"], env.task, instruction(env.task), t)

            recorder = visited.recorder(env, method) if visited is not None else None
            for i in range(episodes):
                reset_seed = EVAL_SEED_BASE + seed * 100_000 + i
                now["state"] = env.reset(i, reset_seed)
                hand[:] = [now["state"][:3]]
                if hasattr(policy, "reset"):
                    policy.reset(env.task)
                if hasattr(policy, "bind"):  # a privileged policy that reads the simulator (eval.oracle)
                    policy.bind(env, i, reset_seed)
                record = video_dir is not None and i < videos_per_task
                on_plan = None
                if recorder is not None:
                    def on_plan(image: np.ndarray, t: int, k: int, i: int = i, seed_i: int = reset_seed,
                                recorder: Any = recorder, now: dict = now) -> None:
                        recorder.visit(now["state"], i, seed_i, t, k)
                success, step, frames = run_episode(policy, env.render, observe, step_env, max_steps,
                                                    policy_ms=res.policy_ms, record=record, on_plan=on_plan)
                if record:
                    path = Path(video_dir) / f"{method}-{env.task}-{i:02d}.mp4"
                    write_video(path, frames, fps=20)
                    videos.append(str(path))
                res.successes.append(success)
                res.steps.append(step)
                res.tail_span_m.append(tail_span(np.stack(hand)))
                if on_episode:
                    on_episode(task, i, success)
            if recorder is not None:
                recorder.close()
            if hasattr(policy, "release"):  # e.g. the oracle's twin simulator, closed with the task's own
                policy.release()
        results.append(res)
    return EvalResult(method, results, time.perf_counter() - start, videos)


class ScriptedPolicy:
    """MetaWorld's scripted expert (privileged state): the sanity anchor, near 1.0."""

    def __init__(self) -> None:
        self._experts: dict[str, Any] = {}

    def __call__(self, obs: Observation) -> np.ndarray:
        if obs.task not in self._experts:
            from metaworld.policies import ENV_POLICY_MAP

            self._experts[obs.task] = ENV_POLICY_MAP[f"{obs.task}-v3"]()
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.asarray(self._experts[obs.task].get_action(obs.state), dtype=np.float32)[None]


class RandomPolicy:
    """Uniform random ``dim``-D actions (the floor, near 0), reseeded per task."""

    needs_image = False

    def __init__(self, seed: int = 0, dim: int = 4) -> None:
        self.seed, self.dim = seed, dim
        self.rng = np.random.default_rng(seed)

    def seed_task(self, task: str) -> None:
        self.rng = np.random.default_rng([self.seed, task_seed(task)])

    def __call__(self, obs: Observation) -> np.ndarray:
        return self.rng.uniform(-1, 1, (1, self.dim)).astype(np.float32)


def results_table(results: list[EvalResult]) -> tuple[list[str], list[list[str]]]:
    """Paper-style table: one row per method, one column per task, then the overall mean."""
    tasks = [t.task for t in results[0].tasks] if results else []
    header = ["method", *tasks, "overall"]
    rows = []
    for r in results:
        by_task = {t.task: t for t in r.tasks}
        rows.append([r.method, *(f"{by_task[t].rate:.2f} ± {by_task[t].stderr:.2f}" for t in tasks),
                     f"{r.overall:.2f} ± {r.overall_stderr:.2f}"])
    return header, rows


def to_markdown(results: list[EvalResult]) -> str:
    header, rows = results_table(results)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    hz = [f"{r.method}: {r.control_hz:.1f} Hz" for r in results if r.control_hz]
    if hz:
        lines += ["", "Control frequency (median, image to action): " + ", ".join(hz)]
    stuck = [f"{r.method}: {r.stuck_failures[0]} / {r.stuck_failures[1]}" for r in results if r.stuck_failures]
    if stuck:
        lines += ["", f"Failed rollouts that ended stuck ({stuck_rule()}): " + ", ".join(stuck)]
    return "\n".join(lines) + "\n"


def write_results(results: list[EvalResult], out_dir: Path) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    js, md = out_dir / "results.json", out_dir / "results.md"
    js.write_text(json.dumps([r.to_dict() for r in results], indent=2))
    md.write_text(to_markdown(results))
    return js, md


__all__ = ["STUCK_METRES", "STUCK_WINDOW", "EvalResult", "Observation", "RandomPolicy", "ScriptedPolicy", "TaskResult",
           "evaluate_policy", "results_table", "run_episode", "stuck_rule", "tail_span", "task_seed", "to_markdown",
           "write_results"]
