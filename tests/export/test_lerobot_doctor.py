"""LeRobot's own checker on sofdata's exports (lerobot-doctor 0.2.0, installed beside sofdata), and the round trip of
an irregular BridgeData trajectory that --timing auto keeps frame for frame."""

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

import sofdata
from sofdata.export.lerobot_compat import bridge_times, write_bridge_trajectory

sys.path.insert(0, str(Path(__file__).parent))
from lerobot_store import FLOW, SKILLS, build_store


def doctor_fails(ds: Path) -> list[str]:
    from lerobot_doctor.dataset_loader import load_local
    from lerobot_doctor.runner import run_checks

    report = run_checks(load_local(ds))
    assert report.total_episodes > 0
    return [f"{r.name}: {m.message}" for r in report.results for m in r.messages if m.severity.value == "FAIL"]


def test_doctor_passes_the_export_with_flow_skills_and_an_action_free_episode(tmp_path, cli):
    build_store(tmp_path / "s.zarr")
    cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds", "--flow", FLOW,
        "--skills", SKILLS)
    assert doctor_fails(tmp_path / "ds") == []
    assert doctor_fails(tmp_path / "ds-action-free") == []  # zero placeholder actions, not NaN
    cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "one", "--action-free", "placeholder")
    assert doctor_fails(tmp_path / "one") == []


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(np.float64) - b) ** 2)))


def test_irregular_bridge_trajectory_round_trip_frame_for_frame(tmp_path, cli):
    """5 Hz, the second frame 0.39 s late: --timing auto keeps all 30 frames in order, actions bit for bit, the
    true times in sofdata.timestamp; --timing resample repeats frame 1 and drops the last, as before."""
    write_bridge_trajectory(tmp_path / "raw", n=30, size=(96, 128))
    cli("ingest", "bridge", tmp_path / "raw", "--store", tmp_path / "s.zarr")
    src = sofdata.open_store(tmp_path / "s.zarr").episodes()[0]
    np.testing.assert_allclose(src.timestamps(), bridge_times(30) - bridge_times(30)[0], atol=1e-6)
    r = cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "ds")
    assert "exported 1 episode(s), 30 frames at 5 fps (0 resampled, 1 one-to-one)" in r.output
    assert "1 episode(s) shorter than ACT's default chunk of 100 frames" in " ".join(r.output.split())
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["robot_type"] == "widowx" and "observation.state" in info["features"]
    data = pq.read_table(tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert data["sofdata.source_frame"] == list(range(30)) and data["sofdata.has_action"] == [True] * 29 + [False]
    assert data["action"][29] == data["action"][28]  # the last frame's placeholder: the previous action
    assert doctor_fails(tmp_path / "ds") == []

    cli("ingest", "lerobot", tmp_path / "ds", "--store", tmp_path / "back.zarr")
    back = sofdata.open_store(tmp_path / "back.zarr").episodes()[0]
    assert back.num_frames == src.num_frames == 30
    assert back.actions().tobytes() == src.actions().tobytes() and len(back.actions()) == 29
    np.testing.assert_array_equal(back.timestamps(), src.timestamps())
    np.testing.assert_array_equal(back.states()["state"], src.states()["state"])  # the store's own state name
    assert back.language == src.language == "put the spoon in the pot"
    fa, fb = src.frames(), back.frames()
    per = [psnr(x, y) for x, y in zip(fa, fb)]
    assert min(per) >= 35, per  # h264 crf 18 at the store's resolution
    # same order: every frame is closer to its own source frame than to its neighbours
    assert all(per[k] > psnr(fb[k], fa[j]) for k in range(30) for j in (k - 1, k + 1) if 0 <= j < 30)

    cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "444", "--pix-fmt", "yuv444p")
    info = json.loads((tmp_path / "444" / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.images0"]["info"]["video.pix_fmt"] == "yuv444p"
    cli("ingest", "lerobot", tmp_path / "444", "--store", tmp_path / "back444.zarr")
    full = sofdata.open_store(tmp_path / "back444.zarr").episodes()[0].frames()
    assert min(psnr(x, y) for x, y in zip(fa, full)) > min(per)  # full colour resolution: closer still

    cli("export", "lerobot", "--store", tmp_path / "s.zarr", "--out", tmp_path / "grid", "--timing", "resample")
    row = pq.read_table(tmp_path / "grid" / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert row["sofdata.source_frame"][:3] == [0, 1, 1] and 29 not in row["sofdata.source_frame"]
