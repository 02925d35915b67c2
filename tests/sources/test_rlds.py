"""RLDS / TFDS datasets: fixtures written with the `tfrecord` package's writer (real tf.train.Example
messages, its own compiled schema) in the features.json layouts of BridgeData V2 RLDS, DROID, RT-1 fractal
and the common Open-X features; ingested through the CLI and compared with what was written."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import sofdata

tfrecord = pytest.importorskip("tfrecord", reason="the tfrecord package (dev extra) writes the fixtures")

PKG = "tensorflow_datasets.core.features."
H, W = 24, 32


# --- features.json builders (TFDS's FeaturesDict proto as JSON) ---------------------------------------

def tensor(dtype: str, *dims: int, scalar: bool = False) -> dict:
    return {"pythonClassName": PKG + ("scalar.Scalar" if scalar else "tensor_feature.Tensor"),
            "tensor": {"shape": {"dimensions": [str(d) for d in dims]} if dims else {}, "dtype": dtype,
                       "encoding": "none"}, "description": ""}


def flag() -> dict:
    return tensor("bool", scalar=True)


def image(h: int = H, w: int = W, fmt: str = "jpeg") -> dict:
    return {"pythonClassName": PKG + "image_feature.Image",
            "image": {"shape": {"dimensions": [str(h), str(w), "3"]}, "dtype": "uint8", "encodingFormat": fmt},
            "description": "camera"}


def text() -> dict:
    return {"pythonClassName": PKG + "text_feature.Text", "text": {}, "description": "instruction"}


def fdict(**features) -> dict:
    return {"pythonClassName": PKG + "features_dict.FeaturesDict", "featuresDict": {"features": features}}


def rlds(steps: dict, metadata: dict | None = None) -> dict:
    top = {"steps": {"pythonClassName": PKG + "dataset_feature.Dataset",
                     "sequence": {"feature": fdict(**steps), "length": "-1"}}}
    if metadata is not None:
        top["episode_metadata"] = fdict(**metadata)
    return fdict(**top)


FLAGS = {"is_first": flag(), "is_last": flag(), "is_terminal": flag(), "reward": tensor("float32", scalar=True),
         "discount": tensor("float32", scalar=True)}
LAYOUTS = {
    "bridge": ("bridge_dataset", rlds(
        {"observation": fdict(image_0=image(), image_1=image(), image_2=image(), image_3=image(),
                              state=tensor("float32", 7)),
         "action": tensor("float32", 7), "language_instruction": text(), "language_embedding": tensor("float32", 16),
         **FLAGS},
        {"file_path": text(), "has_image_0": flag(), "has_image_1": flag(), "has_image_2": flag(),
         "has_image_3": flag(), "has_language": flag(), "episode_id": tensor("int32", scalar=True)})),
    "droid": ("droid", rlds(
        {"observation": fdict(exterior_image_1_left=image(), exterior_image_2_left=image(),
                              wrist_image_left=image(), cartesian_position=tensor("float64", 6),
                              gripper_position=tensor("float64", 1), joint_position=tensor("float64", 7)),
         "action": tensor("float64", 7),
         "action_dict": fdict(cartesian_position=tensor("float64", 6), cartesian_velocity=tensor("float64", 6),
                              gripper_position=tensor("float64", 1), gripper_velocity=tensor("float64", 1),
                              joint_position=tensor("float64", 7), joint_velocity=tensor("float64", 7)),
         "language_instruction": text(), "language_instruction_2": text(), "language_instruction_3": text(),
         **FLAGS},
        {"file_path": text(), "recording_folderpath": text()})),
    "fractal": ("fractal20220817_data", rlds(
        {"observation": fdict(image=image(), natural_language_instruction=tensor("string"),
                              natural_language_embedding=tensor("float32", 16),
                              base_pose_tool_reached=tensor("float32", 7), gripper_closed=tensor("float32", 1)),
         "action": fdict(world_vector=tensor("float32", 3), rotation_delta=tensor("float32", 3),
                         gripper_closedness_action=tensor("float32", 1), terminate_episode=tensor("int32", 3),
                         base_displacement_vector=tensor("float32", 2),
                         base_displacement_vertical_rotation=tensor("float32", 1)),
         **FLAGS})),
    "bridge-openx": ("bridge", rlds(  # the Open-X copy of BridgeData: one camera, an RT-1 style action dict
        {"observation": fdict(image=image(), state=tensor("float32", 7), natural_language_instruction=tensor("string")),
         "action": fdict(world_vector=tensor("float32", 3), rotation_delta=tensor("float32", 3),
                         open_gripper=tensor("bool", scalar=True), terminate_episode=tensor("float32", scalar=True)),
         **FLAGS})),
    "openx": ("toy_openx_dataset", rlds(
        {"observation": fdict(image=image(), wrist_image=image(), state=tensor("float32", 8)),
         "action": tensor("float32", 7), "language_instruction": text(), **FLAGS},
        {"file_path": text()})),
}


def frame_bytes(e: int, t: int, cam: int, fmt: str = "jpeg") -> bytes:
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([(xx * 6 + 20 * t) % 256, (yy * 8 + 30 * e) % 256, np.full_like(xx, 40 * cam + 10)], -1)
    ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", img.astype(np.uint8)[..., ::-1])
    assert ok
    return buf.tobytes()


def _leaves(node: dict, path: str = ""):
    if "featuresDict" in node:
        for name, child in node["featuresDict"]["features"].items():
            yield from _leaves(child, f"{path}/{name}" if path else name)
    else:
        yield path, node


def episode_values(features: dict, e: int, n: int) -> dict[str, tuple[list | np.ndarray, str]]:
    """The flattened Example features of episode ``e`` with ``n`` steps (deterministic)."""
    rng = np.random.default_rng(e)
    steps = features["featuresDict"]["features"]["steps"]["sequence"]["feature"]
    out: dict[str, tuple] = {}
    cam = 0
    for path, leaf in _leaves(steps):
        key = f"steps/{path}"
        if "image" in leaf:
            out[key] = ([frame_bytes(e, t, cam, leaf["image"]["encodingFormat"]) for t in range(n)], "byte")
            cam += 1
        elif "tensor" not in leaf and "text" not in leaf:  # a feature of another type: some bytes
            out[key] = ([b"\x00\x01"] * n, "byte")
        elif "text" in leaf or leaf["tensor"]["dtype"] == "string":
            word = {"language_instruction_2": f"alt {e}", "language_instruction_3": ""}.get(path.split("/")[-1],
                                                                                         f"task {e}")
            out[key] = ([word.encode()] * n, "byte")
        elif path in ("is_first", "is_last", "is_terminal"):
            out[key] = ([int(t == 0 if path == "is_first" else t == n - 1) for t in range(n)], "int")
        else:
            dims = [int(d) for d in leaf["tensor"]["shape"].get("dimensions", [])]
            size = int(np.prod(dims)) if dims else 1
            if leaf["tensor"]["dtype"] == "bool":  # TFDS writes bools as int64 0 / 1
                out[key] = (rng.integers(0, 2, n * size).tolist(), "int")
            elif leaf["tensor"]["dtype"].startswith("int"):
                out[key] = (rng.integers(0, 3, n * size).tolist(), "int")
            else:
                out[key] = (rng.normal(size=n * size).astype(np.float32), "float")
    meta = features["featuresDict"]["features"].get("episode_metadata")
    for path, leaf in _leaves(meta) if meta else []:
        key = f"episode_metadata/{path}"
        if "text" in leaf:
            out[key] = ([f"/data/raw/ep{e}.h5".encode()], "byte")
        elif leaf["tensor"]["dtype"] == "bool":
            out[key] = ([1], "int")
        else:
            out[key] = ([e], "int")
    return out


def write_dataset(root: Path, layout: str = "openx", shards=(2, 1), steps=(5, 4, 6), split: str = "train",
                  features: dict | None = None, edit=None) -> tuple[Path, list[dict]]:
    """A TFDS folder <name>/1.0.0/ in ``layout``; returns (version dir, the Example values of each record)."""
    name, feats = LAYOUTS[layout]
    feats = features or feats
    version = root / name / "1.0.0"
    version.mkdir(parents=True)
    (version / "features.json").write_text(json.dumps(feats, indent=2))
    written, e = [], 0
    for i, count in enumerate(shards):
        w = tfrecord.TFRecordWriter(str(version / f"{name}-{split}.tfrecord-{i:05d}-of-{len(shards):05d}"))
        for _ in range(count):
            values = episode_values(feats, e, steps[e % len(steps)])
            if edit:
                edit(e, values)
            w.write(values)
            written.append(values)
            e += 1
        w.close()
    (version / "dataset_info.json").write_text(json.dumps({
        "name": name, "fileFormat": "tfrecord", "version": "1.0.0",
        "splits": [{"name": split, "shardLengths": [str(c) for c in shards], "numBytes": "0"}]}))
    return version, written


def decoded(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def by_record(store: Path) -> dict[tuple[str, int], sofdata.store.Episode]:
    eps = sofdata.open_store(store).episodes()
    return {(e.meta["extra"]["shard"][-20:], e.meta["extra"]["record"], e.meta["source_key"]): e for e in eps}


# --- the framing and the schema --------------------------------------------------------------------------

def test_framing_and_example_agree_with_the_tfrecord_writer(tmp_path):
    from sofdata.sources.rlds.tfrecord import (
        frame_record,
        iter_records,
        parse_example,
        scan,
        serialize_example,
    )

    path = tmp_path / "x.tfrecord"
    values = {"steps/action": (np.arange(6, dtype=np.float32), "float"), "steps/is_first": ([1, 0], "int"),
              "steps/observation/image": ([b"\xff\xd8ab", b"cd"], "byte")}
    w = tfrecord.TFRecordWriter(str(path))
    w.write(values)
    w.write({"k": ([-(2**40)], "int")})
    w.close()
    framing = scan(path)
    assert len(framing.records) == 2 and not framing.problems
    first, second = list(iter_records(path))
    ex = parse_example(first)
    np.testing.assert_array_equal(ex["steps/action"][1], np.arange(6))
    assert ex["steps/is_first"][0] == "int" and ex["steps/is_first"][1].tolist() == [1, 0]
    assert ex["steps/observation/image"] == ("bytes", [b"\xff\xd8ab", b"cd"])
    assert parse_example(second)["k"][1].tolist() == [-(2**40)]
    # our framing of the same payloads is byte for byte what the writer wrote
    assert frame_record(first) + frame_record(second) == path.read_bytes()
    assert parse_example(serialize_example(ex)) .keys() == ex.keys()


def test_parse_equals_the_tfrecord_packages_reader(tmp_path):
    """Every feature of every record of a DROID-layout shard, as our reader parses it, equals what the
    tfrecord package's own reader (its compiled Example schema) gives."""
    from tfrecord.reader import tfrecord_loader

    from sofdata.sources.rlds.tfrecord import iter_records, parse_example

    version, _ = write_dataset(tmp_path, "droid", shards=(3,))
    shard = next(version.glob("*.tfrecord-*"))
    ours = [parse_example(r) for r in iter_records(shard)]
    theirs = list(tfrecord_loader(str(shard), None))
    assert len(ours) == len(theirs) == 3
    for a, b in zip(ours, theirs, strict=True):
        assert set(a) == set(b)
        for key, (kind, values) in a.items():
            if kind == "bytes":  # the package gives bytes for one value, else a numpy bytes array (none end in NUL)
                got = [b[key]] if isinstance(b[key], bytes) else [bytes(v) for v in b[key]]
                assert got == values, key
            else:
                np.testing.assert_array_equal(np.asarray(b[key]).reshape(-1), values, err_msg=key)


# --- the known layouts --------------------------------------------------------------------------------------

EXPECT = {  # layout -> (flow camera, fps, language feature, action parts in flattening order)
    "bridge": ("observation/image_0", 5.0, "language_instruction", ["action"]),
    "droid": ("observation/exterior_image_1_left", 15.0, "language_instruction", ["action"]),
    "fractal": ("observation/image", 3.0, "observation/natural_language_instruction",
                ["action/world_vector", "action/rotation_delta", "action/gripper_closedness_action",
                 "action/base_displacement_vector", "action/base_displacement_vertical_rotation",
                 "action/terminate_episode"]),
    "openx": ("observation/image", 10.0, "language_instruction", ["action"]),
    "bridge-openx": ("observation/image", 5.0, "observation/natural_language_instruction",
                     ["action/world_vector", "action/rotation_delta", "action/open_gripper", "action/terminate_episode"]),
}


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_known_layout_ingests_every_record(tmp_path, cli, layout):
    version, written = write_dataset(tmp_path / "tfds", layout)
    camera, fps, _lang_key, parts = EXPECT[layout]
    listing = cli("ingest", "rlds", version, "--list").output
    assert f"layout {layout.split('-')[0]}" in listing and f"camera {camera}: image {H}x{W}x3 jpeg  <- flow camera" in listing
    store = tmp_path / "s.zarr"
    cli("ingest", "rlds", version, "--store", store)
    eps = sofdata.open_store(store).episodes()
    assert len(eps) == len(written)
    for ep in eps:
        x = ep.meta["extra"]
        e = (0 if x["shard"].endswith("00000-of-00002") else 2) + x["record"]
        values = written[e]
        images = values[f"steps/{camera}"][0]
        n = len(images)
        assert ep.num_frames == n and ep.meta["camera"] == camera and ep.fps == fps
        frames = ep.frames()
        for t in range(n):
            np.testing.assert_array_equal(frames[t], decoded(images[t]))
        np.testing.assert_allclose(ep.timestamps(), np.arange(n) / fps)
        want = np.concatenate([np.asarray(values[f"steps/{p}"][0], np.float32).reshape(n, -1) for p in parts], 1)
        np.testing.assert_array_equal(ep.actions(), want)
        assert [c[0] for c in x["action_layout"]] == parts
        assert ep.language == f"task {e}"
        states = ep.states()
        for key, (vals, kind) in values.items():
            path = key.removeprefix("steps/")
            if (kind == "byte" or path in parts or not key.startswith("steps/")
                    or path in ("is_first", "is_last", "is_terminal")):
                continue
            np.testing.assert_array_equal(states[path.replace("/", ".")], np.asarray(vals, np.float32).reshape(n, -1))
        assert x["is_first"] is True and x["is_last"] is True and x["is_terminal"] is True
        assert set(x["cameras"]) == {k.removeprefix("steps/") for k, v in values.items()
                                     if v[1] == "byte" and isinstance(v[0][0], bytes) and v[0][0][:2] == b"\xff\xd8"}
        meta = {k.removeprefix("episode_metadata/"): v for k, (v, _) in values.items() if k.startswith("episode_")}
        if meta:
            assert x["episode_metadata"]["file_path"] == f"/data/raw/ep{e}.h5"
            assert len(x["episode_metadata"]) == len(meta)
        if layout == "droid":
            assert x["language_alternatives"] == [f"alt {e}"]
            assert states["action_dict.joint_velocity"].shape == (n, 7)


def test_camera_choice_all_cameras_and_source_bytes(tmp_path, cli):
    version, written = write_dataset(tmp_path / "tfds", "openx", shards=(2,), steps=(4, 3))
    store = tmp_path / "s.zarr"
    cli("ingest", "rlds", version, "--store", store, "--camera", "wrist_image", "--cameras", "all", "--fps", "4")
    eps = sofdata.open_store(store).episodes()
    assert len(eps) == 4  # two records x (main camera + one companion)
    main = [e for e in eps if e.meta["camera"] == "observation/wrist_image"]
    views = [e for e in eps if e.meta["camera"] == "observation/image"]
    assert len(main) == 2 and len(views) == 2
    for ep in main:
        rec = written[ep.meta["extra"]["record"]]
        assert ep.fps == 4.0 and ep.meta["frame_codec"] == "source"
        # --frame-codec source (the default): the store's frames are the record's JPEG bytes
        assert ep.frame_bytes(1) == rec["steps/observation/wrist_image"][0][1]
    for ep in views:
        assert ep.id.endswith(".observation.image") and ep.meta["extra"]["view_of"]
        assert ep.meta["has_actions"] is False and ep.language.startswith("task")
        np.testing.assert_array_equal(ep.frames()[0], decoded(written[ep.meta["extra"]["record"]]
                                                              ["steps/observation/image"][0][0]))


def test_rerun_reads_only_what_is_missing(tmp_path, cli):
    version, _ = write_dataset(tmp_path / "tfds", "bridge")
    store = tmp_path / "s.zarr"
    cli("ingest", "rlds", version, "--store", store)
    again = cli("ingest", "rlds", version, "--store", store).output
    assert "0 episode(s) written" in again and "3 already present" in again
    st = sofdata.open_store(store)
    victim = sorted(e.id for e in st.episodes())[1]
    import shutil

    shutil.rmtree(st.root / "episodes" / victim)
    third = cli("ingest", "rlds", version, "--store", store).output
    assert "1 episode(s) written" in third and "2 already present" in third
    assert victim in {e.id for e in sofdata.open_store(store).episodes()}


def test_dataset_through_a_symlink(tmp_path, cli):
    """Units carry the resolved dataset folder (read and fingerprint do not resolve it again): a dataset
    reached through a symlink ingests, and a rerun through the real path finds it all present."""
    version, written = write_dataset(tmp_path / "tfds", "openx", shards=(2,))
    link = tmp_path / "linked"
    link.symlink_to(version, target_is_directory=True)
    store = tmp_path / "s.zarr"
    cli("ingest", "rlds", link, "--store", store)
    eps = sofdata.open_store(store).episodes()
    assert len(eps) == 2 and all(e.meta["extra"]["dataset_dir"] == str(version.resolve()) for e in eps)
    np.testing.assert_array_equal(eps[0].frames()[0], decoded(written[eps[0].meta["extra"]["record"]]
                                                              ["steps/observation/image"][0][0]))
    again = cli("ingest", "rlds", version, "--store", store).output
    assert "0 episode(s) written" in again and "2 already present" in again


def test_is_first_and_is_last_split_a_record(tmp_path, cli):
    def edit(e, values):
        if e == 0:  # steps 0-2 and 3-4 are two episodes; the second ends without is_last (truncated)
            values["steps/is_first"] = ([1, 0, 0, 1, 0], "int")
            values["steps/is_last"] = ([0, 0, 1, 0, 0], "int")
            values["steps/is_terminal"] = ([0, 0, 0, 0, 0], "int")

    version, written = write_dataset(tmp_path / "tfds", "openx", shards=(1,), steps=(5,), edit=edit)
    store = tmp_path / "s.zarr"
    cli("ingest", "rlds", version, "--store", store)
    eps = {e.meta["source_key"]: e for e in sofdata.open_store(store).episodes()}
    assert set(eps) == {"e0", "e1"}
    assert eps["e0"].num_frames == 3 and eps["e1"].num_frames == 2
    assert eps["e0"].meta["extra"]["is_last"] is True and eps["e1"].meta["extra"]["is_last"] is False
    assert eps["e1"].meta["extra"]["steps"] == [3, 5] and eps["e1"].meta["extra"]["is_terminal"] is False
    acts = np.asarray(written[0]["steps/action"][0]).reshape(5, 7)
    np.testing.assert_array_equal(eps["e1"].actions(), acts[3:])
    np.testing.assert_array_equal(eps["e1"].frames()[0], decoded(written[0]["steps/observation/image"][0][3]))


def test_png_images_and_episode_without_language(tmp_path, cli):
    steps = {"observation": fdict(image=image(fmt="png"), depth=tensor("float32", 64, 80, 1)),
             "action": tensor("float32", 2), **FLAGS}
    version, written = write_dataset(tmp_path / "tfds", "openx", shards=(1,), steps=(3,), features=rlds(steps))
    store = tmp_path / "s.zarr"
    out = cli("ingest", "rlds", version, "--store", store).output
    assert "steps/observation/depth: 5120 values a step" in out  # a depth map as a tensor is not a state
    (ep,) = sofdata.open_store(store).episodes()
    assert ep.language == "" and ep.actions().shape == (3, 2) and set(ep.states()) == {"reward", "discount"}
    np.testing.assert_array_equal(ep.frames()[2], decoded(written[0]["steps/observation/image"][0][2]))


# --- bad input: one line naming shard, record and feature; the rest lands ---------------------------------

def _errors(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if ln.startswith("ERROR")]


def test_crc_failure_and_truncated_shard(tmp_path, cli):
    version, _ = write_dataset(tmp_path / "tfds", "openx", shards=(3, 2))
    from sofdata.sources.rlds.tfrecord import scan

    shard0 = version / "toy_openx_dataset-train.tfrecord-00000-of-00002"
    (off, length) = scan(shard0).records[1]
    data = bytearray(shard0.read_bytes())
    data[off + 12 + length // 2] ^= 0x40  # inside record 1's payload: its data CRC fails
    shard0.write_bytes(bytes(data))
    shard1 = version / "toy_openx_dataset-train.tfrecord-00001-of-00002"
    raw = shard1.read_bytes()
    shard1.write_bytes(raw[: len(raw) - 50])  # the last record is cut
    store = tmp_path / "s.zarr"
    result = cli("ingest", "rlds", version, "--store", store, ok=False)
    assert result.exit_code == 1 and "Traceback" not in result.output
    errors = _errors(result.output)
    assert len(errors) == 2, result.output
    assert any("00000-of-00002#record1" in ln and "data CRC mismatch" in ln for ln in errors), errors
    assert any("00001-of-00002#record1" in ln and "truncated shard" in ln for ln in errors), errors
    assert len(sofdata.open_store(store).episodes()) == 3


def test_damaged_record_header_resynchronises(tmp_path, cli):
    version, _ = write_dataset(tmp_path / "tfds", "openx", shards=(4,))
    from sofdata.sources.rlds.tfrecord import scan

    shard = next(version.glob("*.tfrecord-*"))
    off, _ = scan(shard).records[1]
    data = bytearray(shard.read_bytes())
    data[off + 2] ^= 0xFF  # record 1's length field: its length CRC fails, the framing is lost there
    shard.write_bytes(bytes(data))
    result = cli("ingest", "rlds", version, "--store", tmp_path / "s.zarr", ok=False)
    (err,) = _errors(result.output)
    assert "#record1" in err and "length CRC mismatch" in err and "bytes skipped" in err
    assert len(sofdata.open_store(tmp_path / "s.zarr").episodes()) == 3  # records 0, 2 and 3


def test_image_that_does_not_decode(tmp_path, cli):
    def edit(e, values):
        if e == 1:
            values["steps/observation/image"][0][2] = values["steps/observation/image"][0][2][:60]

    version, _ = write_dataset(tmp_path / "tfds", "openx", shards=(3,), edit=edit)
    store = tmp_path / "s.zarr"
    result = cli("ingest", "rlds", version, "--store", store, ok=False)
    (err,) = _errors(result.output)
    assert "#record1" in err and "feature steps/observation/image step 2" in err and "JPEG" in err
    assert len(sofdata.open_store(store).episodes()) == 2
    result = cli("ingest", "rlds", version, "--store", store, "--on-corrupt-frame", "skip")
    eps = {e.meta["extra"]["record"]: e for e in sofdata.open_store(store).episodes()}
    assert eps[1].num_frames == 3 and eps[1].meta["extra"]["skipped_frames"] == [2]
    assert eps[1].actions().shape == (3, 7) and eps[1].states()["observation.state"].shape == (3, 8)


def _scan_damaged(jpg: bytes) -> bytes:
    """``jpg`` with scan data overwritten by bytes that keep its structure (no 0xFF, the segments and the
    end-of-image marker intact): damage that only the decoder reports (libjpeg's warnings on stderr)."""
    from sofdata.sources.images import CorruptFrameError, decode_checked, jpeg_problem

    rng = np.random.default_rng(7)
    sos = jpg.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(jpg[sos + 2 : sos + 4], "big")
    for _ in range(500):
        bad = bytearray(jpg)
        at = int(rng.integers(start, len(jpg) - 6))
        n = min(16, len(jpg) - 2 - at)
        bad[at : at + n] = rng.integers(0, 0xFF, n, dtype=np.uint8).tobytes()
        if jpeg_problem(bytes(bad)) is None:
            try:
                decode_checked(bytes(bad), cv2.IMREAD_COLOR, "probe")
            except CorruptFrameError:
                return bytes(bad)
    raise AssertionError("no structure-keeping damage that the decoder reports")


def test_one_decode_per_frame_is_checked_and_yielded(tmp_path):
    """Each frame is decoded once: the decoded RGB frame the check produced is the chunk yielded (one frame a
    chunk, carrying its source JPEG), equal to a plain decode of the record's bytes."""
    from sofdata.sources import get_source
    from sofdata.store.frame_codec import source_bytes

    version, written = write_dataset(tmp_path / "tfds", "openx", shards=(2,))
    src = get_source("rlds")
    for unit, values in zip(src.units([version]), written, strict=True):
        (rec,) = src.read(unit)
        images = values["steps/observation/image"][0]
        chunks = list(rec.chunks)
        assert [len(f) for f, _ in chunks] == [1] * len(images)
        for t, (frames, stamps) in enumerate(chunks):
            assert source_bytes(frames) == [images[t]]
            np.testing.assert_array_equal(frames[0], decoded(images[t]))
            assert stamps.tolist() == [t / rec.fps]
            assert frames.store_decoded and not frames[0:1].store_decoded  # only the array wrapped


def test_ingest_decodes_each_frame_once(tmp_path, monkeypatch):
    """The store keeps the JPEGs and does not decode an episode's first frame a second time: the reader
    decoded it with the store's own call (frame_codec.DECODE_FLAGS), so one cv2.imdecode per frame in all;
    frames not marked so are still checked against a decode of their bytes (a mismatch is stored raw)."""
    from sofdata.ingest.stage import IngestOptions, ingest
    from sofdata.sources.rlds import _DECODE_FLAGS
    from sofdata.store import frame_codec

    assert _DECODE_FLAGS == frame_codec.DECODE_FLAGS
    version, written = write_dataset(tmp_path / "tfds", "openx", shards=(2, 1))
    calls = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: calls.append(flags) or real(buf, flags))
    report = ingest("rlds", [version], tmp_path / "s.zarr", options=IngestOptions(frame_codec="source"))
    monkeypatch.setattr(cv2, "imdecode", real)
    n = sum(len(v["steps/observation/image"][0]) for v in written)
    assert report.ok and report.frames == n and len(calls) == n
    for ep in sofdata.open_store(tmp_path / "s.zarr").episodes():
        assert ep.frame_codec == "source" and ep.meta["frame_formats"] == {"jpeg": ep.num_frames}
        images = written[ep.meta["extra"]["record"] + (2 if ep.meta["extra"]["shard"].endswith("00001-of-00002")
                                                       else 0)]["steps/observation/image"][0]
        assert [ep.frame_bytes(t) for t in range(ep.num_frames)] == images
        np.testing.assert_array_equal(ep.frames(), np.stack([decoded(j) for j in images]))
    # the same bytes wrapped with frames that are not their decode (and not marked): the frames are stored, raw
    jpeg = written[0]["steps/observation/image"][0][0]
    other = np.ascontiguousarray(255 - decoded(jpeg))[None]
    st = sofdata.open_store(tmp_path / "s.zarr")
    with st.episode_writer("mismatch", {}) as w:
        w.append_frames(frame_codec.EncodedFrames.wrap(other, [jpeg]), np.zeros(1))
        w.commit()
    ep = sofdata.open_store(tmp_path / "s.zarr").episode("mismatch")
    assert ep.frame_codec == "raw"
    np.testing.assert_array_equal(ep.frames(), other)


def test_scan_damage_only_the_decoder_sees_is_one_line(tmp_path, cli):
    """A JPEG whose structure is intact but whose scan data the decoder reports (its warning captured by the
    single decode) fails its episode with one line naming shard, record, feature and step; skip drops it."""
    def edit(e, values):
        if e == 2:
            values["steps/observation/image"][0][1] = _scan_damaged(values["steps/observation/image"][0][1])

    version, _ = write_dataset(tmp_path / "tfds", "openx", shards=(3,), edit=edit)
    store = tmp_path / "s.zarr"
    result = cli("ingest", "rlds", version, "--store", store, ok=False)
    (err,) = _errors(result.output)
    assert "toy_openx_dataset-train.tfrecord-00000-of-00001#record2" in err
    assert "feature steps/observation/image step 1" in err and "damaged image data (decoder: " in err
    assert "Traceback" not in result.output
    assert len(sofdata.open_store(store).episodes()) == 2
    cli("ingest", "rlds", version, "--store", store, "--on-corrupt-frame", "skip")
    eps = {e.meta["extra"]["record"]: e for e in sofdata.open_store(store).episodes()}
    assert eps[2].meta["extra"]["skipped_frames"] == [1] and eps[2].num_frames == 5


def test_frame_of_another_size_is_one_line(tmp_path, cli):
    def edit(e, values):
        if e == 0:
            img = np.full((H + 8, W, 3), 90, np.uint8)
            values["steps/observation/image"][0][3] = cv2.imencode(".jpg", img)[1].tobytes()

    version, _ = write_dataset(tmp_path / "tfds", "openx", shards=(2,), edit=edit)
    result = cli("ingest", "rlds", version, "--store", tmp_path / "s.zarr", ok=False)
    (err,) = _errors(result.output)
    assert "#record0" in err and "feature steps/observation/image step 3" in err
    assert f"{H + 8}x{W} image, the episode's first is {H}x{W}" in err


def test_bombs_are_refused_before_decoding(tmp_path, cli, monkeypatch):
    """A JPEG whose header claims 30000x30000 pixels goes through the shared decoder's budget (one line, not
    decoded); a record larger than the episode budget is refused unread."""
    import struct

    def bomb(e, values):
        if e == 1:
            jpeg = bytearray(values["steps/observation/image"][0][1])
            sof = jpeg.find(b"\xff\xc0")
            jpeg[sof + 5 : sof + 9] = struct.pack(">HH", 30000, 30000)
            values["steps/observation/image"][0][1] = bytes(jpeg)

    version, _ = write_dataset(tmp_path / "tfds", "openx", shards=(3,), edit=bomb)
    result = cli("ingest", "rlds", version, "--store", tmp_path / "s.zarr", ok=False)
    (err,) = _errors(result.output)
    assert "#record1" in err and "feature steps/observation/image step 1" in err and "30000x30000" in err
    assert len(sofdata.open_store(tmp_path / "s.zarr").episodes()) == 2
    monkeypatch.setenv("SOFDATA_MAX_EPISODE_GB", "0.000008")  # about 8.6 KB: the largest record is over it
    from sofdata.sources.rlds.tfrecord import scan

    lengths = [n for _, n in scan(next(version.glob("*.tfrecord-*"))).records]
    result = cli("ingest", "rlds", version, "--store", tmp_path / "t.zarr", ok=False)
    over = [ln for ln in _errors(result.output) if "above the budget of one episode" in ln]
    assert len(over) == sum(n > 0.000008 * (1 << 30) for n in lengths) > 0


def test_features_json_problems(tmp_path, cli):
    good, _ = write_dataset(tmp_path / "a", "openx", shards=(1,))
    missing, _ = write_dataset(tmp_path / "b", "openx", shards=(1,))
    (missing / "features.json").unlink()
    broken, _ = write_dataset(tmp_path / "c", "openx", shards=(1,))
    (broken / "features.json").write_text('{"featuresDict": {"features": {"steps": ')
    no_video, _ = write_dataset(tmp_path / "d", "openx", shards=(1,),
                                features=rlds({"observation": fdict(state=tensor("float32", 8)),
                                               "action": tensor("float32", 7), **FLAGS}))
    unknown_steps = {"observation": fdict(image=image(), depth_video={"pythonClassName": PKG + "video_feature.Video",
                                                                      "video": {"shape": {}}}),
                     "action": tensor("float32", 7), **FLAGS}
    unknown, _ = write_dataset(tmp_path / "e", "openx", shards=(1,), features=rlds(unknown_steps))
    store = tmp_path / "s.zarr"
    result = cli("ingest", "rlds", good, missing, broken, no_video, unknown, "--store", store, ok=False)
    errors = _errors(result.output)
    assert "Traceback" not in result.output and len(errors) == 3, result.output
    assert any(str(missing) in ln and "features.json: missing" in ln for ln in errors), errors
    assert any(str(broken) in ln and "not valid JSON" in ln for ln in errors), errors
    assert any(str(no_video) in ln and "no video streams" in ln for ln in errors), errors
    assert "observation/depth_video: unknown feature type 'Video'" in result.output
    assert len(sofdata.open_store(store).episodes()) == 2  # the good dataset and the one with an unknown feature
    assert "no video streams" in cli("ingest", "rlds", no_video, "--list").output
    for option, wrong in (("--camera", "top_image"), ("--action", "action_dict")):  # said once for the dataset
        result = cli("ingest", "rlds", good, "--store", tmp_path / "t.zarr", option, wrong, ok=False)
        (err,) = _errors(result.output)
        assert str(good) in err and repr(wrong) in err


def test_other_split_and_missing_shard(tmp_path, cli):
    version, _ = write_dataset(tmp_path / "tfds", "openx", shards=(1, 1, 1), split="val")
    store = tmp_path / "s.zarr"
    result = cli("ingest", "rlds", version.parent, "--store", store, ok=False)  # <name>/ finds the version
    assert "no shards of split 'train' (splits here: val" in result.output
    (version / "toy_openx_dataset-val.tfrecord-00001-of-00003").unlink()
    result = cli("ingest", "rlds", version, "--store", store, "--split", "val", ok=False)
    (err,) = _errors(result.output)
    assert "00001-of-00003" in err and "shard missing" in err
    assert len(sofdata.open_store(store).episodes()) == 2


def test_parallel_ingest_spreads_records(tmp_path, cli):
    """On 2 workers a shard's records run in batches (one Dask task for several records), each record still
    its own unit: the store equals a one-process ingest's, every record has its source record, and a rerun
    skips every record unopened; a record removed from the store is the only one read again."""
    from sofdata.ingest.stage import ingest

    version, _written = write_dataset(tmp_path / "tfds", "droid", shards=(5, 4), steps=(3, 4))
    store = tmp_path / "s.zarr"
    cli("ingest", "rlds", version, "--store", store, "--workers", "2")
    eps = sofdata.open_store(store).episodes()
    assert len(eps) == 9 and sorted(e.language for e in eps) == sorted(f"task {e}" for e in range(9))
    local = tmp_path / "local.zarr"
    cli("ingest", "rlds", version, "--store", local)
    a, b = sofdata.open_store(local), sofdata.open_store(store)
    assert a.episode_ids() == b.episode_ids()
    for ea, eb in zip(a.episodes(), b.episodes(), strict=True):
        np.testing.assert_array_equal(ea.frames(), eb.frames())
        np.testing.assert_array_equal(ea.actions(), eb.actions())
        assert ea.meta["extra"] == eb.meta["extra"]
    assert len(b.source_records()) == 9 and all(r and len(r["episodes"]) == 1 for r in b.source_records().values())
    again = ingest("rlds", [version], store, workers=2)
    assert again.ok and len(again.units) == 9 and all(u.unit_skipped for u in again.units)
    victim = sorted(b.episode_ids())[3]
    b.delete_episode(victim)
    third = ingest("rlds", [version], store, workers=2)
    assert third.written == [victim] and sum(u.unit_skipped for u in third.units) == 8


# --- the tutorial page, run as written ---------------------------------------------------------------------

def test_rlds_tutorial_runs_as_written(tmp_path, runner, monkeypatch):
    """docs/tutorials/rlds.md: every ```bash line, in order, on a BridgeData-layout dataset (training
    shortened to 2 steps, horizon 4, as the other tutorials' test does)."""
    import re
    import shlex

    from sofdata.cli.app import app

    page = Path(__file__).resolve().parents[2] / "docs" / "tutorials" / "rlds.md"
    blocks = re.findall(r"^```bash\n(.*?)^```", page.read_text(), re.MULTILINE | re.DOTALL)
    assert blocks
    monkeypatch.chdir(tmp_path)
    write_dataset(tmp_path / "tensorflow_datasets", "bridge", shards=(2, 1), steps=(12, 10, 11))
    outputs = []
    for body in blocks:
        for line in (ln.strip() for ln in body.replace("\\\n", " ").splitlines()):
            if not line or line.startswith("#"):
                continue
            words = shlex.split(line)
            assert words[0] == "sofdata", line
            args = words[1:]
            if "--steps" in args:
                args[args.index("--steps") + 1] = "2"
                args += ["--horizon", "4"]
            result = runner.invoke(app, args, catch_exceptions=False)
            assert result.exit_code == 0, f"{line}\n{result.output}"
            outputs.append(result.output)
    assert "camera observation/image_0: image 24x32x3 jpeg  <- flow camera" in outputs[0]
    st = sofdata.open_store(tmp_path / "data" / "bridge.zarr")
    eps = st.episodes()
    assert len(eps) == 3 and all(e.meta["camera"] == "observation/image_0" and e.fps == 5.0 for e in eps)
    assert [v.name for v in st.product_versions("flow")] == ["dis"]
    assert [v.name for v in st.product_versions("skills")] == ["skills"]
