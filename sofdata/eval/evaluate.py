"""The evaluation stage: build each policy from its training runs and roll it out on the benchmark.

One loop, used by `sofdata evaluate` and by a pipeline's ``evaluate`` stage alike.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from sofdata.errors import ConfigError, SofdataError
from sofdata.eval.bench import EvalResult, evaluate_policy, write_results

POLICIES = ("scripted", "random", "sof", "bc", "s2a", "pixels", "oracle")


def build_policy(kind: str, *, tokenizer: Path | None, policy_run: Path | None, flow2action: Path | None,
                 bc_run: Path | None, device: str, execute_steps: int | None, decoding: str,
                 skill2action: Path | None = None, idm: Path | None = None, samples: int = 1,
                 temporal_ensemble: bool = False):
    """The bench policy ``kind`` from its runs. ``temporal_ensemble``: the policy plans its whole chunk and
    ``closed_loop.TemporalEnsemble`` replans every ``execute_steps`` steps, averaging overlapping plans."""
    if temporal_ensemble:
        from sofdata.eval.closed_loop import TemporalEnsemble

        if not execute_steps:
            raise ConfigError("--temporal-ensemble needs --execute-steps K (replan every K steps, K < the plan length)")
        inner = build_policy(kind, tokenizer=tokenizer, policy_run=policy_run, flow2action=flow2action, bc_run=bc_run,
                             device=device, execute_steps=None, decoding=decoding, skill2action=skill2action, idm=idm,
                             samples=samples)
        return TemporalEnsemble(inner, execute_steps)
    from sofdata.eval.bench import RandomPolicy, ScriptedPolicy

    if kind == "scripted":
        return ScriptedPolicy()
    if kind == "random":
        return RandomPolicy()
    if kind == "sof":
        if not (tokenizer and policy_run and flow2action):
            raise ConfigError("--policy sof needs --tokenizer RUN, --policy-run RUN and --flow2action RUN")
        from sofdata.eval.closed_loop import SOFPolicy

        return SOFPolicy.from_runs(tokenizer, policy_run, flow2action, device=device,
                                   execute_steps=execute_steps, decoding=decoding, samples=samples)
    if kind == "oracle":  # SOF's tokens replaced by those of the scripted expert's own future (MetaWorld)
        if not (tokenizer and flow2action):
            raise ConfigError("--policy oracle needs --tokenizer RUN and --flow2action RUN")
        from sofdata.eval.oracle import OracleSkillPolicy

        return OracleSkillPolicy.from_runs(tokenizer, flow2action, device=device, execute_steps=execute_steps)
    if kind == "bc":
        if not bc_run:
            raise ConfigError("--policy bc needs --bc-run RUN")
        from sofdata.eval.closed_loop import BCPolicy

        return BCPolicy.from_run(bc_run, device=device, execute_steps=execute_steps)
    if kind == "s2a":  # the paper's ablation: skill tokens straight to actions
        if not (policy_run and skill2action):
            raise ConfigError("--policy s2a needs --policy-run RUN and --skill2action RUN")
        from sofdata.eval.ablation_policies import Skill2ActionPolicy

        return Skill2ActionPolicy.from_runs(policy_run, skill2action, device=device, execute_steps=execute_steps,
                                            decoding=decoding, samples=samples)
    if kind == "pixels":  # the paper's ablation: skills of next-frame pixels + an inverse-dynamics model
        if not (tokenizer and policy_run and idm):
            raise ConfigError("--policy pixels needs --tokenizer RUN (a pixel tokenizer), --policy-run RUN and --idm RUN")
        from sofdata.eval.ablation_policies import PixelSkillPolicy

        return PixelSkillPolicy.from_runs(tokenizer, policy_run, idm, device=device, execute_steps=execute_steps,
                                          decoding=decoding, samples=samples)
    raise ConfigError(f"--policy {kind!r}: expected one of {', '.join(POLICIES)}")


@dataclass
class Evaluation:
    results: list[EvalResult]
    json_path: Path
    markdown_path: Path


def evaluate(
    policies: Sequence[str], out_dir: Path, *, tasks: Sequence[str] | None = None, episodes: int | None = 25,
    tokenizer: Path | None = None, policy_run: Path | None = None, flow2action: Path | dict[str, Path] | None = None,
    bc_run: Path | None = None, device: str = "auto", execute_steps: int | None = None, decoding: str = "topk",
    camera: str = "corner", size: int = 128, max_steps: int | None = 500, videos: int = 1,
    on_policy: Callable[[str, list[str]], None] | None = None,
    on_task: Callable[[EvalResult], None] | None = None,
    skill2action: Path | None = None, idm: Path | None = None,
    env: str = "metaworld", suite: str = "libero_goal", init_states: int = 50, libero_assets: Path | None = None,
    workers: int = 1, libero_render: str = "official", samples: int = 1, visited: int = 0,
    temporal_ensemble: bool = False, robots: Sequence[str] | None = None,
) -> Evaluation:
    """Seeded closed-loop rollouts of each policy on ``tasks`` (default: the paper's 9); writes
    ``results.json`` and ``results.md`` (and up to ``videos`` rollout videos per task) to ``out_dir``.

    ``env="libero"``: rollouts in LIBERO ``suite`` from its first ``init_states`` init states
    (``episodes`` per task, default one per init state; ``max_steps`` 0 = the suite's limit).

    ``samples`` > 1 (``decoding="topk"``): the token-planning policies (sof, s2a, pixels) execute the mean
    action of that many sampled token sequences per replanning step.

    ``workers`` > 1: every (policy, task) is a job for a pool of that many processes (one torch
    thread each). Rollouts are seeded per task and episode, and sampling policies reseed per task
    (``bench.evaluate_policy``), so the results equal those of one process; a method's ``seconds``
    is then the sum of its tasks' seconds.

    ``temporal_ensemble``: every policy replans every ``execute_steps`` steps and executes the mean of its
    overlapping plans (``closed_loop.TemporalEnsemble``).

    ``env="robosuite"``: rollouts on each of ``robots`` (default Panda), ``episodes`` per (arm, task) (default
    10), each result task named ``<robot>/<task>`` (``eval.robosuite_bench``); ``flow2action`` may map each
    robot to its own run. A Flow2Action trained for another arm is refused with one line (its recorded
    embodiment), as is a BC of another action space.

    ``visited`` k > 0 (MetaWorld): the decomposition on the states the rollouts visit, from the
    scripted expert's future at every k-th replanning point (``eval.visited``): ``visited.md``.

    ``on_task`` is called with each (policy, task)'s result as it finishes (in that order with one worker,
    in order of completion with several): progress for long runs, in a terminal or a log.
    """
    out_dir = Path(out_dir)
    if isinstance(flow2action, dict) and env != "robosuite":
        raise ConfigError("one Flow2Action per robot needs --env robosuite")
    runs = {"tokenizer": tokenizer, "policy_run": policy_run, "flow2action": flow2action, "bc_run": bc_run,
            "device": device, "execute_steps": execute_steps, "decoding": decoding, "skill2action": skill2action,
            "idm": idm, "samples": samples, "temporal_ensemble": temporal_ensemble}
    if env == "libero":
        from sofdata.sim.libero_env import resolve_tasks

        task_list = [t.name for t in resolve_tasks(suite, list(tasks) if tasks else None, libero_assets)]
        rollout = {"suite": suite, "init_states": init_states, "episodes": episodes, "camera": camera,
                   "size": size, "max_steps": max_steps or None, "video_dir": out_dir / "videos",
                   "videos_per_task": videos, "assets": libero_assets, "render": libero_render}
    elif env == "metaworld":
        from sofdata.sim.metaworld_env import PAPER_TASKS

        task_list = list(tasks) if tasks else list(PAPER_TASKS)
        rollout = {"episodes": episodes or 25, "camera": camera, "size": size, "max_steps": max_steps or 500,
                   "video_dir": out_dir / "videos", "videos_per_task": videos}
    elif env == "robosuite":
        from sofdata.sim.robosuite_env import check_robot, check_task
        from sofdata.sim.robosuite_scripted import DEFAULT_TASKS

        arms = [check_robot(r) for r in (robots or ["Panda"])]
        task_list = [f"{r}/{check_task(t)}" for r in arms for t in (tasks or DEFAULT_TASKS)]
        rollout = {"episodes": episodes or 10, "camera": camera, "size": size, "max_steps": max_steps or None,
                   "video_dir": out_dir / "videos", "videos_per_task": videos}
    else:
        raise ConfigError(f"--env {env!r}: expected metaworld, libero or robosuite")
    runs_of = _runs_per_task(env, task_list, runs)
    spec = None
    if visited:
        from sofdata.eval.visited import prepare

        if env != "metaworld":
            raise ConfigError("--visited needs --env metaworld (a scripted expert and a simulator state to copy)")
        if flow2action is None:
            raise ConfigError("--visited needs --flow2action RUN (the decomposition scores it)")
        spec = rollout["visited"] = prepare(out_dir, visited, tokenizer)
    if workers < 1:
        raise ConfigError(f"--workers {workers}: expected at least 1")
    if workers > 1:
        results = _evaluate_in_processes(env, policies, task_list, runs_of, rollout, workers, on_policy, on_task)
    else:
        results = []
        for kind in policies:
            built: dict[tuple, object] = {}  # one policy per set of runs (robosuite: per arm's Flow2Action)
            for task in task_list:  # every run is checked against its arm before any rollout
                _check(env, kind, runs_of[task], task)
                key = _runs_key(runs_of[task])
                if key not in built:
                    built[key] = _build(env, kind, runs_of[task])
            if on_policy:
                on_policy(kind, task_list)
            parts = []
            for task in task_list:
                policy = built[_runs_key(runs_of[task])]
                parts.append(_rollout(env, policy, kind, task, rollout))
                if on_task:
                    on_task(parts[-1])
            results.append(_merge(kind, parts))
    js, md = write_results(results, out_dir)
    if spec is not None:
        from sofdata.eval.visited import score_visited

        score_visited(spec, out_dir, tokenizer=tokenizer, policy_run=policy_run, flow2action=flow2action,
                      bc_run=bc_run, execute_steps=execute_steps, decoding=decoding, device=device)
    return Evaluation(results, js, md)


def task_line(res: EvalResult) -> str:
    """One finished (policy, task) as a progress line: ``sof door-open: 0.88 (22/25) in 41 s``."""
    return "; ".join(f"{res.method} {t.task}: {t.rate:.2f} ({len(t.successes) - t.failures}/{len(t.successes)}) "
                     f"in {res.seconds:.0f} s" for t in res.tasks)


def _runs_per_task(env: str, task_list: list[str], runs: dict) -> dict[str, dict]:
    """The runs each task's policy is built from: the same for all, except robosuite's Flow2Action per arm."""
    f2a = runs["flow2action"]
    if not isinstance(f2a, dict):
        return {t: runs for t in task_list}
    from sofdata.eval.robosuite_bench import arm_task

    out = {}
    for task in task_list:
        robot = arm_task(task)[0]
        if robot not in f2a:
            raise ConfigError(f"no Flow2Action run for robot {robot} (given for {', '.join(f2a) or 'none'})")
        out[task] = {**runs, "flow2action": f2a[robot]}
    return out


def _runs_key(runs: dict) -> tuple:
    return tuple(sorted((k, str(v)) for k, v in runs.items()))


def _check(env: str, kind: str, runs: dict, task: str) -> None:
    """robosuite: refuse a run that cannot drive the task's arm (``train.embodiment``), before any rollout."""
    if env == "robosuite":
        from sofdata.eval.robosuite_bench import arm_task, check_policy_runs

        check_policy_runs(kind, arm_task(task)[0], flow2action=runs["flow2action"], bc_run=runs["bc_run"])


def _build(env: str, kind: str, runs: dict):
    if env != "metaworld" and kind == "oracle":
        raise ConfigError("--policy oracle needs --env metaworld (a scripted expert and a simulator state to copy)")
    if env == "robosuite" and kind in ("scripted", "random"):
        from sofdata.eval.bench import RandomPolicy
        from sofdata.eval.robosuite_bench import RobosuiteScriptedPolicy

        return RobosuiteScriptedPolicy() if kind == "scripted" else RandomPolicy(dim=7)  # OSC_POSE deltas + gripper
    if env == "libero" and kind in ("scripted", "random"):
        from sofdata.eval.libero_bench import LiberoRandomPolicy, LiberoScriptedPolicy

        return {"scripted": LiberoScriptedPolicy, "random": LiberoRandomPolicy}[kind]()
    return build_policy(kind, **runs)


def _rollout(env: str, policy, kind: str, task: str, rollout: dict) -> EvalResult:
    """One task's rollouts of one policy."""
    if env == "libero":
        from sofdata.eval.libero_bench import evaluate_libero

        opts = dict(rollout)
        return evaluate_libero(policy, opts.pop("suite"), [task], method=kind, **opts)
    if env == "robosuite":
        from sofdata.eval.robosuite_bench import arm_task, evaluate_robosuite

        robot, name = arm_task(task)
        return evaluate_robosuite(policy, robot, [name], method=kind, **rollout)
    return evaluate_policy(policy, [task], method=kind, **rollout)


def _merge(kind: str, parts: list[EvalResult]) -> EvalResult:
    return EvalResult(kind, [t for p in parts for t in p.tasks], sum(p.seconds for p in parts),
                      [v for p in parts for v in p.videos])


_WORKER_POLICIES: dict[tuple, object] = {}  # a worker process builds each policy once, for all its tasks


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)  # the workers share the cores: one thread each (README: OMP_NUM_THREADS)


def _worker_rollout(env: str, kind: str, task: str, runs: dict, rollout: dict) -> EvalResult:
    key = (env, kind, *_runs_key(runs))
    policy = _WORKER_POLICIES.get(key)
    if policy is None:
        policy = _WORKER_POLICIES[key] = _build(env, kind, runs)
    return _rollout(env, policy, kind, task, rollout)


def _evaluate_in_processes(env: str, policies: Sequence[str], tasks: list[str], runs_of: dict[str, dict], rollout: dict,
                           workers: int, on_policy: Callable[[str, list[str]], None] | None,
                           on_task: Callable[[EvalResult], None] | None = None) -> list[EvalResult]:
    """Every (policy, task) as one job over ``workers`` spawned processes, merged in the sequential order."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    for kind in policies:  # a missing or damaged run fails here, with its one-line error, before any process starts
        for task in tasks:
            _check(env, kind, runs_of[task], task)
        for runs in {_runs_key(r): r for r in runs_of.values()}.values():
            _build(env, kind, runs)
    with ProcessPoolExecutor(max_workers=min(workers, len(policies) * len(tasks)) or 1,
                             mp_context=mp.get_context("spawn"), initializer=_init_worker) as pool:
        jobs = {}
        for kind in policies:
            if on_policy:
                on_policy(kind, tasks)
            for task in tasks:
                jobs[kind, task] = pool.submit(_worker_rollout, env, kind, task, runs_of[task], rollout)
                if on_task:
                    jobs[kind, task].add_done_callback(lambda job: job.exception() or on_task(job.result()))
        try:
            return [_merge(kind, [jobs[kind, task].result() for task in tasks]) for kind in policies]
        except BrokenProcessPool as err:
            raise SofdataError(f"evaluate: a rollout process died ({err}); the simulator or renderer may have "
                               "crashed or run out of memory: rerun with --workers 1 to see its error") from None
