"""`sofdata train-policy`, `sofdata train-flow2action`, `sofdata train-bc`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sofdata.cli.common import (
    DeviceOpt,
    SkillsVersionOpt,
    StoreOpt,
    choose_product,
    console,
    handle_errors,
)
from sofdata.cli.skills_cmd import (
    CkptEveryOpt,
    CkptMinutesOpt,
    EmbodimentOpt,
    PrecisionOpt,
    PresetOpt,
    ResumeOpt,
    StepsOpt,
    cadence,
    log_printer,
)

OutOpt = Annotated[Path, typer.Option(help="Run directory (checkpoint, metrics.csv, curves.png, report.json).")]
SeedOpt = Annotated[int, typer.Option(help="Seed of init, split and batches.", min=0)]
ShiftOpt = Annotated[int, typer.Option(help="Random-shift augmentation of training frames: pad by this many pixels "
                                       "(at the model's image size) and crop back at a random offset, as DrQ and "
                                       "Diffusion Policy do (0: none; validation and rollouts are never shifted).",
                                       min=0, max=16)]

DimOpt = Annotated[int | None, typer.Option(help="Width of the model after its vision encoder (default: the "
                                            "preset's).", min=8)]
VisionWidthOpt = Annotated[int | None, typer.Option(help="Channels of the vision encoder's first stage, doubling at "
                                                    "each stage after (default: the preset's; paper 32, tiny 16).",
                                                    min=4)]


def _sizes(**sizes: int | None) -> dict[str, int]:
    """The model-size options given on the command line (None: the preset's)."""
    return {k: v for k, v in sizes.items() if v is not None}


@handle_errors
def train_policy_cmd(
    store: StoreOpt, out: OutOpt,
    skills: SkillsVersionOpt = None,
    preset: PresetOpt = "paper", steps: StepsOpt = 1000, seed: SeedOpt = 0,
    task_embedding: Annotated[str, typer.Option(help="learned | text (offline sentence embedding, extra 'text').")] = "learned",
    shift: ShiftOpt = 0,
    lead_tokens: Annotated[int, typer.Option(
        help="The first N tokens of each plan keep loss weight 1, the rest get --tail-weight (0: all weigh the "
             "same). The closed loop acts on the first codes only when the tokenizer decodes causally and "
             "Flow2Action reads the plan's first steps (plan_steps 8 at 4 steps a code: 2).", min=0)] = 0,
    tail_weight: Annotated[float, typer.Option(help="Loss weight of the tokens after --lead-tokens.", min=0)] = 1.0,
    dim: DimOpt = None,
    layers: Annotated[int | None, typer.Option(help="Transformer layers (default: the preset's; paper 6, tiny 2).",
                                               min=1)] = None,
    vision_width: VisionWidthOpt = None,
    plan_weight: Annotated[float, typer.Option(
        help="Weight of a plan loss beside the tokens' cross-entropy (0: none, the paper's policy): L1 between "
             "the plan the tokenizer decodes from the policy's expected codes and the true tokens' plan, so a "
             "wrong code that decodes to other motion costs more than one that decodes to the same. Pair it with "
             "`evaluate --decoding expected`.", min=0)] = 0.0,
    plan_steps: Annotated[int, typer.Option(help="--plan-weight: the plan steps compared (0: the whole horizon).",
                                            min=0)] = 0,
    embodiment: EmbodimentOpt = None,
    device: DeviceOpt = "auto", precision: PrecisionOpt = "fp32", resume: ResumeOpt = False,
    checkpoint_every: CkptEveryOpt = None, checkpoint_minutes: CkptMinutesOpt = 10.0,
) -> None:
    """Train the skill policy (paper stage 2): frame + task -> skill tokens, NLL on action-free videos.

    A small GPT over the tokens of one skill version, conditioned on an episode's frame and its
    language; every episode counts, labeled or not. Checkpoints and `--resume` as every training stage.

    Example:
        sofdata train-policy --store data/mw.zarr --out runs/pol --preset tiny --steps 1500
    """
    from sofdata.policy.skill_gpt import policy_preset
    from sofdata.policy.train import train_policy

    cfg = policy_preset(preset, task_embedding=task_embedding, shift=shift, lead_tokens=lead_tokens,
                        tail_weight=tail_weight, plan_weight=plan_weight, plan_steps=plan_steps, **_sizes(dim=dim, layers=layers, vision_width=vision_width))
    skills = choose_product(store, "skills", skills)
    run = train_policy(store, out, cfg, skills=skills, steps=steps, seed=seed, device=device, resume=resume,
                       embodiment=embodiment,
                       precision=precision, checkpoint=cadence(checkpoint_every, checkpoint_minutes), on_log=log_printer(["train_nll", "val_nll", "train_token_acc", "val_token_acc"]))
    r = run.report
    console.print(f"policy trained: {r['steps']} steps in {r['seconds']:.0f} s; val NLL {r.get('val_nll', 0):.3f}, "
                  f"token accuracy {r.get('val_token_acc', 0):.1%} -> {out}")


@handle_errors
def train_flow2action_cmd(
    store: StoreOpt, out: OutOpt,
    flow: Annotated[str | None, typer.Option(help="Flow version (default: the tokenizer's).")] = None,
    tokenizer: Annotated[Path | None, typer.Option(help="Tokenizer run: match its resolution, horizon, flow scale.")] = None,
    preset: PresetOpt = "paper", steps: StepsOpt = 1000, seed: SeedOpt = 0,
    device: DeviceOpt = "auto", precision: PrecisionOpt = "fp32", resume: ResumeOpt = False,
    inputs: Annotated[str | None, typer.Option(help="flow: train on the store's flow; recon: on the tokenizer's "
                                               "reconstruction of it, what closed loop reads (default: recon with "
                                               "--tokenizer, else flow); policy: on the plans decoded from "
                                               "--policy-run's greedy tokens.")] = None,
    policy_run: Annotated[Path | None, typer.Option(help="Skill policy run (for --inputs policy).")] = None,
    frame_size: Annotated[int, typer.Option(help="Side of the frame Flow2Action sees (0: the flow resolution; "
                                            "larger: the plan is upsampled to it).", min=0, max=1024)] = 0,
    shift: ShiftOpt = 0,
    plan_steps: Annotated[int, typer.Option(help="Read only the plan's first N steps and predict N actions (0: the "
                                            "whole horizon). The closed loop executes the first actions of each "
                                            "plan; with N small they no longer depend on the plan's far end, which "
                                            "the skill policy predicts worst.", min=0, max=4096)] = 0,
    pool: Annotated[str, typer.Option(help="avg: global average of the backbone's features; spatial_softmax: "
                                      "each feature's expected image position (where the gripper and the "
                                      "object are), as BC reads its image.")] = "avg",
    use_frame: Annotated[bool, typer.Option(help="Read the current frame beside the plan; --no-use-frame: actions "
                                            "from the flow plan alone.")] = True,
    pseudo_label: Annotated[bool, typer.Option(help="Train on the action-free episodes too: a labeler (Flow2Action "
                                               "on the store's flow of the labeled training episodes, in "
                                               "OUT/labeler) infers their actions first. Validation stays on "
                                               "held-out labeled episodes.")] = False,
    task_embedding: Annotated[str, typer.Option(help="none: the paper's Flow2Action (plan and frame); learned: a "
                                                "per-task embedding beside them, as BC reads; text: the "
                                                "instruction's sentence embedding (extra 'text'). The "
                                                "pseudo-labeler never reads the task.")] = "none",
    decoding: Annotated[str, typer.Option(help="--inputs policy: how the policy's tokens become the plan, as "
                                          "`sofdata evaluate --decoding` does: greedy (the arg-max codes) or "
                                          "expected (each token's probability-weighted code).")] = "greedy",
    embodiment: EmbodimentOpt = None,
    checkpoint_every: CkptEveryOpt = None, checkpoint_minutes: CkptMinutesOpt = 10.0,
) -> None:
    """Train Flow2Action (paper stage 3) on the action-labeled episodes: flow plan -> action chunk.

    `--inputs` sets the plans it learns from: the store's flow, the tokenizer's reconstruction of it
    (`recon`) or the skill policy's own plans (`policy`, with `--policy-run`), which is what it reads in
    closed loop. `--plan-steps N` reads the plan's first N steps and predicts N actions;
    `--pseudo-label` first trains a labeler on the store's flow and adds the action-free episodes it
    labels.

    Example:
        sofdata train-flow2action --store data/mw.zarr --tokenizer runs/tok --out runs/f2a --preset tiny --inputs recon --plan-steps 8
    """
    from sofdata.policy.flow2action import f2a_preset
    from sofdata.policy.train import train_flow2action

    run = train_flow2action(store, out, f2a_preset(preset, inputs=inputs or ('recon' if tokenizer else 'flow'), frame_size=frame_size,
                                                shift=shift, plan_steps=plan_steps, pool=pool, use_frame=use_frame,
                                                pseudo_label=pseudo_label, task_embedding=task_embedding,
                                                decoding=decoding),
                            flow=flow, tokenizer=tokenizer, steps=steps, seed=seed,
                            device=device, resume=resume, precision=precision, policy_run=policy_run,
                            embodiment=embodiment,
                            checkpoint=cadence(checkpoint_every, checkpoint_minutes),
                            on_log=log_printer(["train_mse", "val_mse", "val_zero_mse"]))
    r = run.report
    pseudo = (f" and {r['pseudo_labeled_episodes']} pseudo-labeled (labeler val MSE {r['labeler_val_mse']:.4f})"
              if "pseudo_labeled_episodes" in r else "")
    console.print(f"flow2action trained on {r['labeled_episodes']} labeled episodes{pseudo}: val MSE {r.get('val_mse', 0):.4f} "
                  f"(zero-action {r.get('val_zero_mse', 0):.4f}), MAE {r.get('val_mae', 0):.4f} -> {out}")


@handle_errors
def train_bc_cmd(
    store: StoreOpt, out: OutOpt, preset: PresetOpt = "paper", steps: StepsOpt = 1000, seed: SeedOpt = 0,
    shift: ShiftOpt = 0, dim: DimOpt = None, vision_width: VisionWidthOpt = None,
    pseudo_labeler: Annotated[Path | None, typer.Option(
        help="A Flow2Action run trained on the store's flow (such as a --pseudo-label run's OUT/labeler): BC "
             "also learns from the action-free episodes, their actions inferred by it (VPT's recipe; no longer "
             "BC on the labeled episodes alone).")] = None,
    embodiment: EmbodimentOpt = None,
    device: DeviceOpt = "auto", precision: PrecisionOpt = "fp32", resume: ResumeOpt = False,
    checkpoint_every: CkptEveryOpt = None, checkpoint_minutes: CkptMinutesOpt = 10.0,
) -> None:
    """Train the BC baseline on the action-labeled episodes: frame + task -> action chunk.

    The paper's baseline learns from the labeled episodes only. `--pseudo-labeler RUN/labeler` adds the
    action-free episodes labeled by a Flow2Action labeler (VPT's recipe, not the paper's baseline).

    Example:
        sofdata train-bc --store data/mw.zarr --out runs/bc --preset tiny --steps 1500
    """
    from sofdata.policy.bc import bc_preset
    from sofdata.policy.train import train_bc

    run = train_bc(store, out, bc_preset(preset, shift=shift, **_sizes(dim=dim, vision_width=vision_width)),
                   steps=steps, seed=seed, device=device, resume=resume, precision=precision,
                   checkpoint=cadence(checkpoint_every, checkpoint_minutes), on_log=log_printer(["train_mse", "val_mse"]),
                   pseudo_labeler=pseudo_labeler, embodiment=embodiment)
    pseudo = run.report.get("pseudo_labeled_episodes")
    console.print(f"bc trained{f' (with {pseudo} pseudo-labeled episodes)' if pseudo is not None else ''}: "
                  f"val MSE {run.report.get('val_mse', 0):.4f} -> {out}")
