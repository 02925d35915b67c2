"""`sofdata export lerobot` -> `sofdata ingest lerobot` round trips, appending reruns, corrupt products."""

import json
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pyarrow.parquet as pq
import pytest

import sofdata
from sofdata.export.lerobot_episode import resample_plan
from sofdata.export.lerobot_meta import read_episode_rows, validate_layout
from sofdata.store.schemas import load_schema

sys.path.insert(0, str(Path(__file__).parent))
from lerobot_store import EPISODES, FLOW, SKILLS, add_episode, add_products, build_store, flow_field

CAM = "observation.images.cam0"


def _files(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()
            and "meta/" not in str(p.relative_to(root))}


def _export(cli, tmp_path, *extra, ok=True):
    return cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds", "--fps", "10",
               "--flow", FLOW, "--skills", SKILLS, *extra, ok=ok)


def _export_one(cli, tmp_path, *extra, ok=True):
    """One dataset, the action-free episodes in it with placeholder actions."""
    return _export(cli, tmp_path, "--action-free", "placeholder", *extra, ok=ok)


def test_resample_plan():
    src, method, err = resample_plan(np.arange(10) / 10, 10)
    assert method == "none" and src.tolist() == list(range(10)) and err < 1e-9
    src, method, err = resample_plan(np.arange(20) / 20, 10)
    assert method == "nearest" and src.tolist() == list(range(0, 20, 2)) and err < 1e-9
    jitter = np.array([0, 0.1, 0.22, 0.29, 0.4, 0.5])  # 0.02 s off: under a quarter frame, copied 1:1
    assert resample_plan(jitter, 10)[1] == "none"
    gap = np.array([0, 0.1, 0.2, 0.5, 0.6])  # two dropped frames: the grid repeats the nearest ones
    src, method, err = resample_plan(gap, 10)
    assert method == "nearest" and src.tolist() == [0, 1, 2, 2, 3, 3, 4] and err == pytest.approx(0.1)
    assert resample_plan(gap, 10, "auto")[1] == "nearest"  # a 0.3 s gap: two frames missing, resampled
    # BridgeData-like: 5 Hz after a late second frame (0.39 s) and 20 ms of jitter: auto keeps every frame in its
    # own slot, in order; resample repeats frame 1 and drops the last
    late = np.concatenate([[0.0], 0.39 + np.arange(9) * 0.2 + np.tile([0.0, 0.02, -0.02], 3)])
    src, method, err = resample_plan(late, 5, "auto")
    assert method == "one-to-one" and src.tolist() == list(range(10)) and err == pytest.approx(0.21)
    assert resample_plan(np.arange(10) / 20, 10, "auto")[1] == "nearest"  # another rate
    burst = np.array([0, 0.1, 0.14, 0.3, 0.4])  # two frames in one slot
    assert resample_plan(burst, 10, "auto")[1] == "nearest"
    src, method, _ = resample_plan(late, 5, "resample")
    assert method == "nearest" and src.tolist()[:3] == [0, 1, 1] and 9 not in src


def test_roundtrip_two_rates_and_no_actions(tmp_path, cli):
    store = build_store(tmp_path / "s.zarr")
    r = _export(cli, tmp_path)
    ds, free = tmp_path / "ds", tmp_path / "ds-action-free"
    assert f"exported 3 episode(s), 31 frames at 10 fps (1 resampled, 0 one-to-one), skipped 0 already exported -> {ds}" \
        in " ".join(r.output.split())
    assert "exported 1 episode(s), 8 frames" in r.output and "(the action-free episodes)" in r.output
    assert "4 episode(s) shorter than ACT's default chunk of 100 frames (shortest c-0: 8)" in " ".join(r.output.split())
    assert validate_layout(ds) == [] and validate_layout(free) == []
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3 and info["total_frames"] == 12 + 9 + 10 and info["fps"] == 10
    assert info["features"]["skill.codes"]["shape"] == [2]
    assert info["features"]["flow.field"]["shape"] == [2, 32, 32]  # (dx, dy) planes first
    assert json.loads((free / "meta" / "info.json").read_text())["features"] == info["features"]  # mergeable

    cli("ingest", "lerobot", ds, free, "--store", tmp_path / "back.zarr", "--camera", CAM)
    back = sofdata.open_store(tmp_path / "back.zarr").episodes()
    assert len(back) == 4
    order = ["a-0", "a-1", "b-0", "c-0"]  # the labeled dataset's episodes, then the action-free one
    back = sorted(back, key=lambda b: (b.id.startswith("ds-action-free"), b.id))
    for b, eid in zip(back, order):
        src_ep = store.episode(eid)
        keep = np.arange(0, src_ep.num_frames, 2) if src_ep.fps == 20 else np.arange(src_ep.num_frames)
        assert b.num_frames == len(keep)
        assert np.abs(b.frames().astype(int) - src_ep.frames()[keep]).mean() < 4  # h264 tolerance
        np.testing.assert_allclose(b.timestamps(), src_ep.timestamps()[keep], atol=1e-9)  # sofdata.timestamp
        assert b.language == src_ep.language
        np.testing.assert_array_equal(b.states()["observation.state"], src_ep.states()["observation.state"][keep])
        if src_ep.has_actions:
            np.testing.assert_array_equal(b.actions(), src_ep.actions()[keep])
        else:
            assert b.actions() is None

    rows = {r["sofdata/episode_id"]: r for r in read_episode_rows(ds) + read_episode_rows(free)}
    assert rows["b-0"]["sofdata/resample"] == "nearest" and rows["b-0"]["sofdata/source_fps"] == 20
    assert rows["a-0"]["sofdata/resample"] == "none" and rows["c-0"]["sofdata/has_actions"] is False
    # no NaN anywhere: the action-free episode holds zero actions, marked in sofdata.has_action
    side = pq.read_table(free / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert np.asarray(side["action"]).tolist() == [[0.0] * 3] * 8 and not any(side["sofdata.has_action"])
    assert rows["c-0"]["tasks"] == ["unlabeled episode"]  # LeRobot gets a task, the store's "" comes back
    data = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert all(data["sofdata.has_action"]) and not np.isnan(np.asarray(data["action"])).any()
    idx = np.asarray(data["episode_index"])
    # skill tokens: segments start at every 2nd frame with codes (start, start+1); -1 elsewhere
    codes_a0 = np.asarray(data["skill.codes"])[idx == rows["a-0"]["episode_index"]]
    assert codes_a0[0].tolist() == [0, 1] and codes_a0[1].tolist() == [-1, -1] and codes_a0[4].tolist() == [4, 5]
    # flow field at 32x32: the stored 8x8 field upsampled, displacements scaled by 4
    field = np.asarray(data["flow.field"], np.float32)[idx == rows["a-1"]["episode_index"]]
    valid = np.asarray(data["flow.valid"])[idx == rows["a-1"]["episode_index"]]
    assert valid[:-1].all() and not valid[-1]
    want = flow_field(8, seed=1)[3]
    assert field[3][0].mean() == pytest.approx(4 * want[..., 0].mean(), rel=0.02)
    # LeRobot loads the data files with `datasets` and formats them as torch tensors
    import datasets

    path = str(ds / "data" / "chunk-000" / "file-000.parquet")
    hf = datasets.Dataset.from_parquet(path).with_format("torch")
    assert hf.features["flow.field"] == datasets.Array3D(shape=(2, 32, 32), dtype="float32")  # as LeRobot writes it
    assert len(hf) == 31 and hf[0]["action"].shape == (3,) and hf[0]["flow.field"].shape == (2, 32, 32)
    # an episode subset, as LeRobotDataset(episodes=...) loads it (this filter crashed on nested fixed-size lists)
    sub = datasets.Dataset.from_parquet(path, filters=[("episode_index", "in", [0, 2])])
    assert len(sub) == 12 + 10
    stats = json.loads((ds / "meta" / "stats.json").read_text())
    assert stats["action"]["count"] == [12 + 9 + 10]
    assert np.asarray(stats[CAM]["mean"]).shape == (3, 1, 1) and np.asarray(stats[CAM]["q50"]).shape == (3, 1, 1)
    features = [k for k in info["features"]]
    assert sorted(stats) == sorted(features)  # every feature, flow and skills included
    assert np.asarray(stats["flow.field"]["mean"]).shape == (2, 32, 32) and stats["flow.valid"]["count"] == [31]
    import pandas as pd

    tasks = pd.read_parquet(ds / "meta" / "tasks.parquet")  # LeRobot looks tasks up by their text
    a1_task = np.asarray(data["task_index"])[idx == rows["a-1"]["episode_index"]][0]
    assert tasks.loc["push the cube", "task_index"] == a1_task and rows["a-1"]["tasks"] == ["push the cube"]
    assert sorted(tasks.index) == ["pick the cube", "push the cube"]
    assert tasks.loc["pick the cube", "task_index"] == data["task_index"][0]
    lineage = json.loads((ds / "meta" / "sofdata.json").read_text())
    jsonschema.validate(lineage, load_schema("lerobot-export"))
    jsonschema.validate(info, load_schema("lerobot-info"))
    assert lineage["products"]["skills"]["flow"] == FLOW and lineage["resample_method"].startswith("auto: one dataset frame per source frame")


def test_rerun_appends_only_new_episodes(tmp_path, cli):
    store = build_store(tmp_path / "s.zarr", {k: EPISODES[k] for k in ("a-0", "c-0")})
    assert "exported 1 episode(s)" in _export_one(cli, tmp_path, "--episodes", "a-0").output
    r = _export_one(cli, tmp_path)
    assert "exported 1 episode(s)" in r.output and "skipped 1" in r.output
    before = _files(tmp_path / "ds")
    r = _export_one(cli, tmp_path)
    assert "exported 0 episode(s)" in r.output and "skipped 2" in r.output
    assert _files(tmp_path / "ds") == before  # nothing rewritten
    add_episode(store, "d-0", "gamma", 10, 6, True, "stack", seed=7)
    add_products(store, "d-0", 7)
    r = _export_one(cli, tmp_path)
    assert "exported 1 episode(s)" in r.output and "skipped 2" in r.output
    after = _files(tmp_path / "ds")
    assert {k: after[k] for k in before} == before and "data/chunk-000/file-002.parquet" in after
    assert validate_layout(tmp_path / "ds") == []
    rows = read_episode_rows(tmp_path / "ds")
    assert [r["episode_index"] for r in rows] == [0, 1, 2] and rows[2]["dataset_from_index"] == 12 + 8
    cli("ingest", "lerobot", tmp_path / "ds", "--store", tmp_path / "back.zarr", "--camera", CAM)
    back = sofdata.open_store(tmp_path / "back.zarr").episodes()
    assert [b.num_frames for b in back] == [12, 8, 6] and back[2].language == "stack"
    np.testing.assert_array_equal(back[2].actions(), store.episode("d-0").actions())
    r = cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds", "--fps", "5", ok=False)
    assert r.exit_code == 1 and "was exported with fps 10.0 (asked 5.0)" in r.output


def test_corrupt_product_fails_its_episode_only(tmp_path, cli):
    build_store(tmp_path / "s.zarr")
    chunks = sorted((tmp_path / "s.zarr" / "episodes" / "a-1" / "flow" / FLOW / "flow" / "c").rglob("*"))
    chunk = next(c for c in chunks if c.is_file())
    chunk.write_bytes(b"not a blosc chunk" * 8)
    r = _export_one(cli, tmp_path, ok=False)
    assert r.exit_code == 1
    errors = [line for line in r.output.splitlines() if line.startswith("ERROR")]
    assert len(errors) == 1 and "episode a-1:" in errors[0]
    assert "exported 3 episode(s)" in r.output
    rows = read_episode_rows(tmp_path / "ds")
    assert [r["sofdata/episode_id"] for r in rows] == ["a-0", "b-0", "c-0"]
    assert validate_layout(tmp_path / "ds") == []


def test_export_without_products_and_default_fps(tmp_path, cli):
    build_store(tmp_path / "s.zarr", {k: EPISODES[k] for k in ("a-0", "b-0", "c-0")})
    r = cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds", "--codec", "av1",
            "--action-free", "placeholder")
    assert "at 10 fps" in r.output  # two of three episodes run at 10 fps
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert sorted(k for k, v in info["features"].items() if v["dtype"] == "video") == [CAM]
    assert "skill.codes" not in info["features"] and info["features"][CAM]["info"]["video.codec"] == "av1"
    cli("ingest", "lerobot", tmp_path / "ds", "--store", tmp_path / "back.zarr")
    back = sofdata.open_store(tmp_path / "back.zarr").episodes()
    assert [b.num_frames for b in back] == [12, 10, 8]
    r = cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds", "--action-free",
            "placeholder")  # codec: the dataset's
    assert "exported 0 episode(s)" in r.output and "skipped 3" in r.output
    r = cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "s.zarr", ok=False)
    assert "is not a sofdata LeRobot export" in r.output


def test_ros2_mcap_to_lerobot_v3(tmp_path, cli):
    """The README's path: a ROS 2 MCAP recording with a dropped frame -> store -> LeRobot v3 -> store."""
    from ros_fixtures import write_mcap_ros2

    times = [100.0, 100.1, 100.2, 100.4, 100.5, 100.6]  # the frame at 100.3 s never arrived
    write_mcap_ros2(tmp_path / "rec.mcap", times)
    cli("ingest", "mcap", tmp_path / "rec.mcap", "--store", tmp_path / "s.zarr", "--image-topic", "/raw")
    r = cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds", "--fps", "10")
    assert "exported 1 episode(s), 7 frames at 10 fps (1 resampled, 0 one-to-one)" in r.output
    assert validate_layout(tmp_path / "ds") == []
    row = read_episode_rows(tmp_path / "ds")[0]
    assert row["sofdata/resample"] == "nearest" and row["sofdata/source_frames"] == 6
    cli("ingest", "lerobot", tmp_path / "ds", "--store", tmp_path / "back.zarr")
    src = sofdata.open_store(tmp_path / "s.zarr").episodes()[0].frames()
    back = sofdata.open_store(tmp_path / "back.zarr").episodes()[0].frames()
    nearest = [0, 1, 2, 2, 3, 4, 5]  # 0.3 s is as near to 0.2 s as to 0.4 s: the earlier frame wins
    assert np.abs(back.astype(int) - src[nearest]).mean() < 4
    # no state in the recording: a constant observation.state for ACT (which reads it unconditionally), dropped
    # again on ingest; an empty language becomes a task LeRobot can tokenize, and comes back empty
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["shape"] == [2] and row["tasks"] == ["mcap episode"]
    ep = sofdata.open_store(tmp_path / "back.zarr").episodes()[0]
    assert ep.states() == {} and ep.language == ""


def test_bridge_trajectory_flow_export_ingest(tmp_path, cli):
    """BridgeData layout (T+1 images, T actions) -> DIS flow -> export with flow -> ingest: same frames and actions."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "sources"))
    from test_bridge import raw_root

    cli("ingest", "bridge", raw_root(tmp_path), "--store", tmp_path / "s.zarr")
    cli("flow", "--store", tmp_path / "s.zarr", "--estimator", "dis", "--name", "dis")
    r = cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds", "--flow", "dis")
    assert "exported 3 episode(s)" in r.output and "at 5 fps (0 resampled, 0 one-to-one)" in r.output
    cli("ingest", "lerobot", tmp_path / "ds", "--store", tmp_path / "back.zarr", "--camera",
        "observation.images.images0")
    src = sofdata.open_store(tmp_path / "s.zarr").episodes()
    back = sofdata.open_store(tmp_path / "back.zarr").episodes()
    assert [b.num_frames for b in back] == [e.num_frames for e in src]
    for a, b in zip(src, back):
        np.testing.assert_array_equal(b.actions(), a.actions())  # (T, 7) for T+1 frames, as ingested
        assert np.abs(b.frames().astype(int) - a.frames()).mean() < 4 and b.language == a.language


def test_stats_exact_and_pooled():
    from sofdata.export.lerobot_meta import ImageStats, aggregate_stats, array_stats, stats_columns

    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 256, (5, 6, 7, 3), dtype=np.uint8), rng.integers(30, 200, (3, 6, 7, 3), dtype=np.uint8)
    img = ImageStats()
    img.add(a)
    img.add(b)
    x = np.concatenate([a, b]).reshape(-1, 3) / 255.0
    got = img.result(8)
    np.testing.assert_allclose(np.ravel(got["mean"]), x.mean(0))
    np.testing.assert_allclose(np.ravel(got["std"]), x.std(0))
    np.testing.assert_allclose(np.ravel(got["max"]), x.max(0))
    acts = [rng.normal(size=(n, 4)) for n in (10, 3)]
    rows = [stats_columns({"action": array_stats(v)}) for v in acts]
    pooled = aggregate_stats(rows)["action"]
    allv = np.concatenate(acts)
    np.testing.assert_allclose(pooled["mean"], allv.mean(0))
    np.testing.assert_allclose(pooled["std"], allv.std(0))
    assert pooled["count"] == [13] and np.allclose(pooled["min"], allv.min(0))


def test_the_report_says_the_recorded_rate(tmp_path, cli):
    from fixtures import gradient_frames

    store = sofdata.create_store(tmp_path / "s.zarr")
    with store.episode_writer("r-0", {"source": "rec", "language": "", "fps": None, "camera": "cam"}) as w:
        w.append_frames(gradient_frames(12, 16, 16), 100 + np.arange(12) * 0.0333)
        w.commit()
    r = cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds")
    out = " ".join(r.output.split())
    assert "12 frames at 30 fps (0 resampled, 0 one-to-one)" in out  # 0.1 ms a frame off the grid: on it
    assert "note: the episodes record 30.03 fps; exported at 30 fps (pass --fps to choose)" in out
