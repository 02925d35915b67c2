"""Listings the episode index answers build no per-episode group paths (pathlib was half of `status`'s CPU),
and with the index off the same listings read the tree's groups and give the same answers."""

import numpy as np
import pytest

import sofdata
from sofdata.store import index, layout
from sofdata.store.lineage import is_current
from sofdata.store.status import store_status


def _store(path, n):
    store = sofdata.create_store(path)
    store.register_product(layout.FLOW, "v1", {"config_hash": "c"})
    for i in range(n):
        eid = f"e{i:03d}"
        with store.episode_writer(eid, {"language": f"say {eid}"}) as wr:
            wr.append_frames(np.full((4, 6, 7, 3), i, np.uint8), np.arange(4) / 10.0)
            wr.commit()
        with store.product_writer(eid, layout.FLOW, "v1") as pw:
            pw.write(layout.FLOW, np.full((3, 2, 2, 2), 1.0, np.float32))
            pw.write(layout.FLOW_INDEX, np.array([[0, 1], [1, 2], [2, 3]], np.int32))
            pw.commit({"config_hash": "c", "episode_committed_at": store.episode(eid).meta["committed_at"]})
    store.save_index()


def _counted(monkeypatch):
    calls = {"episode_dir": 0, "product_dir": 0}
    for name in calls:
        real = getattr(layout, name)

        def wrap(*a, _real=real, _name=name, **k):
            calls[_name] += 1
            return _real(*a, **k)

        monkeypatch.setattr(layout, name, wrap)
    return calls


def _listings(root):
    st = sofdata.open_store(root)
    rows = store_status(root)
    summary = st.summary()
    missing = [e.id for e in st.episodes() if not is_current(e, layout.FLOW, "v1", "c")]
    return rows, summary, missing


@pytest.mark.parametrize("mode", ["1", "trust"])
def test_indexed_listings_build_no_group_path_per_episode(tmp_path, monkeypatch, mode):
    monkeypatch.setenv(index.ENV, mode)
    _store(tmp_path / "s.zarr", 12)
    _listings(tmp_path / "s.zarr")  # the index takes everything the tree had
    calls = _counted(monkeypatch)
    rows, summary, missing = _listings(tmp_path / "s.zarr")
    assert calls == {"episode_dir": 0, "product_dir": 0}
    assert [r["state"] for r in rows][:2] == ["done", "done"]
    assert rows[1]["summary"] == {"episodes": "12/12", "stale": 0}
    assert len(summary["episodes"]) == 12 and all(e["flows"] == ["v1"] for e in summary["episodes"])
    assert missing == []


def test_index_off_reads_the_tree_and_answers_the_same(tmp_path, monkeypatch):
    monkeypatch.setenv(index.ENV, "1")
    _store(tmp_path / "s.zarr", 5)
    with_index = _listings(tmp_path / "s.zarr")
    monkeypatch.setenv(index.ENV, "0")
    calls = _counted(monkeypatch)
    without = _listings(tmp_path / "s.zarr")
    assert calls["episode_dir"] >= 5 and calls["product_dir"] >= 5  # the tree's groups were read
    assert without == with_index
