"""`sofdata bench ...`: measured throughput figures (printed, never asserted)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from sofdata.cli.common import JsonOpt, handle_errors, out
from sofdata.store.frames import parse_hw

app = typer.Typer(help="Measure throughput: flow estimators and stage, MetaWorld source, scale-out.",
                  no_args_is_help=True)


def _load(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.1f}"


@app.command("flow")
@handle_errors
def bench_flow_cmd(
    estimator: Annotated[str, typer.Option(help="dis | farneback | neuflow.")] = "dis",
    size: Annotated[str, typer.Option(help="Frame size HxW.")] = "128x128",
    batch: Annotated[int, typer.Option(help="Pairs per estimator call.", min=1, max=4096)] = 32,
    preset: Annotated[str | None, typer.Option(help="dis preset.")] = None,
    weights: Annotated[str | None, typer.Option(help="neuflow weights file.")] = None,
    device: Annotated[str, typer.Option(help="neuflow device.")] = "auto",
    precision: Annotated[str, typer.Option(help="neuflow precision fp32 | fp16 | bf16.")] = "fp32",
    backend: Annotated[str | None, typer.Option(help="neuflow backend: torch | onnxruntime.")] = None,
    flow_encoding: Annotated[str, typer.Option(help="fixed16 | float16.")] = "fixed16",
    seconds: Annotated[float, typer.Option(help="Target duration of each stage run.", min=0.01, max=3600.0)] = 5.0,
    repeats: Annotated[int, typer.Option(help="Interleaved rounds; medians are printed.", min=1, max=100)] = 3,
    as_json: JsonOpt = False,
) -> None:
    """Bare estimator (one thread and all threads; batched model on a GPU), store work alone (read +
    write without estimation) and the stage store to store, in one run; which ceiling applies.

    A benchmark of this machine, not a test: prints a table (`--json` for machines). On CPU estimators
    the estimator and the store work share the cores, so the bound printed beside them is 1 / (1/bare +
    1/store work).

    Example:
        sofdata bench flow --estimator dis --size 128x160 --seconds 10
    """
    from sofdata.bench.flow_bench import bench_flow
    from sofdata.flow import estimator_options

    opts = estimator_options(estimator, preset, weights, device, precision, backend=backend)
    r = bench_flow(estimator, parse_hw(size), batch, seconds=seconds, repeats=repeats, encoding=flow_encoding,
                   options=opts)
    doc = r.as_dict()
    if as_json:
        out.print_json(json.dumps(doc))
        return
    rates = doc["pairs_per_s"]
    out.print(f"flow bench {estimator} {r.options} {size} batch {batch} {flow_encoding}, {r.cores} cores"
              f"{' + GPU' if r.gpu else ''}, median of {repeats} interleaved rounds, {r.pairs} pairs per stage run "
              f"(load average {_load(r.load_before)} -> {_load(r.load_after)})")
    labels = {"bare_one": "bare estimator, 1 thread", "bare_all": "bare batched model" if r.gpu else
              f"bare estimator, all {r.cores} threads", "store_alone": "store work alone (no estimation)",
              "stage": "stage store to store"}
    for key, label in labels.items():
        if key in rates:
            out.print(f"  {label:<36} {rates[key]:8.1f} pairs/s   ({' '.join(f'{x:.0f}' for x in doc['runs'][key])})")
    out.print(f"  ceiling that applies: {doc['ceiling']} ({doc['ceiling_pairs_per_s']:.1f} pairs/s); "
              f"stage / ceiling = {doc['stage_over_ceiling']:.2f}, stage / bare = {doc['stage_over_bare']:.2f}")
    if doc["shared_cpu_pairs_per_s"]:
        out.print(f"  estimation and store work share the cores: perfect overlap gives "
                  f"{doc['shared_cpu_pairs_per_s']:.1f} pairs/s; stage / that = {doc['stage_over_shared_cpu']:.2f}")
    out.print(f"  peak RSS {r.peak_rss_mb:.0f} MB")


@app.command("neuflow-cpu")
@handle_errors
def bench_neuflow_cpu_cmd(
    weights: Annotated[str, typer.Option(help="NeuFlow v2 weights file.")],
    size: Annotated[str, typer.Option(help="Frame size HxW.")] = "128x128",
    batch: Annotated[int, typer.Option(help="Pairs per call.", min=1, max=4096)] = 1,
    threads: Annotated[int | None, typer.Option(help="CPU threads for both (default: torch's).", min=1, max=1024)] = None,
    repeats: Annotated[int, typer.Option(help="Interleaved repeats; medians are compared.", min=1, max=100)] = 7,
    as_json: JsonOpt = False,
) -> None:
    """NeuFlow on the CPU: eager torch vs ONNX Runtime (same weights, same frames), and their difference.

    Needs the NeuFlow v2 weights (`--weights`) and `pip install 'sofdata[onnx]'`; prints both backends'
    rates and the largest flow difference between them.

    Example:
        sofdata bench neuflow-cpu --weights ~/.cache/sofdata/weights/neuflow_mixed.pth --size 128x160
    """
    from sofdata.bench.flow_bench import bench_neuflow_backends

    r = bench_neuflow_backends(weights, parse_hw(size), batch, repeats, threads)
    doc = {"size": size, "batch": batch, "threads": threads, "max_abs_diff_px": r.max_abs_diff_px,
           "ms_per_batch": {k: round(r.median(k) * 1e3, 1) for k in r.seconds},
           "runs_ms": {k: [round(x * 1e3, 1) for x in v] for k, v in r.seconds.items()},
           "onnxruntime_speedup": round(r.speedup, 3)}
    if as_json:
        out.print_json(json.dumps(doc))
        return
    out.print(f"neuflow CPU {size} batch {batch} threads {threads or 'default'}: eager torch "
              f"{doc['ms_per_batch']['torch']:.0f} ms, onnxruntime {doc['ms_per_batch']['onnxruntime']:.0f} ms per batch "
              f"(medians of {repeats}): {r.speedup:.2f}x; max |difference| {r.max_abs_diff_px:.2e} px")


@app.command("metaworld")
@handle_errors
def bench_metaworld_cmd(
    tasks: Annotated[str, typer.Option(help="Comma-separated tasks.")] = "door-open,drawer-open",
    episodes: Annotated[int, typer.Option(help="Episodes per task.", min=1, max=10000)] = 5,
    size: Annotated[int, typer.Option(help="Frame size.", min=16, max=4096)] = 128,
) -> None:
    """Episodes/s and frames/s of the MetaWorld source (simulate, render, store), one process.

    A benchmark of this machine, not a test: it times the source that `sofdata ingest metaworld` runs
    (needs the sim extra).

    Example:
        sofdata bench metaworld --tasks door-open --episodes 2 --size 64
    """
    from sofdata.bench.metaworld_bench import bench_metaworld

    r = bench_metaworld([t for t in tasks.split(",") if t], episodes, size)
    out.print(f"metaworld bench {len(r.tasks)} task(s) x {episodes} at {size}px: {r.episodes} episodes, "
              f"{r.frames} frames in {r.seconds:.1f} s = {r.episodes_per_s:.2f} episodes/s, "
              f"{r.frames_per_s:.0f} frames/s; 9 tasks x 60 episodes would take "
              f"~{540 / r.episodes_per_s / 60:.1f} min")


@app.command("libero-sim")
@handle_errors
def bench_libero_sim_cmd(
    task: Annotated[str, typer.Option(help="LIBERO task (as LIBERO spells it).")] = "put_the_bowl_on_the_stove",
    suite: Annotated[str, typer.Option(help="LIBERO suite.")] = "libero_goal",
    size: Annotated[int, typer.Option(help="Frame size.", min=16, max=1024)] = 64,
    frames: Annotated[int, typer.Option(help="Frames timed per variant and round.", min=1, max=10000)] = 20,
    steps: Annotated[int, typer.Option(help="Control steps timed per loop and round.", min=1, max=10000)] = 20,
    rounds: Annotated[int, typer.Option(help="Interleaved rounds; medians are printed.", min=1, max=100)] = 3,
    episode: Annotated[bool, typer.Option(help="Also generate one scripted episode both ways.")] = True,
    libero_assets: Annotated[Path | None, typer.Option(help="LIBERO scene assets folder.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Where a LIBERO step and frame spend their time: robosuite's step vs ours, each render quality
    and lever (ms a frame, pixel difference to the official image), one scripted episode generated
    the baseline way (robosuite step, official render) and the fast way (our step, lean render).

    A benchmark of this machine, not a test (needs the libero extra).

    Example:
        sofdata bench libero-sim --size 64 --rounds 2
    """
    from sofdata.bench.libero_sim_bench import bench_libero_sim

    r = bench_libero_sim(task, suite, size, frames=frames, steps=steps, rounds=rounds, episode=episode,
                         assets=libero_assets, on_progress=None if as_json else out.print)
    doc = r.as_dict()
    if as_json:
        out.print_json(json.dumps(doc))
        return
    out.print(f"render {size}x{size}: official / lean = {doc['render_speedup']}x, fast / lean = "
              f"{doc['render_speedup_vs_fast']}x; control step robosuite / ours = {doc['step_speedup']}x; "
              f"scripted episode baseline / fast = {doc['episode_speedup']}x")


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
    local Dask cluster of --workers processes; medians of interleaved repeats and their ratios.

    Checks that the outputs are bit-identical and prints beside the rates the machine's own ceilings
    (bare DIS, and the store work alone, in N processes over one) and the CPU steal of a virtual
    machine.

    Example:
        sofdata bench scale --workers 2 --episodes 8
    """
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
    labels = {"one_core": "in-process, one core (pinned)", "in_process": "in-process (default threads)",
              "cluster": f"{r.workers} Dask workers"}
    for mode, label in labels.items():
        table.add_row(label, f"{r.median(mode):.2f}", f"{r.pairs_per_s(mode):.0f}",
                      " ".join(f"{t:.2f}" for t in r.times[mode]))
    out.print(table)
    out.print(f"cluster start {r.cluster_start_s:.1f} s (once per command, not in the times above)")
    out.print(f"{r.workers} workers vs in-process on one core: {r.speedup_per_core:.2f}x; "
              f"vs in-process default: {r.speedup:.2f}x")
    out.print(f"machine ceilings, {r.workers} processes at once vs one alone: compute (bare DIS) {r.ceiling:.2f}x "
              f"({' '.join(f'{a:.0f}/{b:.0f}' for a, b in zip(r.bare_all, r.bare_one))} pairs/s), memory (store work "
              f"without the estimator) {r.io_ceiling:.2f}x")
    ceiling = min(r.ceiling, r.io_ceiling)
    out.print(f"Dask figure: {r.workers} workers = {r.speedup_per_core:.2f}x one core = "
              f"{r.cluster_over_ceiling:.2f} of the machine's measured {r.workers}-process ceiling ({ceiling:.2f}x), "
              f"and {r.speedup:.2f}x in-process (default threads)")
    if r.steal is not None:
        out.print(f"CPU time taken by the hypervisor (steal) during the run: {r.steal:.1%}")


@app.command("verify")
@handle_errors
def bench_verify_cmd(
    store: Annotated[str | None, typer.Option("--store", "-s", help="Store to measure (default: a synthetic one).")]
    = None,
    episodes: Annotated[int, typer.Option(min=1, help="Synthetic store: episodes.")] = 8,
    frames: Annotated[int, typer.Option(min=2, help="Synthetic store: frames per episode.")] = 256,
    size: Annotated[int, typer.Option(min=8, help="Synthetic store: frame size.")] = 128,
    as_json: JsonOpt = False,
) -> None:
    """MB/s of `sofdata verify` vs reading the same arrays without checks and through the checked accessors.

    Without `--store` it builds a synthetic store first; prints the rates (`--json` for machines).

    Example:
        sofdata bench verify --episodes 4
    """
    from sofdata.bench.verify_bench import bench_verify

    r = bench_verify(store, episodes=episodes, frames=frames, size=size)
    doc = {"stored_mb": round(r.stored_mb, 1), "verify_mb_s": round(r.verify_mb_s, 1),
           "plain_read_mb_s": round(r.plain_read_mb_s, 1), "checked_read_mb_s": round(r.checked_read_mb_s, 1),
           "no_crc_read_mb_s": round(r.no_crc_read_mb_s, 1),
           "verify_over_plain_read": round(r.verify_over_plain, 2)}
    if as_json:
        out.print_json(json.dumps(doc))
    else:
        out.print(f"verify bench ({r.stored_mb:.1f} MB stored): verify {r.verify_mb_s:.0f} MB/s, plain read "
                  f"{r.plain_read_mb_s:.0f} MB/s (ratio {r.verify_over_plain:.2f}), checked read "
                  f"{r.checked_read_mb_s:.0f} MB/s; a twin store without crc32c reads at {r.no_crc_read_mb_s:.0f} MB/s")
@app.command("store")
@handle_errors
def bench_store_cmd(
    cache_mb: Annotated[float, typer.Option(help="Memory budget: the training loader's cache.", min=1.0)] = 100.0,
    ratio: Annotated[float, typer.Option(help="Source JPEG bytes generated, as a multiple of the budget.", min=0.01)] = 20.0,
    frames: Annotated[int, typer.Option(help="Frames per trajectory (480x640 JPEG).", min=2, max=10000)] = 40,
    quality: Annotated[int, typer.Option(help="JPEG quality of the synthetic source.", min=1, max=100)] = 90,
    flow_size: Annotated[str, typer.Option(help="Flow working size HxW.")] = "128x160",
    steps: Annotated[int, typer.Option(help="Tokenizer steps on the big store.", min=1)] = 200,
    small_episodes: Annotated[int, typer.Option(help="Trajectories in the small store.", min=2)] = 8,
    small_steps: Annotated[int, typer.Option(help="Tokenizer steps per timing on the small store.", min=1)] = 75,
    small_repeats: Annotated[int, typer.Option(help="Interleaved in-memory/streamed timings (best kept).", min=1, max=100)] = 1,
    read_frames: Annotated[int, typer.Option(help="Random frame reads timed.", min=1)] = 300,
    workdir: Annotated[Path | None, typer.Option(help="Where to build the data (default: a temp folder).")] = None,
    keep: Annotated[bool, typer.Option("--keep", help="Keep the generated data and stores.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """BridgeData-like JPEG trajectories >= RATIO x the memory budget: ingest, DIS flow, streamed tokenizer
    training without and with frame proxies; store vs source bytes, peak RSS per stage, steps/s streamed vs in
    memory, random reads.

    Measures training from a store larger than the loader's cache (`--cache-mb`), with and without frame
    proxies; takes minutes and writes its stores under `--workdir`.

    Example:
        sofdata bench store --cache-mb 25
    """
    from sofdata.bench.store_bench import bench_store

    r = bench_store(cache_mb=cache_mb, ratio=ratio, frames_per_traj=frames, quality=quality,
                    flow_size=parse_hw(flow_size) or (128, 160), steps=steps, small_episodes=small_episodes,
                    small_steps=small_steps, small_repeats=small_repeats, read_frames=read_frames, workdir=workdir, keep=keep,
                    on_progress=None if as_json else out.print)
    d = r.as_dict()
    if as_json:
        out.print_json(json.dumps(d, default=float))
        return
    mb = 2**20
    out.print(f"dataset: {r.trajectories} trajectories, {r.frames} frames 480x640, source JPEG "
              f"{r.source_bytes / mb:.0f} MB = {d['dataset_over_budget']:.1f}x the {cache_mb:.0f} MB budget "
              f"(decoded {r.decoded_bytes / mb:.0f} MB)")
    out.print(f"store: frames {r.frame_store_bytes / mb:.0f} MB = {d['store_frames_over_source']:.3f}x source; "
              f"flow {r.flow_size} {d['flow_bytes_per_pair'] / 1024:.1f} KiB/pair; whole store "
              f"{r.store_bytes / mb:.0f} MB = {d['store_over_source']:.3f}x source")
    out.print(f"small store ({r.small_frames} frames): raw (lossless Blosc) codec "
              f"{d['raw_store_over_source_small']:.2f}x source, source codec "
              f"{r.small_source_store_bytes / max(1, r.small_source_bytes):.3f}x")
    for name, fig in r.stages.items():
        peak = f"{fig.peak_rss_mb:.0f} MB" if fig.peak_rss_mb is not None else "n/a"
        out.print(f"  {name:21s} {fig.seconds:7.1f} s   peak RSS {peak} (at start {fig.rss_start_mb or 0:.0f} MB)")
    out.print(f"tokenizer, big store, streamed: {r.train_stream_steps_per_s:.2f} steps/s ({r.train_steps} steps) = "
              f"{d.get('train_big_stream_over_memory', 0):.3f}x in memory on the small store")
    out.print(f"streamed loader alone, big store (no model; what it can feed a GPU): {r.loader_alone_steps_per_s:.2f} "
              f"batches/s = {d.get('loader_alone_over_memory_training', 0):.3f}x the in-memory training rate")
    out.print(f"with proxies at {r.proxy_size} (`sofdata proxies`, {r.proxy_store_bytes / mb:.1f} MB; whole store "
              f"{d['store_with_proxies_over_source']:.3f}x source): tokenizer streamed "
              f"{r.train_stream_proxies_steps_per_s:.2f} steps/s = {d.get('train_big_stream_proxies_over_memory', 0):.3f}x "
              f"in memory; loader alone {r.loader_alone_proxies_steps_per_s:.2f} batches/s = "
              f"{d.get('loader_alone_proxies_over_memory_training', 0):.3f}x")
    out.print(f"tokenizer, small store: streamed {r.small_train.get('stream', 0):.2f} steps/s, in memory "
              f"{r.small_train.get('memory', 0):.2f} steps/s, ratio {d.get('train_stream_over_memory', 0):.3f}")
    out.print(f"random frame reads, one core ({r.read_frames} frames, interleaved; frames/s by summed wall time, "
              f"by median wall time per frame, by CPU time of the reading thread):")
    for key, label in (("bare_imdecode", "bare cv2.imdecode"), ("store_source", "store (source codec)"),
                       ("store_raw", "store (raw codec)")):
        out.print(f"  {label:22s} {r.reads[key]:7.0f} {r.reads_median[key]:7.0f} {r.reads_cpu[key]:7.0f}")
    out.print(f"  store (source) / bare: {d['read_source_over_bare']:.3f} wall, {d['read_source_over_bare_median']:.3f} "
              f"median, {d['read_source_over_bare_cpu']:.3f} CPU; store (raw) / bare: {d['read_raw_over_bare']:.3f} wall")


@app.command("rlds")
@handle_errors
def bench_rlds_cmd(
    episodes: Annotated[int, typer.Option(help="Records (episodes) in the synthetic dataset.", min=2, max=100000)] = 24,
    steps: Annotated[int, typer.Option(help="Steps (frames) per episode.", min=2, max=100000)] = 40,
    size: Annotated[int, typer.Option(help="Camera frame size (square JPEG).", min=16, max=4096)] = 256,
    shards: Annotated[int, typer.Option(help="TFRecord shards.", min=1, max=1024)] = 4,
    workers: Annotated[int, typer.Option(help="Workers of the parallel runs.", min=2, max=1024)] = 2,
    repeats: Annotated[int, typer.Option(help="Interleaved repeats; medians are compared.", min=1, max=100)] = 3,
    blur: Annotated[float, typer.Option(help="Blur (Gaussian sigma, pixels) of the synthetic frames: less blur, "
                                        "more detail, larger JPEGs that take longer to decode.", min=0.3,
                                        max=50.0)] = 3.0,
    compare_layouts: Annotated[bool, typer.Option("--compare-layouts", help="Also ingest with one file per frame "
                                                  "(the layout before packing), interleaved.")] = False,
    workdir: Annotated[Path | None, typer.Option("--dir", help="Where the dataset and stores are written (the "
                                                              "disk you will ingest to; default: temp folder).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Frames/s of `ingest rlds --frame-codec source` vs a bare loop that reads the same records (CRCs
    checked), parses the Examples and decodes the same JPEGs: on one core, and with --workers workers.

    A benchmark of this machine, not a test: it writes a synthetic RLDS dataset of --episodes records
    in --shards TFRecord shards, times both, and prints a table (`--json` for machines).

    Example:
        sofdata bench rlds --episodes 24 --workers 2
    """
    from sofdata.bench.rlds_bench import bench_rlds

    r = bench_rlds(episodes, steps, size, shards, workers, repeats, workdir, compare_layouts=compare_layouts,
                   blur=blur)
    if as_json:
        out.print_json(json.dumps(r.as_dict()))
        return
    load = f", load average {min(r.loads):.1f}-{max(r.loads):.1f} on {r.cpus} CPUs" if r.loads else ""
    out.print(f"rlds bench: {r.episodes} episodes, {r.frames} frames of {r.size}x{r.size} JPEG "
              f"({r.jpeg_bytes / 1000:.1f} kB each), median of {repeats}{load}")
    for mode, label in (("bare_one_core", "bare loop, one core"), ("reader_one_core", "rlds reader, no store, one core"),
                        ("ingest_one_core", "ingest rlds, one core"),
                        ("bare_workers", f"bare loop, {r.workers} processes"),
                        ("ingest_workers", f"ingest rlds, {r.workers} Dask workers"),
                        ("ingest_one_core_files", "ingest, one file per frame, one core"),
                        ("ingest_workers_files", f"ingest, one file per frame, {r.workers} workers")):
        if mode not in r.times:
            continue
        cpu = f", CPU {' '.join(f'{t:.2f}' for t in r.cpu[mode])} s" if mode in r.cpu else ""
        out.print(f"  {label:32s} {r.fps(mode):8.0f} frames/s  (runs {' '.join(f'{t:.2f}' for t in r.times[mode])} s{cpu})")
    out.print(f"reader / bare: {r.ratio('reader_one_core', 'bare_one_core'):.2f} on one core (no store); per CPU "
              f"second: reader {r.cpu_ratio('reader_one_core', 'bare_one_core'):.2f}, ingest "
              f"{r.cpu_ratio('ingest_one_core', 'bare_one_core'):.2f}")
    out.print(f"ingest / bare: {r.ratio('ingest_one_core', 'bare_one_core'):.2f} on one core, "
              f"{r.ratio('ingest_workers', 'bare_workers'):.2f} with {r.workers} workers "
              f"(cluster start {r.cluster_start_s:.1f} s, not in the times)")
    if "ingest_one_core_files" in r.times:
        out.print(f"packed / one file per frame: {r.ratio('ingest_one_core', 'ingest_one_core_files'):.2f} on one core, "
                  f"{r.ratio('ingest_workers', 'ingest_workers_files'):.2f} with {r.workers} workers; one file per "
                  f"frame / bare: {r.ratio('ingest_one_core_files', 'bare_one_core'):.2f} on one core, "
                  f"{r.ratio('ingest_workers_files', 'bare_workers'):.2f} with {r.workers} workers")


@app.command("scale-episodes")
@handle_errors
def bench_scale_episodes_cmd(
    episodes: Annotated[int, typer.Option(help="Tiny episodes in the store (1000; 10000 and 100000 take long).",
                                          min=2, max=1_000_000)] = 1000,
    frames: Annotated[int, typer.Option(help="Frames per episode (JPEG).", min=2, max=1000)] = 10,
    size: Annotated[int, typer.Option(help="Frame size (square).", min=16, max=512)] = 32,
    profile: Annotated[bool, typer.Option("--profile", help="Add each stage's top functions (cProfile).")] = False,
    top: Annotated[int, typer.Option(help="Functions listed per stage with --profile.", min=1, max=200)] = 12,
    compare_index: Annotated[bool, typer.Option("--compare-index", help="Then time every stage on fresh stores "
                                                "with the episode index off, on (checked) and trusted, interleaved "
                                                "(best of --repeats).")] = False,
    repeats: Annotated[int, typer.Option(help="Interleaved repeats of --compare-index / --compare-layouts.",
                                         min=1, max=20)] = 2,
    compare_layouts: Annotated[bool, typer.Option("--compare-layouts", help="Then time ingest, its rerun, inspect, "
                                                  "verify and reading every frame with one file per frame and with "
                                                  "packed frames, interleaved (best of --repeats).")] = False,
    workdir: Annotated[Path | None, typer.Option(help="Where to build the data (default: a temp folder).")] = None,
    keep: Annotated[bool, typer.Option("--keep", help="Keep the generated data and store.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """A store of many tiny episodes: per stage (ingest, flow, their reruns with nothing to do, inspect, status,
    verify, the streamed loader's start-up) the time and file operations per episode, and files per episode.

    The per-episode constants of the layout, not pixel work: compare runs at 1k and 10k episodes to see how
    each stage grows.

    Example:
        sofdata bench scale-episodes --episodes 1000 --profile
    """
    from sofdata.bench.scale_episodes import bench_scale_episodes

    r = bench_scale_episodes(episodes=episodes, frames=frames, size=size, profile=profile, top=top,
                             compare_index=compare_index, repeats=repeats, compare_layouts=compare_layouts,
                             workdir=workdir, keep=keep, on_progress=None if as_json else out.print)
    if as_json:
        out.print_json(json.dumps(r.as_dict(), default=float))
        return
    out.print(f"{r.episodes} episodes of {r.frames} frames {r.size}x{r.size}: {r.store_files} files "
              f"({r.store_files / r.episodes:.1f} per episode; by part {r.files_by_part}), "
              f"{r.store_bytes / 2**20:.1f} MB")
    out.print(f"{'stage':14s} {'seconds':>9s} {'ms/episode':>11s} {'file ops/ep':>12s} {'files/ep':>9s}  file ops",
              markup=False, highlight=False)
    for name, row in r.stages.items():
        files = f"{row.files_per_episode:.1f}" if row.files_per_episode is not None else "-"
        ops = ", ".join(f"{k} {v / r.episodes:.1f}" for k, v in sorted(row.file_ops.items()))
        out.print(f"{name:14s} {row.seconds:9.2f} {row.ms_per_episode:11.2f} {row.file_ops_per_episode:12.1f} "
                  f"{files:>9s}  {ops}", markup=False, highlight=False)
    for name, ab in r.index_ab.items():
        off, on, trust = ab["off"], ab["on"], ab["trust"]
        out.print(f"{name:14s} episode index off {off['ms_per_episode']:8.3f} ms/ep {off['file_ops_per_episode']:6.1f} "
                  f"ops/ep; on {on['ms_per_episode']:8.3f} ms/ep {on['file_ops_per_episode']:6.1f} ops/ep "
                  f"({ab['off_over_on']:.2f}x); trust {trust['ms_per_episode']:8.3f} ms/ep "
                  f"{trust['file_ops_per_episode']:6.1f} ops/ep ({ab['off_over_trust']:.2f}x)",
                  markup=False, highlight=False)
    for name, row in r.stages.items():
        if row.profile:
            out.print(f"profile of {name}:", markup=False, highlight=False)
            for line in row.profile:
                out.print(f"  {line}", markup=False, highlight=False)
