import json
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sofdata
from sofdata.errors import ProductError, StoreError
from sofdata.store import layout


def _write(store, eid, t=5, h=6, w=7, actions=True):
    frames = np.random.default_rng(len(eid)).integers(0, 255, (t, h, w, 3), dtype=np.uint8)
    with store.episode_writer(eid, {"language": eid}) as wr:
        wr.append_frames(frames, np.arange(t) / 10.0)
        if actions:
            wr.set_actions(np.ones((t, 4)))
        wr.commit()
    return frames


@settings(max_examples=15, deadline=None)
@given(t=st.integers(1, 40), h=st.integers(1, 9), w=st.integers(1, 9), split=st.integers(1, 17))
def test_roundtrip_any_shape_and_append_pattern(tmp_path_factory, t, h, w, split):
    store = sofdata.create_store(tmp_path_factory.mktemp("s") / "s.zarr")
    frames = np.random.default_rng(t).integers(0, 255, (t, h, w, 3), dtype=np.uint8)
    with store.episode_writer("e", {}) as wr:
        for s in range(0, t, split):
            wr.append_frames(frames[s : s + split], np.arange(s, min(t, s + split)) * 0.5)
        wr.commit()
    ep = sofdata.open_store(store.root).episode("e")
    np.testing.assert_array_equal(ep.frames(), frames)
    np.testing.assert_allclose(ep.timestamps(), np.arange(t) * 0.5)
    assert ep.num_frames == t and ep.actions() is None


def test_exception_inside_writer_leaves_nothing(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    with pytest.raises(RuntimeError):
        with store.episode_writer("e", {}) as wr:
            wr.append_frames(np.zeros((3, 4, 4, 3), np.uint8), np.arange(3.0))
            raise RuntimeError("boom")
    assert store.episode_ids() == []
    assert not any((store.root / layout.STAGING).iterdir())


def test_frame_action_length_mismatch_rejected(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    with store.episode_writer("e", {}) as wr:
        wr.append_frames(np.zeros((5, 4, 4, 3), np.uint8), np.arange(5.0))
        wr.set_actions(np.zeros((2, 3)))
        with pytest.raises(StoreError, match="5 frames but 2 actions"):
            wr.commit()
    assert store.episode_ids() == []


@pytest.mark.parametrize("bad", ["../x", "a/b", ".hidden", "", "a..b", "x" * 300, "é"])
def test_episode_ids_cannot_escape(tmp_path, bad):
    store = sofdata.create_store(tmp_path / "s.zarr")
    with pytest.raises(StoreError, match="invalid episode id"):
        store.episode_writer(bad, {})


def test_sanitize_makes_valid_ids():
    for text in ["../../etc/passwd", "a b/c", "...", "demo_3", "ÄÖ"]:
        assert layout.is_valid_id(layout.sanitize_id(text))


def test_unknown_schema_version_fails_clearly(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    doc = json.loads((store.root / "zarr.json").read_text())
    doc["attributes"]["sofdata"]["schema_version"] = 99
    (store.root / "zarr.json").write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="schema_version 99"):
        sofdata.open_store(store.root)
    with pytest.raises(StoreError, match="no sofdata store"):
        sofdata.open_store(tmp_path / "nope.zarr")


def test_product_versions_side_by_side_and_resolution(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    _write(store, "e")
    with pytest.raises(ProductError, match="no flow version yet"):
        store.resolve_product("flow", None)
    for name, value in (("dis-a", 1.0), ("dis-b", 2.0)):
        store.register_product("flow", name, {"estimator": "dis"})
        with store.product_writer("e", "flow", name) as pw:
            pw.append("flow", np.full((4, 6, 7, 2), value, np.float16))
            pw.write("index", np.zeros((4, 2), np.int32))
            pw.commit({"version": name})
    ep = store.episode("e")
    assert ep.product_names("flow") == ["dis-a", "dis-b"]
    assert ep.flow("dis-b")[0, 0, 0, 0] == 2.0
    with pytest.raises(ProductError, match="pass --flow NAME"):
        ep.flow()


def _parallel_writer(args):
    root, eid = args
    store = sofdata.open_store(root)
    return eid, int(_write(store, eid, t=33, h=16, w=16).sum())


def test_parallel_writers_distinct_episodes(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    ids = [f"ep{i}" for i in range(8)]
    with ProcessPoolExecutor(4) as pool:
        sums = dict(pool.map(_parallel_writer, [(str(store.root), e) for e in ids]))
    reopened = sofdata.open_store(store.root)
    assert reopened.episode_ids() == sorted(ids)
    for ep in reopened.episodes():
        assert int(ep.frames().sum()) == sums[ep.id]
