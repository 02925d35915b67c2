"""`sofdata export hf`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sofdata.cli.common import (
    SkillsVersionOpt,
    StoreOpt,
    choose_product,
    console,
    handle_errors,
    print_errors,
)

app = typer.Typer(help="Share datasets (Hugging Face datasets, LeRobot v3.0).", no_args_is_help=True)


@app.command("hf")
@handle_errors
def export_hf_cmd(
    store: StoreOpt,
    out: Annotated[Path, typer.Option(help="Output folder (datasets.load_from_disk reads it).")],
    skills: SkillsVersionOpt = None,
    flow: Annotated[str | None, typer.Option(help="Also export this flow version's segments.")] = None,
    flow_size: Annotated[int, typer.Option(help="Resolution RxR of exported flow segments.", min=4, max=1024)] = 32,
    with_frames: Annotated[bool, typer.Option("--with-frames", help="Include each segment's first frame.")] = False,
) -> None:
    """One row per skill segment (codes, language, task; optionally frame, flow, actions), with a dataset card.

    Writes a Hugging Face `datasets` DatasetDict to `--out` (needs the hf extra); `--flow`,
    `--with-frames` add the segment's flow and frames.

    Example:
        sofdata export hf --store data/ros.zarr --out hf/ --with-frames
    """
    from sofdata.export.hf import export_hf

    errors: list[str] = []
    counts = export_hf(store, out, skills=choose_product(store, "skills", skills), flow=flow, with_frames=with_frames,
                       flow_size=flow_size, errors=errors)
    print_errors(errors)
    console.print(f"exported {', '.join(f'{k}: {v} rows' for k, v in counts.items())} -> {out}"
                  + (f", [red]{len(errors)} episode(s) left out[/]" if errors else ""))
    if errors:
        raise typer.Exit(1)


@app.command("lerobot")
@handle_errors
def export_lerobot_cmd(
    store: StoreOpt,
    out: Annotated[Path, typer.Option(help="Dataset folder (LeRobot v3.0); rerunning appends new episodes.")],
    flow: Annotated[str | None, typer.Option(help="Add this flow version (colour video + raw field).")] = None,
    skills: Annotated[str | None, typer.Option(help="Add this skill version (per-frame token ids).")] = None,
    fps: Annotated[float | None, typer.Option(help="Dataset rate; episodes off its grid are resampled.", min=0.001, max=10000.0)] = None,
    episodes: Annotated[list[str] | None, typer.Option("--episodes", help="Only these episode ids (repeat or comma-separate).")] = None,
    flow_size: Annotated[int | None, typer.Option(help="Resolution RxR of the raw flow feature (default 32).", min=4, max=1024)] = None,
    codec: Annotated[str | None, typer.Option(help="Video codec: h264 (default) or av1 (SVT-AV1).")] = None,
    file_size_mb: Annotated[float, typer.Option(help="Start new data/video files past this size.", min=0.01)] = 100.0,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Delete an earlier export at --out first.")] = False,
    timing: Annotated[str, typer.Option(help="auto: one dataset frame per source frame where every frame fits its "
                                        "own 1/fps slot (true times in sofdata.timestamp), else nearest-frame "
                                        "resampling; resample: always resample to the grid.")] = "auto",
    action_free: Annotated[str, typer.Option(help="Episodes without actions: separate (a second dataset "
                                             "OUT-action-free), placeholder (in OUT, zero actions and "
                                             "sofdata.has_action false) or skip.")] = "separate",
    pix_fmt: Annotated[str | None, typer.Option(help="yuv420p (default, as LeRobot and browsers) or yuv444p "
                                                "(full colour resolution: a few dB more as LeRobot decodes it).")] = None,
) -> None:
    """A LeRobot v3.0 dataset: frames as mp4, actions, states, tasks; optionally flow and skill tokens.

    Frames become `observation.images.<camera>`, actions `action`, the main state `observation.state` (others
    `observation.<key>`), the language the task. `--flow` adds the flow as a colour-wheel video and the raw
    field, `--skills` the token ids of the segment starting at each frame. With `--timing auto` an episode
    whose frames each fit their own 1/fps slot keeps every frame; others are resampled to the `--fps` grid.
    Action-free episodes go to OUT-action-free (`--action-free`). Rerunning appends only episodes not yet
    exported; `sofdata ingest lerobot` reads the result back.

    Example:
        sofdata export lerobot --store data/ros.zarr --out ds/ --flow FLOW_VERSION --skills SKILL_VERSION
    """
    from sofdata.cli.common import print_errors, print_warnings, progress
    from sofdata.export.lerobot import LeRobotExportConfig, export_lerobot
    from sofdata.export.lerobot_meta import ACT_CHUNK

    ids = [i for e in episodes for i in e.split(",") if i] if episodes else None
    config = LeRobotExportConfig(fps=fps, flow=flow, skills=skills, flow_size=flow_size, codec=codec,  # type: ignore[arg-type]
                                 file_size_mb=file_size_mb, timing=timing, action_free=action_free,
                                 pix_fmt=pix_fmt)
    with progress() as bar:
        task = bar.add_task("export lerobot", total=None)
        r = export_lerobot(store, out, config, episodes=ids, overwrite=overwrite,
                           on_episode=lambda _id, _err: bar.advance(task))
    reports = [r] + ([r.action_free] if r.action_free else [])
    for rep in reports:
        print_errors(rep.errors)
        if rep.stale:
            print_warnings([(f"{len(rep.stale)} episode(s) changed in the store since their export (kept as "
                             f"exported; --overwrite re-exports all): {', '.join(rep.stale[:5])}")])
        console.print(f"exported {len(rep.exported)} episode(s), {rep.frames} frames at {rep.fps:g} fps "
                      f"({len(rep.resampled)} resampled, {len(rep.one_to_one)} one-to-one), skipped "
                      f"{len(rep.skipped)} already exported -> {rep.out}"
                      + (" (the action-free episodes)" if rep is r.action_free else ""))
    short = [s for rep in reports for s in rep.short]
    if short:
        shortest = min(short, key=lambda s: s[1])
        console.print(f"note: {len(short)} episode(s) shorter than ACT's default chunk of {ACT_CHUNK} frames "
                      f"(shortest {shortest[0]}: {shortest[1]}); LeRobot pads their action chunks (action_is_pad), "
                      f"`lerobot-doctor gate --policy act` blocks them: lower --policy.chunk_size to train on them")
    if r.left_out:
        console.print(f"left out {len(r.left_out)} action-free episode(s) (--action-free skip)")
    off = [f for f in r.source_rates if abs(f - r.fps) > 1e-3]
    if off and fps is None:
        console.print(f"note: the episodes record {', '.join(f'{f:g}' for f in off[:4])} fps; exported at {r.fps:g} "
                      "fps (pass --fps to choose)")
    if any(rep.errors for rep in reports):
        raise typer.Exit(1)
