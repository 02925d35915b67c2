"""`sofdata flow` and `sofdata viz flow`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sofdata.cli.common import (
    DeviceOpt,
    DryRunOpt,
    OverwriteOpt,
    SchedulerOpt,
    StoreArg,
    StoreOpt,
    WorkersOpt,
    choose_product,
    console,
    handle_errors,
    print_errors,
    progress,
)
from sofdata.store.frames import parse_hw


@handle_errors
def flow(
    store: StoreOpt,
    estimator: Annotated[str, typer.Option(help="dis | farneback | neuflow | auto (neuflow with a GPU and weights, else dis).")] = "auto",
    preset: Annotated[str | None, typer.Option(help="dis preset: ultrafast | fast | medium.")] = None,
    weights: Annotated[Path | None, typer.Option(help="NeuFlow v2 checkpoint (default ~/.cache/sofdata/weights/neuflow_mixed.pth).")] = None,
    device: DeviceOpt = "auto",
    precision: Annotated[str, typer.Option(help="neuflow: fp32 | fp16 | bf16.")] = "fp32",
    channels_last: Annotated[bool, typer.Option("--channels-last", help="neuflow: channels-last memory format.")] = False,
    backend: Annotated[str | None, typer.Option(help="neuflow: torch (eager, the reference) | onnxruntime (CPU, "
                                                     "same weights exported to ONNX; pip install 'sofdata[onnx]').")] = None,
    size: Annotated[str | None, typer.Option(help="Resize frames to HxW before estimation.")] = None,
    stride: Annotated[int, typer.Option(help="Flow between frames t and t+k, every k frames.", min=1, max=10000)] = 1,
    gap: Annotated[int | None, typer.Option(help="Frames between the two frames of a pair (default: the stride); "
                                            "--gap k --stride 1: a flow per frame spanning k frames.",
                                            min=1, max=10000)] = None,
    gap_seconds: Annotated[float | None, typer.Option(help="The gap as a time: round(s * fps) frames per episode.",
                                                      min=0.0001, max=3600.0)] = None,
    batch: Annotated[int | None, typer.Option(help="Pairs per estimator call.", min=1, max=4096)] = None,
    flow_encoding: Annotated[str, typer.Option(help="fixed16 (int16, 1/64 px steps, <= 0.0078 px off, +-512 px) "
                                                    "| float16 (the encoding of earlier versions).")] = "fixed16",
    name: Annotated[str | None, typer.Option(help="Version name (default from estimator and parameters).")] = None,
    episodes: Annotated[str | None, typer.Option(help="Comma-separated episode ids (default: all).")] = None,
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """Forward optical flow between consecutive frames of every episode, stored as a named version.

    Incremental: episodes whose flow for this version is complete are skipped; an
    interrupted run resumes where it stopped. Several versions live side by side.

    Example:
        sofdata flow --store data/ros.zarr --estimator dis --size 128x160
        sofdata flow --store data/mw.zarr --estimator dis --gap-seconds 0.05 --workers 2
    """
    from sofdata.flow.stage import FlowConfig, frame_pairs, run_flow

    config = FlowConfig.from_options(estimator, preset=preset, weights=weights, device=device, precision=precision,
                                     channels_last=channels_last, size_hw=parse_hw(size), stride=stride, batch=batch,
                                     gap=gap, gap_seconds=gap_seconds, encoding=flow_encoding, backend=backend)
    est_name = config.estimator
    ids = [e for e in episodes.split(",") if e] if episodes else None
    with progress() as bar:
        ep_task = bar.add_task("episodes", total=None)
        pair_task = bar.add_task("pairs", total=None)

        def on_plan(version, todo, all_eps):
            console.print(f"flow version [bold]{version}[/] ({est_name}): {len(todo)} to compute, "
                          f"{len(all_eps) - len(todo)} done")
            bar.update(ep_task, total=len(todo))
            bar.update(pair_task, total=sum(len(frame_pairs(e.num_frames, stride, config.gap_for(e))) for e in todo))

        def on_episode(eid, error):
            bar.advance(ep_task)
            if error:
                print_errors([error])

        report = run_flow(store, config, name=name, episodes=ids, overwrite=overwrite, dry_run=dry_run,
                          on_plan=on_plan, on_episode=on_episode, on_pairs=lambda n: bar.advance(pair_task, n),
                          workers=workers, scheduler=scheduler)
    if dry_run:
        for eid in report.computed:
            console.print(f"to compute  {eid}")
        return
    rate = report.pairs / report.seconds if report.seconds else 0.0
    console.print(f"{report.version}: {len(report.computed)} episode(s) computed ({report.pairs} pairs, "
                  f"{rate:.1f} pairs/s), {len(report.skipped)} already done"
                  + (f", [red]{len(report.errors)} error(s)[/]" if report.errors else ""))
    if report.errors:
        raise typer.Exit(1)


viz_app = typer.Typer(help="Pictures of what is in a store.", no_args_is_help=True)


@viz_app.command("flow")
@handle_errors
def viz_flow(
    store: StoreArg,
    episode: Annotated[str, typer.Option(help="Episode id (see `sofdata inspect`).")],
    out: Annotated[Path, typer.Option(help="Output .png (one field) or .mp4/.gif (all fields).")],
    flow_name: Annotated[str | None, typer.Option("--flow", help="Flow version (optional with one).")] = None,
) -> None:
    """Frame | colour-wheel flow | arrow overlay, for one episode.

    One PNG: each frame beside its flow as a colour wheel (hue the direction, saturation the magnitude)
    and as arrows drawn over the frame.

    Example:
        sofdata viz flow data/ros.zarr --episode EPISODE_ID --out flow.png
    """
    from sofdata.flow.viz import write_episode_viz
    from sofdata.store import open_store

    flow_name = choose_product(store, "flow", flow_name)
    ep = open_store(store).episode(episode)
    path = write_episode_viz(ep.frames(), ep.flow(flow_name), ep.flow_index(flow_name), out, fps=ep.fps or 10)
    console.print(f"wrote {path}")
