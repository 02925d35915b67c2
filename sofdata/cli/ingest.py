"""`sofdata ingest <format> ...`: read recordings into a store."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from sofdata.cli.common import (
    DryRunOpt,
    OverwriteOpt,
    SchedulerOpt,
    StoreOpt,
    WorkersOpt,
    console,
    handle_errors,
    print_errors,
    print_warnings,
    progress,
)
from sofdata.ingest.stage import IngestOptions, IngestReport, UnitResult, ingest, parse_hw

app = typer.Typer(
    help="Read recordings (HDF5, videos, bags, MCAP, BridgeData, MetaWorld, LIBERO, robosuite) into a store. "
    "Reruns only add what is new; bad files are reported and skipped.",
    no_args_is_help=True,
)

PathsArg = Annotated[list[Path], typer.Argument(help="Files or folders (searched recursively).")]
ResizeOpt = Annotated[str | None, typer.Option("--resize", help="Resize frames to HxW, e.g. 128x128.")]
FrameCodecOpt = Annotated[str, typer.Option(
    "--frame-codec", help="How frames are stored: source (keep the source's JPEG/PNG bytes; JPEG q95 for lossy "
    "video; raw otherwise), raw (lossless Blosc), png (lossless), jpeg[:QUALITY] (lossy, default 95).")]
MaxPixelsOpt = Annotated[str | None, typer.Option(
    "--max-frame-pixels", help="Refuse frames larger than this, read from the image or video header before any "
    "decode (a pixel count or HxW; default 4096x4096 = 16.8 Mpx): a file claiming more is one error line, the "
    "rest of the batch goes on.")]


def run_ingest(
    source: str, paths: list[Path], store: Path, source_options: dict[str, Any], *,
    resize: str | None, overwrite: bool, dry_run: bool,
    workers: int | None = None, scheduler: str | None = None, frame_codec: str = "source",
    max_frame_pixels: str | None = None,
) -> IngestReport:
    from sofdata.sources.images import parse_pixels

    options = IngestOptions(resize_hw=parse_hw(resize), overwrite=overwrite, frame_codec=frame_codec,
                            max_frame_pixels=parse_pixels(max_frame_pixels) if max_frame_pixels else None)
    with progress() as bar:
        units_task = bar.add_task("files", total=None)
        frames_task = bar.add_task("frames", total=None)

        def on_units(units: list) -> None:
            bar.update(units_task, total=len(units))

        def on_unit(res: UnitResult) -> None:
            bar.advance(units_task)
            print_errors(res.errors)
            print_warnings(res.warnings)

        report = ingest(
            source, paths, store, source_options=source_options, options=options, dry_run=dry_run,
            on_units=on_units, on_unit=on_unit, on_frames=lambda n: bar.advance(frames_task, n),
            workers=workers, scheduler=scheduler,
        )
    if dry_run:
        for res in report.units:
            state = "done (skip)" if res.unit_skipped else "to ingest"
            console.print(f"{state:12s} {res.unit.path}")
        print_errors(report.errors)
    else:
        n_skip_units = sum(r.unit_skipped for r in report.units)
        console.print(
            f"{store}: {len(report.written)} episode(s) written ({report.frames} frames), "
            f"{len(report.skipped)} already present"
            + (f" ({len(report.raced)} committed meanwhile by another process)" if report.raced else "")
            + (f" ({n_skip_units} file(s) unchanged)" if n_skip_units else "")
            + (f", [red]{len(report.errors)} error(s)[/]" if report.errors else "")
        )
    if report.errors:
        raise typer.Exit(1)
    return report


@app.command("libero")
@handle_errors
def libero_cmd(
    paths: PathsArg,
    store: StoreOpt,
    camera: Annotated[str | None, typer.Option(help="obs/<camera> image key (default agentview_rgb).")] = None,
    fps: Annotated[float | None, typer.Option(help="Frame rate of the demos (default 20).", min=0.001, max=10000.0)] = None,
    resize: ResizeOpt = None,
    frame_codec: FrameCodecOpt = "source",
    max_frame_pixels: MaxPixelsOpt = None,
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """LIBERO / robomimic HDF5 files: one episode per data/demo_<i>, actions and low-dim obs kept.

    Language comes from problem_info or the file name; images stored upside down
    (macros_image_convention = opengl) are flipped upright and the flip is recorded.

    Example:
        sofdata ingest libero /data/libero_goal --store data/libero-goal.zarr --resize 128x128
    """
    run_ingest("libero", paths, store, {"camera": camera, "fps": fps}, resize=resize, frame_codec=frame_codec,
               overwrite=overwrite, dry_run=dry_run, workers=workers, scheduler=scheduler,
               max_frame_pixels=max_frame_pixels)


@app.command("video")
@handle_errors
def video_cmd(
    paths: PathsArg,
    store: StoreOpt,
    language: Annotated[str, typer.Option(help="Instruction stored with every video.")] = "",
    fps: Annotated[float | None, typer.Option(help="Resample to this frame rate.", min=0.001, max=10000.0)] = None,
    resize: ResizeOpt = None,
    frame_codec: FrameCodecOpt = "source",
    max_frame_pixels: MaxPixelsOpt = None,
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """Plain videos (mp4, avi, webm, mkv, mov) or folders of them: one episode per file.

    Timestamps come from the container; `--language` gives every episode its instruction, `--fps`
    resamples. Frames decoded from lossy video are stored as JPEG q95 by default (`--frame-codec`).

    Example:
        sofdata ingest video clips/ --store data/clips.zarr --language "open the drawer" --resize 128x128
    """
    run_ingest("video", paths, store, {"language": language, "fps": fps}, resize=resize, frame_codec=frame_codec,
               overwrite=overwrite, dry_run=dry_run, workers=workers, scheduler=scheduler,
               max_frame_pixels=max_frame_pixels)


@app.command("metaworld")
@handle_errors
def metaworld_cmd(
    store: StoreOpt,
    tasks: Annotated[str, typer.Option(help="Comma-separated tasks (default: the paper's 9 MT9 tasks).")] = "",
    episodes: Annotated[int, typer.Option(help="Successful episodes per task.", min=1, max=100000)] = 10,
    camera: Annotated[str, typer.Option(help="corner, corner2-4, topview, behindGripper, gripperPOV.")] = "corner",
    size: Annotated[int, typer.Option(help="Square frame size in pixels.", min=16, max=4096)] = 128,
    seed: Annotated[int, typer.Option(help="Seed of the MT1 goals and the resets.", min=0)] = 0,
    labeled: Annotated[int, typer.Option(help="Episodes per task kept action-labeled (the paper's D_act).", min=0)] = 0,
    keep_failures: Annotated[bool, typer.Option("--keep-failures", help="Also keep unsuccessful episodes.")] = False,
    action_noise: Annotated[float, typer.Option(
        help="Std of Gaussian noise added to the expert's actions (in [-1, 1]) before they are applied: videos "
             "that drift and show the expert's corrections (DART-style). 0: the plain expert.", min=0.0, max=2.0)] = 0.0,
    frame_codec: FrameCodecOpt = "source",
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """Scripted-expert demonstrations rendered offscreen in MetaWorld (the built-in sample data).

    Successful episodes only (simulated state-only first, then rendered). Actions of
    the unlabeled episodes are kept apart, for evaluation only.

    Example:
        sofdata ingest metaworld --store data/mw.zarr --tasks door-open,drawer-open --episodes 10 --labeled 4 --size 64
    """
    opts = {"tasks": [t for t in tasks.split(",") if t] or None, "episodes": episodes, "camera": camera,
            "size": size, "seed": seed, "labeled": labeled, "keep_failures": keep_failures,
            "action_noise": action_noise}
    run_ingest("metaworld", [], store, opts, resize=None, frame_codec=frame_codec, overwrite=overwrite,
               dry_run=dry_run,
               workers=workers, scheduler=scheduler)


@app.command("libero-sim")
@handle_errors
def libero_sim_cmd(
    store: StoreOpt,
    suite: Annotated[str, typer.Option(help="LIBERO suite (scripted plans exist for libero_goal).")] = "libero_goal",
    tasks: Annotated[str, typer.Option(help="Comma-separated tasks as LIBERO spells them (default: every scripted one).")] = "",
    episodes: Annotated[int, typer.Option(help="Successful episodes per task.", min=1, max=100000)] = 10,
    labeled: Annotated[int, typer.Option(help="Episodes per task kept action-labeled (the paper's D_act).", min=0)] = 0,
    size: Annotated[int, typer.Option(help="Square agentview frame size in pixels.", min=16, max=1024)] = 128,
    seed: Annotated[int, typer.Option(help="Seed of the random placements (never the suite's init states).", min=0)] = 0,
    eye_in_hand: Annotated[bool, typer.Option("--eye-in-hand", help="Also render the wrist camera into the HDF5 files.")] = False,
    hdf5_dir: Annotated[Path | None, typer.Option(
        help="Where the LIBERO-layout HDF5 files are written (default: <store name>-hdf5 beside the store).")] = None,
    libero_assets: Annotated[Path | None, typer.Option(
        help="LIBERO scene assets folder (default $SOFDATA_LIBERO_ASSETS, else the asset wheels).")] = None,
    render: Annotated[str, typer.Option(
        help="official | fast (no mirror reflections: half the CPU rendering time) | lean (also visual "
             "meshes simplified below a pixel, 2x2 supersampled: ~1/10 of official's time at 64 px); evaluate "
             "with the same --libero-render.")] = "official",
    frame_codec: FrameCodecOpt = "source",
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """Scripted LIBERO demonstrations (extra sofdata[libero]), written as LIBERO HDF5 files, then ingested.

    Successful episodes only: simulated state-only first, then rendered from the recorded states. The
    files go through the same reader as downloaded LIBERO files. Actions of the unlabeled episodes are
    kept apart, for evaluation only.

    Example:
        sofdata ingest libero-sim --store data/lg.zarr --suite libero_goal --episodes 30 --labeled 10 --size 64 --render fast
    """
    hdf5 = hdf5_dir or store.parent / f"{store.name.removesuffix('.zarr')}-hdf5"
    opts = {"hdf5_dir": str(hdf5), "suite": suite, "tasks": [t for t in tasks.split(",") if t] or None,
            "episodes": episodes, "labeled": labeled, "size": size, "seed": seed, "eye_in_hand": eye_in_hand,
            "assets": str(libero_assets) if libero_assets else None, "render": render}
    run_ingest("libero-sim", [], store, opts, resize=None, frame_codec=frame_codec, overwrite=overwrite,
               dry_run=dry_run, workers=workers, scheduler=scheduler)


@app.command("robosuite-sim")
@handle_errors
def robosuite_sim_cmd(
    store: StoreOpt,
    robot: Annotated[str, typer.Option(help="Comma-separated robosuite arms: Panda, Sawyer, IIWA, UR5e, Jaco, Kinova3 "
                                            "(one unit per arm and task; each episode records its arm).")] = "Panda",
    tasks: Annotated[str, typer.Option(help="Comma-separated robosuite tasks (default: Lift, Stack, PickPlaceCan, "
                                            "NutAssemblyRound, NutAssemblySquare: >= 80% scripted success on "
                                            "both Panda and Sawyer; also PickPlaceMilk, PickPlaceBread, "
                                            "PickPlaceCereal).")] = "",
    episodes: Annotated[int, typer.Option(help="Successful episodes per arm and task.", min=1, max=100000)] = 10,
    labeled: Annotated[int, typer.Option(help="Episodes per arm and task kept action-labeled (the paper's D_act).",
                                         min=0)] = 0,
    size: Annotated[int, typer.Option(help="Square frame size in pixels.", min=16, max=1024)] = 64,
    seed: Annotated[int, typer.Option(help="Seed of the placements and resets.", min=0)] = 0,
    camera: Annotated[str, typer.Option(help="Third-person camera: agentview, frontview, sideview, birdview.")] = "agentview",
    frame_codec: FrameCodecOpt = "source",
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """Scripted robosuite demonstrations on one or several arms (robosuite 1.4 comes with sofdata[libero]).

    The same operational-space plan (OSC_POSE deltas at 20 Hz) drives every arm. Successful episodes
    only: simulated state-only first, then rendered from the recorded states. Each episode records its
    embodiment (robot, action space and dimension, control frequency) in extra.embodiment. Actions of
    the unlabeled episodes are kept apart, for evaluation only.

    Example:
        sofdata ingest robosuite-sim --store data/rs.zarr --robot Panda,Sawyer --tasks Lift,Stack --episodes 20 --labeled 5
    """
    opts = {"robots": [r for r in robot.split(",") if r], "tasks": [t for t in tasks.split(",") if t] or None,
            "episodes": episodes, "labeled": labeled, "size": size, "seed": seed, "camera": camera}
    run_ingest("robosuite-sim", [], store, opts, resize=None, frame_codec=frame_codec, overwrite=overwrite,
               dry_run=dry_run, workers=workers, scheduler=scheduler)


ImageTopicOpt = Annotated[str | None, typer.Option(help="Image topic; without it the image topics are listed "
                                                        "(and the only one is used).")]
ActionTopicOpt = Annotated[str | None, typer.Option(help="Twist / JointState / Float32MultiArray topic, "
                                                         "aligned to frames by nearest timestamp.")]
LanguageOpt = Annotated[str, typer.Option(help="Instruction stored with every episode.")]
FpsOpt = Annotated[float | None, typer.Option(help="Resample frames to this rate (first frame at or after each tick).", min=0.001, max=10000.0)]
class CorruptFrame(str, Enum):
    fail = "fail"
    skip = "skip"


CorruptFrameOpt = Annotated[CorruptFrame, typer.Option(
    "--on-corrupt-frame", case_sensitive=False,
    help="A truncated or damaged JPEG/PNG frame: fail its episode (one line) or skip the frame (a warning, "
         "recorded in extra.skipped_frames).")]
GapOpt = Annotated[float | None, typer.Option("--split-gap-s", help="Start a new episode where frames are more than S seconds apart.", min=0.0)]


def _recording_cmd(kind: str, paths, store, image_topic, action_topic, language, fps, split_gap_s, resize,
                   overwrite, dry_run, workers, scheduler, frame_codec, on_corrupt_frame: str = "fail",
                   max_frame_pixels: str | None = None) -> None:
    opts = {"image_topic": image_topic, "action_topic": action_topic, "language": language, "fps": fps,
            "split_gap_s": split_gap_s, "on_corrupt_frame": CorruptFrame(on_corrupt_frame).value}
    run_ingest(kind, paths, store, opts, resize=resize, frame_codec=frame_codec, overwrite=overwrite, dry_run=dry_run,
               workers=workers, scheduler=scheduler, max_frame_pixels=max_frame_pixels)


@app.command("rosbag")
@handle_errors
def rosbag_cmd(
    paths: PathsArg, store: StoreOpt, image_topic: ImageTopicOpt = None, action_topic: ActionTopicOpt = None,
    language: LanguageOpt = "", fps: FpsOpt = None, split_gap_s: GapOpt = None, resize: ResizeOpt = None,
    frame_codec: FrameCodecOpt = "source",
    overwrite: OverwriteOpt = False, dry_run: DryRunOpt = False, workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None, on_corrupt_frame: CorruptFrameOpt = CorruptFrame.fail,
    max_frame_pixels: MaxPixelsOpt = None,
) -> None:
    """ROS 1 .bag files, ROS 2 bag folders (sqlite3 or mcap storage) and bare .mcap files (rosbags).

    Frames are stored as RGB whatever the encoding; timestamps come from the header stamp
    (else the log time; which one is recorded). A truncated or damaged frame fails its episode
    (--on-corrupt-frame skip drops it instead, recorded and reported).

    Example:
        sofdata ingest rosbag bags/ --store data/ros.zarr --image-topic /camera/color/image_raw --fps 10
    """
    _recording_cmd("rosbag", paths, store, image_topic, action_topic, language, fps, split_gap_s, resize,
                   overwrite, dry_run, workers, scheduler, frame_codec, on_corrupt_frame, max_frame_pixels)


@app.command("mcap")
@handle_errors
def mcap_cmd(
    paths: PathsArg, store: StoreOpt, image_topic: ImageTopicOpt = None, action_topic: ActionTopicOpt = None,
    language: LanguageOpt = "", fps: FpsOpt = None, split_gap_s: GapOpt = None, resize: ResizeOpt = None,
    frame_codec: FrameCodecOpt = "source",
    overwrite: OverwriteOpt = False, dry_run: DryRunOpt = False, workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None, on_corrupt_frame: CorruptFrameOpt = CorruptFrame.fail,
    max_frame_pixels: MaxPixelsOpt = None,
) -> None:
    """MCAP files (mcap library): ROS 2 CDR channels and Foxglove CompressedImage / RawImage (JSON, protobuf).

    Frames are stored as RGB; timestamps come from the header stamp (else the log time). Without
    `--image-topic` the image topics are listed (and the only one is used); `--split-gap-s` starts a new
    episode where the recording pauses. A damaged frame fails its episode unless `--on-corrupt-frame
    skip`.

    Example:
        sofdata ingest mcap rec.mcap --store data/rec.zarr --image-topic /camera/image_raw
    """
    _recording_cmd("mcap", paths, store, image_topic, action_topic, language, fps, split_gap_s, resize,
                   overwrite, dry_run, workers, scheduler, frame_codec, on_corrupt_frame, max_frame_pixels)


@app.command("bridge")
@handle_errors
def bridge_cmd(
    paths: Annotated[list[Path], typer.Argument(help="BridgeData V2 raw roots / trajectory folders, or out.npy files.")],
    store: StoreOpt,
    camera: Annotated[str, typer.Option(help="Camera folder / key: images0..images3.")] = "images0",
    fps: Annotated[float | None, typer.Option(help="Frame rate when obs_dict has no time stamps (default 5).", min=0.001, max=10000.0)] = None,
    resize: ResizeOpt = None,
    frame_codec: FrameCodecOpt = "source",
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    on_corrupt_frame: CorruptFrameOpt = CorruptFrame.fail,
    max_frame_pixels: MaxPixelsOpt = None,
) -> None:
    """BridgeData V2: raw traj<j> folders (JPEGs + pickles) and the preprocessed out.npy layout.

    Pickles are read with a restricted unpickler (numpy arrays, scalars, dtypes and containers only;
    see docs/concepts/security.md). A truncated or damaged JPEG fails its trajectory (--on-corrupt-frame skip drops it).

    Example:
        sofdata ingest bridge /data/bridge_raw --store data/bridge.zarr --camera images0 --resize 128x160
    """
    run_ingest("bridge", paths, store, {"camera": camera, "fps": fps, "on_corrupt_frame": CorruptFrame(on_corrupt_frame).value},
               resize=resize, frame_codec=frame_codec, overwrite=overwrite,
               dry_run=dry_run, workers=workers, scheduler=scheduler, max_frame_pixels=max_frame_pixels)


@app.command("lerobot")
@handle_errors
def lerobot_cmd(
    paths: Annotated[list[Path], typer.Argument(help="Local LeRobot dataset folders (v2.1 or v3.0 layout).")],
    store: StoreOpt,
    camera: Annotated[str | None, typer.Option(help="Video feature, e.g. observation.images.top.")] = None,
    resize: ResizeOpt = None,
    frame_codec: FrameCodecOpt = "source",
    max_frame_pixels: MaxPixelsOpt = None,
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """LeRobot datasets: parquet rows + mp4 frames decoded by timestamp; tasks become language.

    The unit of work is one dataset folder: --workers spreads several datasets over processes.

    Example:
        sofdata ingest lerobot ds/ --store data/lr.zarr
    """
    run_ingest("lerobot", paths, store, {"camera": camera}, resize=resize, frame_codec=frame_codec, overwrite=overwrite, dry_run=dry_run,
               workers=workers, scheduler=scheduler, max_frame_pixels=max_frame_pixels)


@app.command("rlds")
@handle_errors
def rlds_cmd(
    paths: Annotated[list[Path], typer.Argument(help="TFDS dataset folders (<name>/<version>/, <name>/ or a folder of "
                                                     "datasets), e.g. ~/tensorflow_datasets/bridge_dataset/1.0.0.")],
    store: Annotated[Path | None, typer.Option("--store", "-s", help="Store to write (required unless --list).")] = None,
    split: Annotated[str, typer.Option(help="TFDS split: train, val, test, ...")] = "train",
    camera: Annotated[str | None, typer.Option(help="Image feature flow uses, e.g. image_0 or observation/wrist_image "
                                                    "(default: the layout's, else observation/image).")] = None,
    cameras: Annotated[str, typer.Option(help="main: the flow camera only; all: every other camera too, as companion "
                                              "episodes <episode>.<camera>.")] = "main",
    action: Annotated[str | None, typer.Option(help="Step feature holding the actions (default action; a dict is "
                                                    "flattened, RT-1 order first).")] = None,
    layout: Annotated[str, typer.Option(help="auto | bridge | droid | fractal | openx (default camera, fps, "
                                             "instruction feature).")] = "auto",
    fps: Annotated[float | None, typer.Option(help="Control rate (RLDS records none; default per layout: bridge 5, "
                                                   "droid 15, fractal 3, other 10).", min=0.001, max=10000.0)] = None,
    list_features: Annotated[bool, typer.Option("--list", help="Print each dataset's splits, cameras and features; "
                                                               "ingest nothing.")] = False,
    resize: ResizeOpt = None,
    frame_codec: FrameCodecOpt = "source",
    max_frame_pixels: MaxPixelsOpt = None,
    overwrite: OverwriteOpt = False,
    dry_run: DryRunOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    on_corrupt_frame: CorruptFrameOpt = CorruptFrame.fail,
) -> None:
    """RLDS / TFDS datasets (Open X-Embodiment, DROID, BridgeData V2 RLDS, RT-1 fractal) without TensorFlow.

    One episode per record; each (shard, record) is one unit of work, so reruns read only what is
    missing and --workers spreads the records. CRCs are checked; a damaged record, shard or image is
    one line naming shard, record and feature, and the rest lands. See docs/tutorials/rlds.md.

    Example:
        sofdata ingest rlds /data/bridge_dataset/1.0.0 --store data/bridge-rlds.zarr
    """
    from sofdata.cli.common import out
    from sofdata.errors import ConfigError
    from sofdata.sources import get_source

    opts = {"split": split, "camera": camera, "fps": fps, "cameras": cameras, "action": action, "layout": layout,
            "on_corrupt_frame": CorruptFrame(on_corrupt_frame).value}
    if list_features:
        source = get_source("rlds", **opts)
        for p in paths:
            for line in source.describe(p):
                out.print(line, markup=False, highlight=False)
        return
    if store is None:
        raise ConfigError("--store is required (or --list to see the datasets' features)")
    run_ingest("rlds", paths, store, opts, resize=resize, frame_codec=frame_codec, overwrite=overwrite,
               dry_run=dry_run, workers=workers, scheduler=scheduler, max_frame_pixels=max_frame_pixels)
