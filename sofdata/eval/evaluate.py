"""The evaluation stage: build each policy from its training runs and roll it out on the benchmark.

One loop, used by `sofdata evaluate` and by a pipeline's ``evaluate`` stage alike.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from sofdata.errors import ConfigError
from sofdata.eval.bench import EvalResult, evaluate_policy, write_results

POLICIES = ("scripted", "random", "sof", "bc", "s2a", "pixels")


def build_policy(kind: str, *, tokenizer: Path | None, policy_run: Path | None, flow2action: Path | None,
                 bc_run: Path | None, device: str, execute_steps: int | None, decoding: str,
                 skill2action: Path | None = None, idm: Path | None = None):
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
                                   execute_steps=execute_steps, decoding=decoding)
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
                                            decoding=decoding)
    if kind == "pixels":  # the paper's ablation: skills of next-frame pixels + an inverse-dynamics model
        if not (tokenizer and policy_run and idm):
            raise ConfigError("--policy pixels needs --tokenizer RUN (a pixel tokenizer), --policy-run RUN and --idm RUN")
        from sofdata.eval.ablation_policies import PixelSkillPolicy

        return PixelSkillPolicy.from_runs(tokenizer, policy_run, idm, device=device, execute_steps=execute_steps,
                                          decoding=decoding)
    raise ConfigError(f"--policy {kind!r}: expected one of {', '.join(POLICIES)}")


@dataclass
class Evaluation:
    results: list[EvalResult]
    json_path: Path
    markdown_path: Path


def evaluate(
    policies: Sequence[str], out_dir: Path, *, tasks: Sequence[str] | None = None, episodes: int = 25,
    tokenizer: Path | None = None, policy_run: Path | None = None, flow2action: Path | None = None,
    bc_run: Path | None = None, device: str = "auto", execute_steps: int | None = None, decoding: str = "topk",
    camera: str = "corner", size: int = 128, max_steps: int = 500, videos: int = 1,
    on_policy: Callable[[str, list[str]], None] | None = None,
    skill2action: Path | None = None, idm: Path | None = None,
    env: str = "metaworld", suite: str = "libero_goal", init_states: int = 50, libero_assets: Path | None = None,
) -> Evaluation:
    """Seeded closed-loop rollouts of each policy on ``tasks`` (default: the paper's 9); writes
    ``results.json`` and ``results.md`` (and up to ``videos`` rollout videos per task) to ``out_dir``.

    ``env="libero"``: rollouts in LIBERO ``suite`` from its first ``init_states`` init states
    (``episodes`` per task, default one per init state; ``max_steps`` 0 = the suite's limit)."""
    if env == "libero":
        return _evaluate_libero(policies, out_dir, suite=suite, tasks=tasks, init_states=init_states,
                                episodes=episodes, camera=camera, size=size, max_steps=max_steps, videos=videos,
                                assets=libero_assets, on_policy=on_policy,
                                build=lambda kind: build_policy(
                                    kind, tokenizer=tokenizer, policy_run=policy_run, flow2action=flow2action,
                                    bc_run=bc_run, device=device, execute_steps=execute_steps, decoding=decoding,
                                    skill2action=skill2action, idm=idm))
    if env != "metaworld":
        raise ConfigError(f"--env {env!r}: expected metaworld or libero")
    from sofdata.sim.metaworld_env import PAPER_TASKS

    task_list = list(tasks) if tasks else list(PAPER_TASKS)
    out_dir = Path(out_dir)
    results = []
    for kind in policies:
        policy = build_policy(kind, tokenizer=tokenizer, policy_run=policy_run, flow2action=flow2action,
                              bc_run=bc_run, device=device, execute_steps=execute_steps, decoding=decoding,
                              skill2action=skill2action, idm=idm)
        if on_policy:
            on_policy(kind, task_list)
        results.append(evaluate_policy(policy, task_list, episodes=episodes, method=kind, camera=camera, size=size,
                                       max_steps=max_steps, video_dir=out_dir / "videos", videos_per_task=videos))
    js, md = write_results(results, out_dir)
    return Evaluation(results, js, md)


def _evaluate_libero(policies: Sequence[str], out_dir: Path, *, suite: str, tasks: Sequence[str] | None,
                     init_states: int, episodes: int | None, camera: str, size: int, max_steps: int | None,
                     videos: int, assets: Path | None, on_policy, build) -> Evaluation:
    from sofdata.eval.libero_bench import LiberoRandomPolicy, LiberoScriptedPolicy, evaluate_libero
    from sofdata.sim.libero_env import resolve_tasks

    names = [t.name for t in resolve_tasks(suite, list(tasks) if tasks else None, assets)]
    out_dir = Path(out_dir)
    results = []
    for kind in policies:
        own = {"scripted": LiberoScriptedPolicy, "random": LiberoRandomPolicy}
        policy = own[kind]() if kind in own else build(kind)
        if on_policy:
            on_policy(kind, names)
        results.append(evaluate_libero(policy, suite, names, init_states=init_states, episodes=episodes, method=kind,
                                       camera=camera, size=size, max_steps=max_steps or None,
                                       video_dir=out_dir / "videos", videos_per_task=videos, assets=assets))
    js, md = write_results(results, out_dir)
    return Evaluation(results, js, md)
