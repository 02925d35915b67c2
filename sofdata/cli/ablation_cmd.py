"""`sofdata train-pixel-tokenizer`, `sofdata train-skill2action`, `sofdata train-idm`: the paper's ablations."""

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
    print_warnings,
)
from sofdata.cli.policy_cmd import OutOpt, SeedOpt
from sofdata.cli.skills_cmd import (
    CkptEveryOpt,
    CkptMinutesOpt,
    PrecisionOpt,
    PresetOpt,
    ResumeOpt,
    StepsOpt,
    cadence,
    log_printer,
)


@handle_errors
def train_pixel_tokenizer_cmd(
    store: StoreOpt, out: OutOpt, preset: PresetOpt = "paper", steps: StepsOpt = 1000,
    resolution: Annotated[int | None, typer.Option(help="Frame working resolution RxR (preset default).", min=8, max=1024)] = None,
    horizon: Annotated[int | None, typer.Option(help="Skill block size H (future frames per segment).", min=1, max=1024)] = None,
    pixel_input: Annotated[str, typer.Option(help="What the encoder reads: frames (the future frames) | delta "
                                             "(the future frames minus the first).")] = "frames",
    seed: SeedOpt = 0, device: DeviceOpt = "auto", precision: PrecisionOpt = "fp32", resume: ResumeOpt = False,
    checkpoint_every: CkptEveryOpt = None, checkpoint_minutes: CkptMinutesOpt = 10.0,
) -> None:
    """Ablation: train the skill autoencoder on next-frame pixels instead of flow (then `sofdata tokenize`).

    Skills from next-frame pixels need no flow and work on any source; `sofdata tokenize --tokenizer
    RUN` encodes with it and `sofdata train-idm` maps its skills to actions (the paper's pixel-skills
    ablation).

    Example:
        sofdata train-pixel-tokenizer --store data/mw.zarr --out runs/ptok --preset tiny
    """
    from sofdata.skills.model import preset as make_preset
    from sofdata.skills.pixels import train_pixel_tokenizer

    cfg = make_preset(preset, **{k: v for k, v in {"resolution": resolution, "horizon": horizon}.items() if v})
    run = train_pixel_tokenizer(store, out, cfg, steps=steps, seed=seed, device=device, resume=resume,
                                encoder_input=pixel_input,
                                precision=precision, checkpoint=cadence(checkpoint_every, checkpoint_minutes),
                                on_log=log_printer(["train_l1", "val_l1", "val_copy_l1", "val_code_usage"]))
    r = run.report
    console.print(f"pixel tokenizer trained: {r['steps']} steps in {r['seconds']:.0f} s; val L1 {r.get('val_l1', 0):.2f} "
                  f"levels (copy-first-frame {r.get('val_copy_l1', 0):.2f}); codes used {r.get('val_code_usage', 0):.1%} "
                  f"of {r['vocab_size']} -> {out}")
    print_warnings(r.get("warnings", []))


@handle_errors
def train_skill2action_cmd(
    store: StoreOpt, out: OutOpt, skills: SkillsVersionOpt = None,
    head: Annotated[str, typer.Option(help="fc (MLP over the tokens) | transformer (decoder conditioned on the frame).")] = "transformer",
    inputs: Annotated[str, typer.Option(help="tokens: the store's skill tokens of each segment; policy: --policy-run's "
                                        "greedy tokens for its first frame.")] = "tokens",
    policy_run: Annotated[Path | None, typer.Option(help="Skill policy run (for --inputs policy).")] = None,
    preset: PresetOpt = "paper", steps: StepsOpt = 1000, seed: SeedOpt = 0,
    device: DeviceOpt = "auto", precision: PrecisionOpt = "fp32", resume: ResumeOpt = False,
    checkpoint_every: CkptEveryOpt = None, checkpoint_minutes: CkptMinutesOpt = 10.0,
) -> None:
    """Ablation: Skill2Action, skill tokens straight to an action chunk (no flow), on the labeled episodes.

    The paper's Skill2Action ablation: an FC or transformer head (`--head`) reads the skill tokens and
    predicts the action chunk, with no flow plan in between. Evaluate it with `sofdata evaluate --policy
    s2a`.

    Example:
        sofdata train-skill2action --store data/mw.zarr --out runs/s2a --head fc --preset tiny
    """
    from sofdata.policy.skill2action import s2a_preset, train_skill2action

    skills = choose_product(store, "skills", skills)
    run = train_skill2action(store, out, s2a_preset(preset, head=head, inputs=inputs), skills=skills,
                             policy_run=policy_run, steps=steps, seed=seed, device=device, resume=resume,
                             precision=precision, checkpoint=cadence(checkpoint_every, checkpoint_minutes),
                             on_log=log_printer(["train_mse", "val_mse", "val_zero_mse"]))
    r = run.report
    console.print(f"skill2action ({head}) trained on {r['labeled_episodes']} labeled episodes: val MSE "
                  f"{r.get('val_mse', 0):.4f} (zero-action {r.get('val_zero_mse', 0):.4f}) -> {out}")


@handle_errors
def train_idm_cmd(
    store: StoreOpt, out: OutOpt,
    tokenizer: Annotated[Path, typer.Option(help="train-pixel-tokenizer run: its resolution (and, --inputs recon, its reconstructions).")],
    inputs: Annotated[str, typer.Option(help="recon: pairs of the tokenizer's reconstructed frames, what closed loop "
                                        "reads; frames: the episodes' own consecutive frames.")] = "recon",
    preset: PresetOpt = "paper", steps: StepsOpt = 1000, seed: SeedOpt = 0,
    device: DeviceOpt = "auto", precision: PrecisionOpt = "fp32", resume: ResumeOpt = False,
    checkpoint_every: CkptEveryOpt = None, checkpoint_minutes: CkptMinutesOpt = 10.0,
) -> None:
    """Ablation: the inverse-dynamics model of pixel skills, (frame, next frame) -> action.

    With `train-pixel-tokenizer`, the pixel-skills ablation; evaluate it with `sofdata evaluate --policy
    pixels --idm RUN`.

    Example:
        sofdata train-idm --store data/mw.zarr --tokenizer runs/ptok --out runs/idm --preset tiny
    """
    from sofdata.policy.idm import idm_preset, train_idm

    run = train_idm(store, out, idm_preset(preset, inputs=inputs), tokenizer=tokenizer, steps=steps, seed=seed,
                    device=device, resume=resume, precision=precision,
                    checkpoint=cadence(checkpoint_every, checkpoint_minutes),
                    on_log=log_printer(["train_mse", "val_mse", "val_zero_mse"]))
    r = run.report
    console.print(f"idm trained on {r['labeled_episodes']} labeled episodes: val MSE {r.get('val_mse', 0):.4f} "
                  f"(zero-action {r.get('val_zero_mse', 0):.4f}) -> {out}")
