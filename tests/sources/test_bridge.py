"""BridgeData V2 raw folders and out.npy, written here with cv2 and pickle (plus a malicious pickle)."""

import os
import pickle

import cv2
import numpy as np
import pytest
from ros_fixtures import smooth_rgb

import sofdata
from sofdata.errors import UnsafeInputError
from sofdata.sources.safe_pickle import safe_load


def write_traj(traj, t=5, dict_actions=True, lang=True, drop_image=None):
    (traj / "images0").mkdir(parents=True)
    for i in range(t + 1):
        if i != drop_image:
            cv2.imwrite(str(traj / "images0" / f"im_{i}.jpg"), smooth_rgb(i)[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 98])
    acts = [np.full(7, i, np.float32) for i in range(t)]
    with open(traj / "policy_out.pkl", "wb") as f:
        pickle.dump([{"actions": a, "new_robot_transform": np.eye(4)} for a in acts] if dict_actions else acts, f)
    with open(traj / "obs_dict.pkl", "wb") as f:
        pickle.dump({"full_state": np.zeros((t + 1, 7)), "qpos": np.ones((t + 1, 6)),
                     "time_stamp": 1000.0 + 0.2 * np.arange(t + 1), "eef_transform": np.zeros((t + 1, 4, 4))}, f)
    with open(traj / "agent_data.pkl", "wb") as f:
        pickle.dump({"traj_ok": True, "term_t": t}, f)
    if lang:
        (traj / "lang.txt").write_text("put the spoon in the pot\nconfidence: 1\n")


def raw_root(tmp_path):
    base = tmp_path / "bridge" / "datacol1_toykitchen1" / "put_spoon" / "00" / "2022-05-01_10-00-00" / "raw"
    write_traj(base / "traj_group0" / "traj0")
    write_traj(base / "traj_group0" / "traj1", dict_actions=False, lang=False)
    write_traj(base / "traj_group1" / "traj0", t=3)
    return tmp_path / "bridge"


def test_raw_layout(tmp_path, cli):
    root = raw_root(tmp_path)
    cli("ingest", "bridge", root, "--store", tmp_path / "s.zarr")
    eps = sofdata.open_store(tmp_path / "s.zarr").episodes()
    assert len(eps) == 3
    by = {(e.meta["source"].split("/")[-2], e.meta["source"].split("/")[-1]): e for e in eps}
    ep = by[("traj_group0", "traj0")]
    assert ep.num_frames == 6 and ep.language == "put the spoon in the pot"
    assert ep.actions().shape == (5, 7) and ep.actions()[3, 0] == 3
    assert np.abs(ep.frames()[2].astype(int) - smooth_rgb(2)).mean() < 3  # RGB order kept
    np.testing.assert_allclose(ep.timestamps(), 0.2 * np.arange(6))
    assert set(ep.states()) == {"full_state", "qpos"}
    plain = by[("traj_group0", "traj1")]
    assert plain.actions().shape == (5, 7) and plain.language == ""
    assert by[("traj_group1", "traj0")].num_frames == 4


def test_missing_images_and_malicious_pickle(tmp_path, cli):
    write_traj(tmp_path / "raw" / "traj_group0" / "traj0", drop_image=2)
    evil_dir = tmp_path / "raw" / "traj_group0" / "traj1"
    write_traj(evil_dir)
    marker = tmp_path / "PWNED"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    with open(evil_dir / "policy_out.pkl", "wb") as f:
        pickle.dump([Evil()], f)
    write_traj(tmp_path / "raw" / "traj_group0" / "traj2")
    r = cli("ingest", "bridge", tmp_path / "raw", "--store", tmp_path / "s.zarr", ok=False)
    assert r.exit_code == 1
    assert "images missing for t = [2]" in r.output
    assert "refusing to unpickle" in r.output and "system" in r.output
    assert not marker.exists(), "the pickle's payload must never run"
    assert len(sofdata.open_store(tmp_path / "s.zarr").episodes()) == 1


def test_restricted_unpickler_allows_numpy_only(tmp_path):
    ok = tmp_path / "ok.pkl"
    ok.write_bytes(pickle.dumps({"a": np.arange(3), "b": [np.float32(1), (1, 2)], "c": {"d": "x"}}))
    assert safe_load(ok)["a"].tolist() == [0, 1, 2]
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps(pytest.approx))
    with pytest.raises(UnsafeInputError, match="refusing"):
        safe_load(bad)


def test_numpy_layout(tmp_path, cli):
    trajs = []
    for k in range(2):
        obs = [{"images0": smooth_rgb(i), "state": np.full(7, i, np.float32), "time_stamp": i} for i in range(4)]
        trajs.append({"observations": obs, "next_observations": obs, "actions": [np.full(7, k)] * 3,
                      "terminals": [0, 0, 1], "language": ["open the drawer" if k else ""]})
    arr = np.empty(len(trajs), dtype=object)
    arr[:] = trajs
    (tmp_path / "train").mkdir()
    np.save(tmp_path / "train" / "out.npy", arr, allow_pickle=True)
    cli("ingest", "bridge", tmp_path / "train", "--store", tmp_path / "s.zarr")
    eps = sofdata.open_store(tmp_path / "s.zarr").episodes()
    assert [e.num_frames for e in eps] == [4, 4]
    np.testing.assert_array_equal(eps[1].frames()[3], smooth_rgb(3))
    assert eps[1].language == "open the drawer" and eps[1].actions().shape == (3, 7)


def test_wrong_types_and_odd_group_names(tmp_path, cli):
    """Pickles of the wrong type fail their trajectory in one line, the rest of a multi-folder ingest goes on;
    group folders named with spaces or non-ASCII are sanitised into the episode id."""
    raw = tmp_path / "raw"
    bad = {}
    for k, (fname, obj) in enumerate([("obs_dict.pkl", [1, 2]), ("obs_dict.pkl", 7), ("obs_dict.pkl", None),
                                      ("policy_out.pkl", 3.5), ("policy_out.pkl", [{"no": 1}]),
                                      ("policy_out.pkl", [np.zeros(7), np.zeros(3)])]):
        write_traj(raw / f"bad{k}" / "traj0", t=2)
        (raw / f"bad{k}" / "traj0" / fname).write_bytes(pickle.dumps(obj))
        bad[k] = raw / f"bad{k}" / "traj0" / fname
    write_traj(raw / "grüne Gruppe 1" / "traj0", t=2)
    write_traj(raw / "group two" / "traj0", t=2)
    # obs_dict values that are not per-frame arrays are ignored, not fatal
    write_traj(raw / "odd_obs" / "traj0", t=2)
    (raw / "odd_obs" / "traj0" / "obs_dict.pkl").write_bytes(pickle.dumps(
        {"qpos": np.ones((3, 6)), "ragged": [[1], [1, 2]], "note": "x", 5: np.ones((3, 2))}))
    np.save(tmp_path / "bad.npy", np.array(5, dtype=object), allow_pickle=True)
    r = cli("ingest", "bridge", raw, tmp_path / "bad.npy", "--store", tmp_path / "s.zarr", ok=False)
    assert r.exit_code == 1 and "Traceback" not in r.output
    for f in bad.values():
        assert sum(str(f) in line for line in r.output.splitlines()) == 1, r.output
    assert "bad.npy: holds" in r.output
    eps = sofdata.open_store(tmp_path / "s.zarr").episodes()
    assert sorted(e.meta["source"].split("/")[-2] for e in eps) == ["group two", "grüne Gruppe 1", "odd_obs"]
    assert any(e.id.startswith("gr_ne_Gruppe_1-traj0") or "Gruppe_1" in e.id for e in eps), [e.id for e in eps]
    assert set(next(e for e in eps if "odd_obs" in e.meta["source"]).states()) == {"qpos"}
