"""`sofdata evaluate`: closed-loop success rates in the paper's table format."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from sofdata.cli.common import DeviceOpt, console, handle_errors, out
from sofdata.errors import ConfigError


def print_table(results) -> None:
    from sofdata.eval.bench import STUCK_WINDOW, results_table

    header, rows = results_table(results)
    table = Table(title="Success rate (± standard error)")
    for col in header:
        table.add_column(col)
    for row in rows:
        table.add_row(*row)
    out.print(table)
    for r in results:
        if r.control_hz:
            out.print(f"{r.method}: control frequency {r.control_hz:.1f} Hz (median, image to action)")
        if r.stuck_failures and r.stuck_failures[1]:
            stuck, failed = r.stuck_failures
            out.print(f"{r.method}: {stuck} of {failed} failed rollouts ended stuck (the hand still for "
                      f"{STUCK_WINDOW} steps), {failed - stuck} wandered")


@handle_errors
def evaluate(
    env: Annotated[str, typer.Option(help="Benchmark environment: metaworld | libero | robosuite (both: extra "
                                     "sofdata[libero]).")] = "metaworld",
    robot: Annotated[str, typer.Option(help="robosuite: the arm(s) to roll out on, comma-separated (Panda, Sawyer, "
                                       "IIWA, UR5e, Jaco, Kinova3); a Flow2Action trained for another arm is "
                                       "refused.")] = "Panda",
    policy: Annotated[list[str], typer.Option(help="scripted | random | sof | bc | s2a | pixels | oracle (MetaWorld: SOF fed the tokens of the "
                                                         "scripted expert's own future: what the chain after the skill policy does with "
                                                         "perfect skills); "
                                                         "repeat to compare rows.")] = ["scripted"],  # noqa: B006
    tasks: Annotated[str, typer.Option(help="Comma-separated tasks (default: the paper's 9; libero: all of the suite, names as LIBERO spells them; robosuite: Lift, Stack, PickPlaceCan, NutAssemblyRound, NutAssemblySquare).")] = "",
    episodes: Annotated[int | None, typer.Option(
        help="Seeded rollouts per task (metaworld default 25; libero: one per init state; robosuite: 10 per arm and task).",
        min=1, max=100000)] = None,
    tokenizer: Annotated[Path | None, typer.Option(help="sof: train-tokenizer run dir.")] = None,
    policy_run: Annotated[Path | None, typer.Option(help="sof: train-policy run dir.")] = None,
    flow2action: Annotated[Path | None, typer.Option(help="sof: train-flow2action run dir.")] = None,
    bc_run: Annotated[Path | None, typer.Option(help="bc: train-bc run dir.")] = None,
    skill2action: Annotated[Path | None, typer.Option(help="s2a: train-skill2action run dir.")] = None,
    idm: Annotated[Path | None, typer.Option(help="pixels: train-idm run dir (--tokenizer: a pixel tokenizer).")] = None,
    execute_steps: Annotated[int | None, typer.Option(help="Actions executed per plan before replanning.", min=1, max=10000)] = None,
    decoding: Annotated[str, typer.Option(help="sof: greedy | topk (the paper's \"beam 5\") | beam | expected (each token's "
                                          "probability-weighted code, along the greedy sequence; pair it with a "
                                          "Flow2Action trained with --decoding expected).")] = "greedy",
    samples: Annotated[int, typer.Option(
        help="sof, s2a, pixels with --decoding topk: execute the mean action of N sampled token sequences per "
             "replanning step (the action expected under the policy's tokens; 1: one sequence).",
        min=1, max=1024)] = 1,
    camera: Annotated[str | None, typer.Option(
        help="Camera (must match training data; default corner, libero agentview).")] = None,
    size: Annotated[int | None, typer.Option(help="Image size (must match training data; default 128, robosuite 64 "
                                             "as ingest robosuite-sim stores).", min=16, max=1024)] = None,
    max_steps: Annotated[int | None, typer.Option(
        help="Step limit per rollout (default 500; libero: the suite's limit; robosuite: the task's).",
        min=1, max=1000000)] = None,
    videos: Annotated[int, typer.Option(help="Rollout videos saved per task.", min=0, max=1000)] = 1,
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for results.json, results.md, videos.")] = Path("eval"),
    device: DeviceOpt = "auto",
    offline: Annotated[bool, typer.Option(
        "--offline", help="No rollouts: decompose the SOF chain on the store's held-out labeled episodes "
        "(Flow2Action fed store flow, tokenizer reconstruction, policy tokens; BC; flow signal figures).")] = False,
    store: Annotated[Path | None, typer.Option("--store", "-s", help="--offline: the store.")] = None,
    every: Annotated[int, typer.Option(help="--offline: a segment every N steps.", min=1, max=10000)] = 8,
    suite: Annotated[str, typer.Option(help="libero: libero_goal | libero_10 (| libero_spatial, libero_object, libero_90).")] = "libero_goal",
    init_states: Annotated[int, typer.Option(help="libero: use the suite's first K init states.", min=1, max=50)] = 50,
    libero_assets: Annotated[Path | None, typer.Option(
        help="libero: scene assets folder (default $SOFDATA_LIBERO_ASSETS, else the asset wheels).")] = None,
    libero_render: Annotated[str, typer.Option(
        help="libero: official | fast (no mirror reflections: half the CPU rendering time) | lean (also "
             "simplified visual meshes, 2x2 supersampled); evaluate with the quality the training frames were "
             "rendered with.")] = "official",
    workers: Annotated[int, typer.Option(
        help="Processes for the rollouts, one (policy, task) per job; same results as 1 (e.g. 2 on 2 cores).",
        min=1, max=256)] = 1,
    temporal_ensemble: Annotated[bool, typer.Option(
        "--temporal-ensemble", help="Every policy (BC too) plans its whole chunk, replans every --execute-steps K "
        "steps and executes for each step the mean of the plans covering it (ACT's temporal ensembling, "
        "weights exp(-0.01 i), oldest first).")] = False,
    visited: Annotated[int, typer.Option(
        help="metaworld: also decompose the SOF chain on the states the rollouts visit: at every K-th replanning "
             "point the scripted expert's future from a copy of the state is scored like --offline, per window "
             "of steps (visited.md; needs --tokenizer and --flow2action). 0: off.", min=0, max=100000)] = 0,
) -> None:
    """Closed-loop rollouts with fixed evaluation seeds (disjoint from training); paper-style table.

    MetaWorld (`--env metaworld`), LIBERO (`--env libero --suite`) or robosuite on one or several arms
    (`--env robosuite --robot Panda,Sawyer`; each result column is ARM/TASK). Each `--policy` is rolled out from
    the same seeded init states: `sof` needs `--tokenizer`, `--policy-run` and `--flow2action`, `bc`
    needs `--bc-run`. Results go to `--out` as a table (terminal, JSON, markdown) with rollout videos.
    `--offline --store S` instead scores each link of the SOF chain on held-out labeled episodes.

    Example:
        sofdata evaluate --env metaworld --tasks door-open --policy sof --policy bc --tokenizer runs/tok --policy-run runs/pol --flow2action runs/f2a --bc-run runs/bc --episodes 5 --out eval/
    """
    if offline:
        return _offline(store, tokenizer, policy_run, flow2action, bc_run, out_dir, every, execute_steps, device,
                        samples, decoding)
    from sofdata.eval.evaluate import evaluate as run_evaluation
    from sofdata.eval.evaluate import task_line

    if env not in ("metaworld", "libero", "robosuite"):
        raise ConfigError(f"--env {env!r}: expected metaworld, libero or robosuite")
    libero, robosuite = env == "libero", env == "robosuite"
    robots = [r for r in robot.split(",") if r]
    if env == "metaworld":
        episodes, max_steps = episodes or 25, max_steps or 500
    if robosuite:
        episodes = episodes or 10
    n_label = episodes or f"{init_states} init-state"

    def on_policy(kind: str, task_list: list[str]) -> None:
        console.print(f"evaluating [bold]{kind}[/] on {len(task_list)} task(s) x {n_label} episodes")

    ev = run_evaluation(policy, out_dir, tasks=[t for t in tasks.split(",") if t], episodes=episodes,
                        tokenizer=tokenizer, policy_run=policy_run, flow2action=flow2action, bc_run=bc_run,
                        device=device, execute_steps=execute_steps, decoding=decoding,
                        camera=camera or ("agentview" if libero or robosuite else "corner"),
                        size=size or (64 if robosuite else 128), robots=robots,
                        max_steps=max_steps, videos=videos, on_policy=on_policy,
                        on_task=lambda res: console.print(task_line(res), highlight=False), env=env, suite=suite,
                        init_states=init_states, libero_assets=libero_assets,
                        skill2action=skill2action, idm=idm, workers=workers,
                        libero_render=libero_render, samples=samples, visited=visited,
                        temporal_ensemble=temporal_ensemble)
    print_table(ev.results)
    console.print(f"wrote {ev.json_path} and {ev.markdown_path}")
    if visited:
        out.print((out_dir / "visited.md").read_text())
        console.print(f"wrote {out_dir / 'visited.md'} and {out_dir / 'visited.json'}")


def _offline(store: Path | None, tokenizer: Path | None, policy_run: Path | None, flow2action: Path | None,
             bc_run: Path | None, out_dir: Path, every: int, execute_steps: int | None, device: str,
             samples: int, decoding: str = "greedy") -> None:
    from sofdata.policy.offline_eval import decompose, offline_decodings, write_decomposition

    if not (store and tokenizer and flow2action):
        raise ConfigError("--offline needs --store, --tokenizer RUN and --flow2action RUN (and --policy-run, --bc-run)")
    result = decompose(store, tokenizer=tokenizer, policy_run=policy_run, flow2action=flow2action, bc_run=bc_run,
                       every=every, execute_steps=execute_steps or 8, device=device, samples=samples,
                       decodings=offline_decodings(decoding))
    out.print(result.to_markdown())
    js, md = write_decomposition(result, out_dir)
    console.print(f"wrote {js} and {md}")
