"""`sofdata bench ...`: measured throughput figures (printed, never asserted)."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from sofdata.cli.common import JsonOpt, handle_errors, out
from sofdata.store.frames import parse_hw

app = typer.Typer(help="Measure throughput: flow estimators and stage, MetaWorld source, scale-out.",
                  no_args_is_help=True)


@app.command("flow")
@handle_errors
def bench_flow_cmd(
    estimator: Annotated[str, typer.Option(help="dis | farneback | neuflow.")] = "dis",
    size: Annotated[str, typer.Option(help="Frame size HxW.")] = "128x128",
    batch: Annotated[int, typer.Option(help="Pairs per estimator call.", min=1, max=4096)] = 8,
    preset: Annotated[str | None, typer.Option(help="dis preset.")] = None,
    weights: Annotated[str | None, typer.Option(help="neuflow weights file.")] = None,
    device: Annotated[str, typer.Option(help="neuflow device.")] = "auto",
    precision: Annotated[str, typer.Option(help="neuflow precision fp32 | fp16 | bf16.")] = "fp32",
    seconds: Annotated[float, typer.Option(help="Target duration of each measurement.", min=0.01, max=3600.0)] = 5.0,
    as_json: JsonOpt = False,
) -> None:
    """(a) bare estimator pairs/s on in-memory frames, (b) full stage store-to-store pairs/s, their ratio."""
    from sofdata.bench.flow_bench import bench_flow
    from sofdata.flow import estimator_options

    opts = estimator_options(estimator, preset, weights, device, precision)
    hw = parse_hw(size)
    r = bench_flow(estimator, hw, batch, seconds=seconds, options=opts)
    doc = {"estimator": estimator, "options": r.options, "size": size, "batch": batch,
           "bare_pairs_per_s": round(r.bare_pairs_per_s, 2), "stage_pairs_per_s": round(r.stage_pairs_per_s, 2),
           "stage_over_bare": round(r.ratio, 3), "stage_pairs": r.pairs, "peak_rss_mb": round(r.peak_rss_mb, 1)}
    if as_json:
        out.print_json(json.dumps(doc))
    else:
        out.print(f"flow bench {estimator} {r.options} {size} batch {batch}: bare {r.bare_pairs_per_s:.1f} pairs/s, "
                  f"stage {r.stage_pairs_per_s:.1f} pairs/s ({r.pairs} pairs), ratio {r.ratio:.2f}, "
                  f"peak RSS {r.peak_rss_mb:.0f} MB")


@app.command("metaworld")
@handle_errors
def bench_metaworld_cmd(
    tasks: Annotated[str, typer.Option(help="Comma-separated tasks.")] = "door-open,drawer-open",
    episodes: Annotated[int, typer.Option(help="Episodes per task.", min=1, max=10000)] = 5,
    size: Annotated[int, typer.Option(help="Frame size.", min=16, max=4096)] = 128,
) -> None:
    """Episodes/s and frames/s of the MetaWorld source (simulate, render, store), one process."""
    from sofdata.bench.metaworld_bench import bench_metaworld

    r = bench_metaworld([t for t in tasks.split(",") if t], episodes, size)
    out.print(f"metaworld bench {len(r.tasks)} task(s) x {episodes} at {size}px: {r.episodes} episodes, "
              f"{r.frames} frames in {r.seconds:.1f} s = {r.episodes_per_s:.2f} episodes/s, "
              f"{r.frames_per_s:.0f} frames/s; 9 tasks x 60 episodes would take "
              f"~{540 / r.episodes_per_s / 60:.1f} min")


@app.command("scale")
@handle_errors
def bench_scale_cmd(
    workers: Annotated[int, typer.Option(help="Dask worker processes.", min=1, max=1024)] = 2,
    episodes: Annotated[int, typer.Option(help="Episodes in the benchmark store (64 frames each).", min=1, max=100000)] = 48,
    size: Annotated[int, typer.Option(help="Frame size.", min=16, max=4096)] = 128,
    preset: Annotated[str, typer.Option(help="dis preset.")] = "medium",
    repeats: Annotated[int, typer.Option(help="Interleaved repeats of each mode; medians are compared.", min=1, max=100)] = 3,
    as_json: JsonOpt = False,
) -> None:
    """The dis flow stage on one store: in-process with one thread, in-process (default threads) and on a
    local Dask cluster of --workers processes; medians of interleaved repeats and their ratios."""
    from rich.table import Table

    from sofdata.bench.scale_bench import bench_scale

    r = bench_scale(workers, episodes, size=size, preset=preset, repeats=repeats)
    if as_json:
        out.print_json(json.dumps(r.as_dict()))
        return
    table = Table(title=f"flow stage dis-{preset} {size}px, {r.episodes} episodes / {r.pairs} pairs, "
                        f"{r.cores} cores, median of {repeats}")
    for col in ("mode", "seconds", "pairs/s", "runs (s)"):
        table.add_column(col, justify="right" if col != "mode" else "left")
    labels = {"one_core": "in-process, 1 thread", "in_process": "in-process (default threads)",
              "cluster": f"{r.workers} Dask workers"}
    for mode, label in labels.items():
        table.add_row(label, f"{r.median(mode):.2f}", f"{r.pairs_per_s(mode):.0f}",
                      " ".join(f"{t:.2f}" for t in r.times[mode]))
    out.print(table)
    out.print(f"cluster start {r.cluster_start_s:.1f} s (once per command, not in the times above)")
    out.print(f"{r.workers} workers vs in-process 1 thread: {r.speedup_per_core:.2f}x; "
              f"vs in-process default: {r.speedup:.2f}x")
    out.print(f"machine ceilings, {r.workers} processes at once vs one alone: compute (bare DIS) {r.ceiling:.2f}x "
              f"({' '.join(f'{a:.0f}/{b:.0f}' for a, b in zip(r.bare_all, r.bare_one))} pairs/s), memory (store work "
              f"without the estimator) {r.io_ceiling:.2f}x")
    if r.steal is not None:
        out.print(f"CPU time taken by the hypervisor (steal) during the run: {r.steal:.1%}")
