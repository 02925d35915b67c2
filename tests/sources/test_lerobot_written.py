"""`sofdata ingest lerobot` of datasets LeRobot 0.6.1 itself wrote (tests/data/lerobot, made by make.py there with
LeRobotDataset.create() + add_frame + save_episode): one camera with state and action, two cameras with an
Array3D feature, video only."""

import sys
from pathlib import Path

import numpy as np
import pytest

import sofdata

DATA = Path(__file__).resolve().parents[1] / "data" / "lerobot"
sys.path.insert(0, str(DATA))
import make  # the generator: frames, actions and states it wrote


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(np.float64) - b) ** 2)))


def _ingest(cli, tmp_path, name, *extra):
    cli("ingest", "lerobot", DATA / name, "--store", tmp_path / f"{name}.zarr", *extra)
    return sofdata.open_store(tmp_path / f"{name}.zarr").episodes()


def test_state_action_dataset(tmp_path, cli):
    eps = _ingest(cli, tmp_path, "v30_state_action")
    assert [e.num_frames for e in eps] == [7, 5]
    assert [e.language for e in eps] == ["pick the cube", "push the cube"]
    for e, ep in enumerate(eps):
        n = ep.num_frames
        want = np.stack([make.action(e, t) for t in range(n)])
        assert ep.actions().tobytes() == want.tobytes()  # bit for bit
        np.testing.assert_array_equal(ep.states()["observation.state"], np.stack([make.state(e, t) for t in range(n)]))
        np.testing.assert_allclose(ep.timestamps(), np.arange(n) / make.FPS, atol=1e-6)
        ref = np.stack([make.pattern(e, t) for t in range(n)])
        assert psnr(ep.frames(), ref) > 28  # AV1 at LeRobot's crf 30 on 64x48 frames
        assert ep.meta["camera"] == "observation.images.front"
        assert ep.meta["extra"]["robot_type"] == "synthetic_arm" and ep.meta["extra"]["lerobot"] == "v3.0"


def test_two_camera_dataset_first_camera_or_chosen(tmp_path, cli):
    eps = _ingest(cli, tmp_path, "v30_two_cameras")  # no --camera: the first in info.json's order
    assert [e.meta["camera"] for e in eps] == ["observation.images.left"] * 2
    assert eps[0].meta["extra"]["other_cameras"] == ["observation.images.right"]
    right = _ingest(cli, tmp_path / "r", "v30_two_cameras", "--camera", "observation.images.right")
    for e, (a, b) in enumerate(zip(eps, right)):
        assert psnr(a.frames(), np.stack([make.pattern(e, t, 0) for t in range(6)])) > 28
        assert psnr(b.frames(), np.stack([make.pattern(e, t, 1) for t in range(6)])) > 28
        assert b.actions().tobytes() == np.stack([make.action(e, t) for t in range(6)]).tobytes()
        assert a.language == ["open the door", "close the door"][e]
        assert "observation.field" not in a.states()  # an Array3D is no state vector
    r = cli("ingest", "lerobot", DATA / "v30_two_cameras", "--store", tmp_path / "bad.zarr", "--camera",
            "action", ok=False)
    assert r.exit_code == 1 and "is not a camera" in r.output


def test_video_only_dataset(tmp_path, cli):
    (ep,) = _ingest(cli, tmp_path, "v30_video_only")
    assert ep.num_frames == 6 and ep.actions() is None and ep.states() == {} and ep.language == ""
    assert psnr(ep.frames(), np.stack([make.pattern(0, t) for t in range(6)])) > 28


@pytest.mark.parametrize("name", ["v30_state_action", "v30_two_cameras", "v30_video_only"])
def test_doctor_accepts_what_lerobot_wrote(name):
    """The baseline for tests/export/test_lerobot_doctor.py: LeRobot's own files pass its doctor without FAIL."""
    from lerobot_doctor.dataset_loader import load_local
    from lerobot_doctor.runner import run_checks

    report = run_checks(load_local(DATA / name))
    fails = [m.message for r in report.results for m in r.messages if m.severity.value == "FAIL"]
    # a dataset without actions fails "Training Readiness" even as LeRobot writes it: nothing to train a policy on
    assert fails == (["No action features found -- cannot train any policy"] if name == "v30_video_only" else [])
