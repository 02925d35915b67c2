"""`sofdata train-tokenizer`, `sofdata tokenize`, `sofdata skills report`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sofdata.cli.common import (
    DeviceOpt,
    DryRunOpt,
    OverwriteOpt,
    SkillsVersionOpt,
    StoreOpt,
    choose_product,
    console,
    handle_errors,
    print_errors,
    print_warnings,
    progress,
)

TokenizerPresetOpt = Annotated[str, typer.Option(help="paper | cpu | tiny (minutes on 2 CPU cores).")]
PresetOpt = Annotated[str, typer.Option(help="paper | tiny (minutes on 2 CPU cores).")]
StepsOpt = Annotated[int, typer.Option(help="Optimizer steps.", min=1, max=100_000_000)]
EpochsOpt = Annotated[float | None, typer.Option(help="Train for E passes over the samples instead of --steps.", min=0.001)]
EmbodimentOpt = Annotated[str | None, typer.Option(
    help="Train on the episodes of this arm only (the robot an episode records, e.g. Panda); comma-separated "
         "for several. The tokenizer and the skill policy read no actions and default to every arm; Flow2Action "
         "and BC learn actions: where the labeled episodes come from several arms this choice is required.")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last checkpoint.")]
CkptEveryOpt = Annotated[int | None, typer.Option(
    "--checkpoint-every", help="Checkpoint every N steps (default: about 10 per run).", min=1)]
CkptMinutesOpt = Annotated[float, typer.Option(
    "--checkpoint-minutes", help="Also checkpoint when this many minutes passed since the last one.",
    min=0.001, max=10000.0)]
PrecisionOpt = Annotated[str, typer.Option(help="fp32 | bf16 (autocast; 1.5-2x faster on recent CPUs).")]


def cadence(every: int | None, minutes: float):
    from sofdata.train.trainer import Cadence

    return Cadence(steps=every, minutes=minutes)


def log_printer(names: list[str]):
    def on_log(row: dict) -> None:
        parts = [f"step {row['step']}"]
        for k in names:
            if k in row and row[k] not in ("", None):
                parts.append(f"{k} {float(row[k]):.4g}")
        console.print("  ".join(parts))

    return on_log


@handle_errors
def train_tokenizer_cmd(
    store: StoreOpt,
    out: Annotated[Path, typer.Option(help="Run directory (checkpoint, metrics.csv, curves.png, report.json).")],
    flow: Annotated[str | None, typer.Option(help="Flow version (optional when the store holds one).")] = None,
    preset: TokenizerPresetOpt = "paper",
    steps: StepsOpt = 1000,
    epochs: EpochsOpt = None,
    resolution: Annotated[int | None, typer.Option(help="Flow working resolution RxR (preset default).", min=8, max=1024)] = None,
    horizon: Annotated[int | None, typer.Option(help="Skill block size H (flow steps per segment).", min=1, max=1024)] = None,
    downsample: Annotated[int | None, typer.Option(help="Flow steps per skill token: 1, 2, 4 (the paper's), 8 or 16; "
                                                   "H / downsample tokens per segment.", min=1, max=16)] = None,
    causal_decode: Annotated[bool, typer.Option(
        "--causal-decode/--full-decode",
        help="Decoder reads, for plan step t, only the codes of its own and earlier blocks (j <= t / downsample): "
             "the first steps of a plan, executed before replanning, then do not depend on its last codes. "
             "--full-decode: every code.")] = False,
    codebook: Annotated[int | None, typer.Option(
        help="Nominal FSQ codebook size, with QueST's levels: 16, 64, 256 (8x6x5 = 240 codes), 512, 1024 "
             "(8x5x5x5 = 1000 codes, the paper's and the default), 2048, 4096.", min=16, max=4096)] = None,
    seed: Annotated[int, typer.Option(help="Seed of init, split and batches.", min=0)] = 0,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = "fp32",
    resume: ResumeOpt = False,
    checkpoint_every: CkptEveryOpt = None,
    checkpoint_minutes: CkptMinutesOpt = 10.0,
    embodiment: EmbodimentOpt = None,
) -> None:
    """Train the FSQ skill autoencoder (paper stage 1) on flow segments of a store.

    Learns skill tokens from the store's flow (one flow version, `--flow`, optional when the store holds
    one). The run folder gets the checkpoint, metrics.csv and curves.png; its report gives the code
    usage, the code perplexity and the skill perplexity and warns when the codebook collapsed.
    Checkpoints every `--checkpoint-every` steps; `--resume` continues from the last one with the same
    final weights as an uninterrupted run.

    Example:
        sofdata train-tokenizer --store data/ros.zarr --out runs/tok --preset tiny --steps 1500 --causal-decode
    """
    from sofdata.skills.model import codebook_levels
    from sofdata.skills.model import preset as make_preset
    from sofdata.skills.train import train_tokenizer

    overrides = {k: v for k, v in {"resolution": resolution, "horizon": horizon, "downsample": downsample}.items() if v}
    if codebook is not None:
        overrides["fsq_levels"] = codebook_levels(codebook)
    cfg = make_preset(preset, **overrides, causal_decode=causal_decode)
    flow = choose_product(store, "flow", flow)
    run = train_tokenizer(store, out, cfg, flow=flow, steps=steps, epochs=epochs, seed=seed, device=device,
                          resume=resume, precision=precision, checkpoint=cadence(checkpoint_every, checkpoint_minutes),
                          embodiment=embodiment,
                          on_log=log_printer(["train_l1_px", "val_l1_px", "val_zero_l1_px", "val_mean_l1_px",
                                              "val_code_usage", "val_perplexity"]))
    r = run.report
    console.print(f"tokenizer trained: {r['steps']} steps in {r['seconds']:.0f} s; val L1 {r.get('val_l1_px', 0):.4f} px "
                  f"(zero-flow {r.get('val_zero_l1_px', 0):.4f}, mean-flow {r.get('val_mean_l1_px', 0):.4f}); "
                  f"codes used {r.get('val_code_usage', 0):.1%} of {r['vocab_size']}, "
                  f"perplexity {r.get('val_perplexity', 0):.1f} -> {out}")
    print_warnings(r.get("warnings", []))


@handle_errors
def tokenize_cmd(
    store: StoreOpt,
    tokenizer: Annotated[Path, typer.Option(help="train-tokenizer run directory.")],
    stride: Annotated[int, typer.Option(help="A segment starts every s flow steps.", min=1, max=10000)] = 1,
    name: Annotated[str | None, typer.Option(help="Skill version name (default fsq-<checkpoint hash>).")] = None,
    device: DeviceOpt = "auto",
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
) -> None:
    """Encode every episode's flow into skill tokens, stored as a skill version with its lineage.

    Incremental: episodes this skill version already holds are skipped; a run that commits nothing
    registers no version. Works with a flow tokenizer (`train-tokenizer`) or a pixel one
    (`train-pixel-tokenizer`).

    Example:
        sofdata tokenize --store data/ros.zarr --tokenizer runs/tok
    """
    from sofdata.skills.tokenize import run_tokenize

    with progress() as bar:
        task = bar.add_task("episodes", total=None)

        def on_plan(version, n_todo, n_all):
            console.print(f"skill version [bold]{version}[/]: {n_todo} to encode, {n_all - n_todo} done")
            bar.update(task, total=n_todo)

        def on_episode(eid, err):
            bar.advance(task)
            if err:
                print_errors([err])

        report = run_tokenize(store, tokenizer, stride=stride, name=name, device=device, overwrite=overwrite,
                              dry_run=dry_run, on_plan=on_plan, on_episode=on_episode)
    console.print(f"{report.version}: {len(report.computed)} episode(s) encoded ({report.segments} segments), "
                  f"{len(report.skipped)} already done")
    if report.errors:
        raise typer.Exit(1)


skills_app = typer.Typer(help="Look at learned skills.", no_args_is_help=True)


@skills_app.command("report")
@handle_errors
def report_cmd(
    store: StoreOpt,
    out: Annotated[Path, typer.Option(help="Folder for codebook_usage.png, gallery.png, token_progress.png, "
                                           "skills_report.json.")],
    skills: SkillsVersionOpt = None,
    groups: Annotated[int, typer.Option(help="K-means groups.", min=1, max=4096)] = 16,
    bins: Annotated[int, typer.Option(help="Normalised-time bins of the cross-arm token agreement.",
                                      min=1, max=10000)] = 20,
) -> None:
    """Codebook usage histogram, K-means over code embeddings, a gallery of decoded flow plans and, for a
    store of several arms, the skill-token progress of each task across the arms.

    Writes codebook_usage.png, gallery.png and skills_report.json into `--out`: how often each code is
    used, K-means groups of the code embeddings (`--groups`) and the flow plans the tokenizer decodes
    for them. Where the episodes come from two or more embodiments, token_progress.png plots, for each
    task two arms share, every episode's skill tokens (code index) over normalised time, one colour per
    arm; the JSON's token_progress holds the sequences and the fraction of `--bins` time bins whose
    token is the same across arms, beside that fraction expected by chance (otherwise it says why there
    is no figure).

    Example:
        sofdata skills report --store data/ros.zarr --out report/
    """
    from sofdata.skills.report import skills_report

    summary = skills_report(store, out, skills=choose_product(store, "skills", skills), groups=groups,
                            progress_bins=bins)
    console.print(f"{summary['skills']}: {summary['codes_used']}/{summary['vocab']} codes used over "
                  f"{summary['segments']} segments, {summary['groups']} groups -> {out}")
    tp = summary["token_progress"]
    if tp["figure"]:
        console.print("token progress: " + "; ".join(
            f"{task} on {', '.join(t['arms'])}: agreement {t['agreement']:.2f} (chance {t['chance']:.2f})"
            for task, t in tp["tasks"].items()) + f" -> {out / tp['figure']}")
    else:
        console.print(f"token progress: no figure: {tp['reason']}")
