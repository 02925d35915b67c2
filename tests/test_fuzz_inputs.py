"""Damaged input never ends in a traceback or stops its batch (issue 14, deliverable 3).

Hypothesis mutates one real fixture file (written with the formats' own writers) per example --
truncate, flip bytes, zero a range, swap two sections -- and ingests it through the CLI next to good
files: no traceback in the output, exit 0 or 1 (1 naming the damaged file), and the good items land.
The same for the store: a mutated chunk or zarr.json of one episode, then `flow`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import sofdata

# SOFDATA_FUZZ_EXAMPLES=200 for a longer corpus; the default keeps the suite fast.
FUZZ = settings(max_examples=int(os.environ.get("SOFDATA_FUZZ_EXAMPLES", "8")), deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
TALLY: Counter = Counter()  # (reader, outcome) -> count; printed at the end with -s


@st.composite
def mutations(draw):
    return (draw(st.sampled_from(["truncate", "flip", "zero", "swap"])), draw(st.floats(0.0, 1.0)),
            draw(st.floats(0.0, 1.0)), draw(st.integers(0, 2**16)))


def mutate(data: bytes, how: tuple) -> bytes:
    op, a, b, seed = how
    n = len(data)
    if n == 0:
        return data
    lo, span = int(a * (n - 1)), max(1, int(b * n / 4))
    buf = bytearray(data)
    if op == "truncate":
        return bytes(buf[:lo])
    if op == "flip":
        rng = np.random.default_rng(seed)
        for i in rng.integers(lo, min(n, lo + span), size=max(1, span // 8)):
            buf[int(i)] ^= 1 << int(rng.integers(0, 8))
        return bytes(buf)
    if op == "zero":
        buf[lo : lo + span] = bytes(min(span, n - lo))
        return bytes(buf)
    other = (lo + n // 2) % n  # swap two sections
    k = min(span, n - max(lo, other))
    first, second = bytes(buf[lo : lo + k]), bytes(buf[other : other + k])
    buf[lo : lo + k], buf[other : other + k] = second, first
    return bytes(buf)


@pytest.fixture(scope="module", autouse=True)
def _tally():
    """Prints how many damaged inputs were tried and how each ended (run with -s)."""
    yield
    for (reader, outcome), n in sorted(TALLY.items()):
        print(f"\nfuzz {reader}: {n} {outcome}", end="")


def _check(reader: str, result, good_ids: int, store: Path, bad: str) -> None:
    out = result.output
    assert "Traceback" not in out, out
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code in (0, 1), out
    errors = [ln for ln in out.splitlines() if ln.startswith("ERROR")]
    if result.exit_code == 1:
        assert errors and all(len(ln) < 600 for ln in errors), out
        assert any(bad in ln for ln in errors), out  # the damaged file is named
    eps = sofdata.open_store(store).episodes() if store.exists() else []
    assert len(eps) >= good_ids, out  # the good items landed
    TALLY[(reader, "one-line error" if result.exit_code == 1 else "accepted")] += 1


def _fresh(template: Path) -> Path:
    work = Path(tempfile.mkdtemp(prefix="sofdata-fuzz-"))
    shutil.copytree(template, work / "in")
    return work


# --- fixtures: a folder of good inputs and the file that gets damaged ---------------------------------

@pytest.fixture(scope="module")
def templates(tmp_path_factory):
    from fixtures import gradient_frames, write_libero, write_video
    from ros_fixtures import write_mcap_ros2, write_ros1

    base = tmp_path_factory.mktemp("fuzz")
    times = [100.0 + 0.1 * i for i in range(6)]
    made = {}
    d = base / "video"
    d.mkdir()
    for i in range(3):
        write_video(d / f"v{i}.mkv", gradient_frames(6, 16, 16, seed=i))
    made["video"] = d
    d = base / "libero"
    d.mkdir()
    for i in range(3):
        write_libero(d / f"f{i}_demo.hdf5", {0: 4}, h=16, w=16)
    made["libero"] = d
    d = base / "rosbag"
    d.mkdir()
    for i in range(3):
        write_ros1(d / f"b{i}.bag", times)
    made["rosbag"] = d
    d = base / "mcap"
    d.mkdir()
    for i in range(3):
        write_mcap_ros2(d / f"m{i}.mcap", times)
    made["mcap"] = d
    return made


CMD = {
    "video": ["ingest", "video"], "libero": ["ingest", "libero"], "rosbag": ["ingest", "rosbag"],
    "mcap": ["ingest", "mcap"],
}
EXTRA = {"rosbag": ["--image-topic", "/cam/image"], "mcap": ["--image-topic", "/raw"]}
BAD = {"video": "v0.mkv", "libero": "f0_demo.hdf5", "rosbag": "b0.bag", "mcap": "m0.mcap"}


@pytest.mark.parametrize("reader", ["video", "libero", "rosbag", "mcap"])
@FUZZ
@given(how=mutations())
def test_damaged_recording_is_one_line_and_batch_goes_on(templates, runner, reader, how):
    from sofdata.cli.app import app

    work = _fresh(templates[reader])
    try:
        target = work / "in" / BAD[reader]
        target.write_bytes(mutate(target.read_bytes(), how))
        store = work / "s.zarr"
        files = sorted(str(p) for p in (work / "in").iterdir())
        result = runner.invoke(app, [*CMD[reader], *files, "--store", str(store), *EXTRA.get(reader, [])])
        _check(reader, result, 2, store, BAD[reader])
    finally:
        shutil.rmtree(work, ignore_errors=True)


@pytest.fixture(scope="module")
def bridge_template(tmp_path_factory):
    from sources.test_bridge import write_traj

    base = tmp_path_factory.mktemp("bridge") / "bridge"
    raw = base / "lab_kitchen" / "put_spoon" / "00" / "2022-05-01_10-00-00" / "raw"
    for g in range(3):
        write_traj(raw / f"traj_group{g}" / "traj0", t=3)
    return base


@FUZZ
@given(how=mutations(), name=st.sampled_from(["obs_dict.pkl", "policy_out.pkl", "agent_data.pkl",
                                               "images0/im_1.jpg", "lang.txt"]))
def test_damaged_bridge_trajectory(bridge_template, runner, how, name):
    from sofdata.cli.app import app

    work = _fresh(bridge_template)
    try:
        target = next((work / "in").rglob("traj_group0/traj0")) / name
        target.write_bytes(mutate(target.read_bytes(), how))
        store = work / "s.zarr"
        result = runner.invoke(app, ["ingest", "bridge", str(work / "in"), "--store", str(store)])
        _check("bridge", result, 2, store, "traj_group0")
    finally:
        shutil.rmtree(work, ignore_errors=True)


@pytest.fixture(scope="module")
def lerobot_template(tmp_path_factory):
    from test_interop import lerobot_v21

    base = tmp_path_factory.mktemp("lerobot")
    lerobot_v21(base / "bad")
    lerobot_v21(base / "good")
    return base


@FUZZ
@given(how=mutations(), name=st.sampled_from([
    "meta/info.json", "meta/episodes.jsonl", "meta/tasks.jsonl", "data/chunk-000/episode_000000.parquet",
    "videos/chunk-000/observation.images.top/episode_000001.mp4"]))
def test_damaged_lerobot_dataset(lerobot_template, runner, how, name):
    from sofdata.cli.app import app

    work = _fresh(lerobot_template)
    try:
        target = work / "in" / "bad" / name
        target.write_bytes(mutate(target.read_bytes(), how))
        store = work / "s.zarr"
        result = runner.invoke(app, ["ingest", "lerobot", str(work / "in" / "bad"), str(work / "in" / "good"),
                                     "--store", str(store)])
        _check("lerobot", result, 2, store, "bad")
    finally:
        shutil.rmtree(work, ignore_errors=True)


@pytest.fixture(scope="module")
def rlds_template(tmp_path_factory):
    pytest.importorskip("tfrecord", reason="the tfrecord package (dev extra) writes the RLDS fixture")
    from sources.test_rlds import write_dataset

    base = tmp_path_factory.mktemp("rlds")
    write_dataset(base, "openx", shards=(2, 2), steps=(4, 3))
    write_dataset(base, "bridge", shards=(2,), steps=(3,))
    return base


@FUZZ
@given(how=mutations(), name=st.sampled_from(["toy_openx_dataset-train.tfrecord-00000-of-00002", "dataset_info.json",
                                               "features.json"]))
def test_damaged_rlds_shard(rlds_template, runner, how, name):
    from sofdata.cli.app import app

    work = _fresh(rlds_template)
    try:
        version = work / "in" / "toy_openx_dataset" / "1.0.0"
        target = version / name
        target.write_bytes(mutate(target.read_bytes(), how))
        store = work / "s.zarr"
        result = runner.invoke(app, ["ingest", "rlds", str(version), str(work / "in" / "bridge_dataset" / "1.0.0"),
                                     "--store", str(store)])
        _check("rlds", result, 2, store, "toy_openx_dataset")  # the other dataset's records land whatever this one holds
    finally:
        shutil.rmtree(work, ignore_errors=True)


# --- the store: one damaged episode, the others still get their flow ---------------------------------

@pytest.fixture(scope="module")
def store_template(tmp_path_factory):
    base = tmp_path_factory.mktemp("store")
    store = sofdata.create_store(base / "s.zarr")
    rng = np.random.default_rng(0)
    for e in range(3):
        with store.episode_writer(f"ep{e}", {"language": "x"}) as w:
            frames = np.stack([cv2.GaussianBlur(rng.integers(0, 255, (24, 24, 3), dtype=np.uint8), (5, 5), 2)
                               for _ in range(5)])
            w.append_frames(frames, np.arange(5) / 10)
            w.commit()
    return base


def _episode_files(root: Path, eid: str) -> list[Path]:
    return sorted(p for p in (root / "episodes" / eid).rglob("*") if p.is_file())


@FUZZ
@given(how=mutations(), pick=st.integers(0, 10_000))
def test_damaged_store_episode_fails_alone(store_template, runner, how, pick):
    from sofdata.cli.app import app

    work = Path(tempfile.mkdtemp(prefix="sofdata-fuzz-"))
    try:
        shutil.copytree(store_template, work / "in")
        root = work / "in" / "s.zarr"
        files = _episode_files(root, "ep0")
        target = files[pick % len(files)]
        target.write_bytes(mutate(target.read_bytes(), how))
        result = runner.invoke(app, ["flow", "--store", str(root), "--estimator", "dis", "--preset", "ultrafast"])
        out = result.output
        assert "Traceback" not in out, out
        assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
        assert result.exit_code in (0, 1), out
        if result.exit_code == 1:
            assert any("ep0" in ln for ln in out.splitlines() if ln.startswith("ERROR")), out
        store = sofdata.open_store(root)
        (version,) = [v.name for v in store.product_versions("flow")]
        for eid in ("ep1", "ep2"):
            assert store.episode(eid).has_product("flow", version), out
        if result.exit_code == 0:  # flow read nothing damaged: what verify finds is outside the frames
            from sofdata.store.verify import verify_store

            damage = [r for d in verify_store(root).damaged for r in d.reasons]
            assert not any("frames" in r for r in damage), damage
        TALLY[("store", "one-line error" if result.exit_code == 1 else "accepted")] += 1
    finally:
        shutil.rmtree(work, ignore_errors=True)




# --- bombs (issue 43): small files whose headers claim huge sizes, next to good files ------------------

@pytest.mark.parametrize("case", list(__import__("bombs").CASES))
def test_bomb_is_one_line_and_memory_stays_flat(tmp_path, runner, case):
    """A decompression bomb or huge claimed size (bombs.CASES: JPEG / PNG in BridgeData, a pickle repeating
    one image, ROS and MCAP CompressedImage, a video, a LeRobot video, HDF5 frames) is refused before
    decoding: exit 1, one line naming the file and the claimed size, the good items land, and the
    process's peak RSS grows by less than 1 GB (test_bombs measures it in a fresh interpreter)."""
    import resource

    from bombs import build_case

    from sofdata.cli.app import app

    args, bad, good = build_case(case, tmp_path / "in")
    store = tmp_path / "s.zarr"
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    result = runner.invoke(app, [*args, "--store", str(store)])
    rise_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    _check(f"bomb {case}", result, good, store, bad)
    errors = [ln for ln in result.output.splitlines() if ln.startswith("ERROR")]
    assert result.exit_code == 1 and len(errors) == 1 and "claims" in errors[0], result.output
    assert len(sofdata.open_store(store).episodes()) == good
    assert rise_mb < 1024, rise_mb


@settings(max_examples=int(os.environ.get("SOFDATA_FUZZ_EXAMPLES", "8")) * 8, deadline=None, derandomize=True)
@given(h=st.integers(0, 65535), w=st.integers(0, 65535), png=st.booleans())
@example(h=48, w=48, png=False)
@example(h=48, w=48, png=True)
def test_any_claimed_frame_size_is_refused_or_decoded_within_the_budget(h, w, png):
    """A real 48x48 JPEG or PNG whose header claims h x w: decoding it either raises a SourceError (over the
    budget, or damaged: the data do not fit the claim) or returns exactly h x w pixels within the budget;
    memory never grows by more than one frame of the budget."""
    import resource
    import struct
    import zlib

    from bombs import patch_sof

    from sofdata.errors import SourceError
    from sofdata.sources.images import current_budget, decode_image_bytes

    img = np.random.default_rng(h ^ w).integers(0, 256, (48, 48, 3), dtype=np.uint8)
    if png:
        data = bytearray(cv2.imencode(".png", img)[1].tobytes())
        data[16:24] = struct.pack(">II", w, h)
        data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
        data = bytes(data)
    else:
        data = patch_sof(cv2.imencode(".jpg", img)[1].tobytes(), h, w)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        out = decode_image_bytes(data, "frame")
    except SourceError as err:
        outcome = "refused (budget)" if "claims" in str(err) and h * w > current_budget().max_frame_pixels \
            else "refused (damaged)"
    else:
        assert out.shape == (h, w, 3) and h * w <= current_budget().max_frame_pixels
        outcome = "decoded"
    grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024
    assert grown < 4 * current_budget().max_frame_pixels * 3 + (64 << 20), grown
    TALLY[(f"claimed size {'png' if png else 'jpeg'}", outcome)] += 1
