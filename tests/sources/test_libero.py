import json

import h5py
import numpy as np
import pytest
from fixtures import write_libero

import sofdata
from sofdata.sources.libero import language_from_filename


def test_ingest_roundtrip_bit_exact_upright_and_numeric_order(tmp_path, cli):
    f = tmp_path / "open_the_drawer_demo.hdf5"
    frames = write_libero(f, {0: 7, 2: 5, 10: 6}, num_samples_as_str=True)
    cli("ingest", "libero", f, "--store", tmp_path / "s.zarr")
    st = sofdata.open_store(tmp_path / "s.zarr")
    eps = st.episodes()
    assert len(eps) == 3
    by_key = {e.meta["source_key"]: e for e in eps}
    assert sorted(by_key) == ["demo_0", "demo_10", "demo_2"]
    for i in (0, 2, 10):
        ep = by_key[f"demo_{i}"]
        np.testing.assert_array_equal(ep.frames(), frames[i])  # upright, bit-exact
        assert ep.meta["transform"] == "vflip"
        assert ep.language == "open the drawer"
        assert ep.actions().shape == (len(frames[i]), 7)
        assert ep.actions().dtype == np.float32
        assert ep.actions()[0, 0] == pytest.approx(-1 + i)
        assert set(ep.states()) == {"joint_states", "gripper_states"}
        assert ep.timestamps()[1] == pytest.approx(1 / 20)
    # the top row of the upright image is dark in the red channel (gradient fixture)
    assert by_key["demo_0"].frames()[0, 0, :, 0].max() < by_key["demo_0"].frames()[0, -1, :, 0].min()


def test_opencv_convention_not_flipped(tmp_path, cli):
    f = tmp_path / "x_demo.hdf5"
    frames = write_libero(f, {0: 4}, convention="opencv")
    cli("ingest", "libero", f, "--store", tmp_path / "s.zarr")
    ep = sofdata.open_store(tmp_path / "s.zarr").episodes()[0]
    np.testing.assert_array_equal(ep.frames(), frames[0])
    assert ep.meta["transform"] == "none"


@pytest.mark.parametrize(
    "name, expected",
    [
        ("open_the_top_drawer_and_put_the_bowl_inside_demo.hdf5", "open the top drawer and put the bowl inside"),
        ("KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_demo.hdf5",
         "turn on the stove and put the moka pot on it"),
        ("LIVING_ROOM_SCENE10_put_the_box_in_the_basket_demo.hdf5", "put the box in the basket"),
        ("STUDY_SCENE1_pick_up_the_book_demo.hdf5", "pick up the book"),
    ],
)
def test_language_from_filename(tmp_path, name, expected):
    from pathlib import Path

    assert language_from_filename(Path(name)) == expected


def test_language_from_filename_when_no_problem_info(tmp_path, cli):
    f = tmp_path / "KITCHEN_SCENE10_close_the_microwave_demo.hdf5"
    write_libero(f, {0: 3}, language=None)
    cli("ingest", "libero", f, "--store", tmp_path / "s.zarr")
    assert sofdata.open_store(tmp_path / "s.zarr").episodes()[0].language == "close the microwave"


def test_camera_option_and_resize(tmp_path, cli):
    f = tmp_path / "t_demo.hdf5"
    write_libero(f, {0: 3}, h=32, w=40)
    cli("ingest", "libero", f, "--store", tmp_path / "s.zarr", "--camera", "eye_in_hand_rgb", "--resize", "16x20")
    ep = sofdata.open_store(tmp_path / "s.zarr").episodes()[0]
    assert ep.frames().shape == (3, 16, 20, 3)
    assert ep.meta["camera"] == "eye_in_hand_rgb"
    assert ep.meta["transform"] == "vflip+resize16x20"


def test_bad_inputs_reported_rest_ingested(tmp_path, cli):
    good = tmp_path / "good_demo.hdf5"
    write_libero(good, {0: 4, 1: 4, 2: 4}, bad_actions_demo=1, missing_camera_demo=2)
    notes = tmp_path / "notes_demo.hdf5"
    notes.write_text("this is not hdf5")
    truncated = tmp_path / "trunc_demo.hdf5"
    write_libero(truncated, {0: 20})
    truncated.write_bytes(truncated.read_bytes()[:3000])
    missing = tmp_path / "missing_demo.hdf5"
    r = cli("ingest", "libero", good, notes, truncated, missing, "--store", tmp_path / "s.zarr", ok=False)
    assert r.exit_code == 1
    err_lines = [line for line in r.output.splitlines() if line.startswith("ERROR")]
    assert len(err_lines) == 5, r.output
    text = " ".join(err_lines)
    assert "[demo_1]" in text and "4 frames but 3 actions" in text
    assert "[demo_2]" in text and "no camera 'agentview_rgb'" in text
    assert "notes_demo.hdf5" in text and "trunc_demo.hdf5" in text and "missing_demo.hdf5: file not found" in text
    assert "Traceback" not in r.output
    st = sofdata.open_store(tmp_path / "s.zarr")
    assert [e.meta["source_key"] for e in st.episodes()] == ["demo_0"]


def test_rerun_is_noop_and_new_files_only(tmp_path, cli):
    a, b = tmp_path / "a_demo.hdf5", tmp_path / "b_demo.hdf5"
    write_libero(a, {0: 3, 1: 3})
    store = tmp_path / "s.zarr"
    cli("ingest", "libero", tmp_path, "--store", store)
    st = sofdata.open_store(store)
    first = {e.id: e.meta["committed_at"] for e in st.episodes()}
    r = cli("ingest", "libero", tmp_path, "--store", store)
    assert "0 episode(s) written" in r.output and "2 already present" in r.output
    write_libero(b, {0: 3})
    r = cli("ingest", "libero", tmp_path, "--store", store)
    assert "1 episode(s) written" in r.output
    now = {e.id: e.meta["committed_at"] for e in sofdata.open_store(store).episodes()}
    assert len(now) == 3 and all(now[k] == v for k, v in first.items())
    r = cli("ingest", "libero", tmp_path, "--store", store, "--dry-run")
    assert r.output.count("done (skip)") == 2
    r = cli("ingest", "libero", a, "--store", store, "--overwrite")
    assert "2 episode(s) written" in r.output


def test_modified_file_is_reingested(tmp_path, cli):
    a = tmp_path / "a_demo.hdf5"
    write_libero(a, {0: 3})
    store = tmp_path / "s.zarr"
    cli("ingest", "libero", a, "--store", store)
    with h5py.File(a, "a") as f:
        f["data/demo_0/obs/agentview_rgb"][...] = 0
    cli("ingest", "libero", a, "--store", store)
    assert sofdata.open_store(store).episodes()[0].frames().max() == 0


def test_episode_metadata_matches_schema(tmp_path, cli):
    import jsonschema

    from sofdata.store.schemas import load_schema

    f = tmp_path / "a_demo.hdf5"
    write_libero(f, {0: 3})
    cli("ingest", "libero", f, "--store", tmp_path / "s.zarr")
    st = sofdata.open_store(tmp_path / "s.zarr")
    jsonschema.validate(st.meta, load_schema("store"))
    jsonschema.validate(st.episodes()[0].meta, load_schema("episode"))
    doc = json.loads(cli("inspect", tmp_path / "s.zarr", "--json").output)
    jsonschema.validate(doc, load_schema("inspect"))
    assert doc["episodes"][0]["num_frames"] == 3
