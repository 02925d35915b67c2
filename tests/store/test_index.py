"""The metadata index (store/index.py): listings read it instead of every zarr.json, and it never lies."""

import json

import numpy as np
import pytest

import sofdata
from sofdata.store import index, layout


def _write(store, eid, t=4):
    frames = np.random.default_rng(len(eid)).integers(0, 255, (t, 6, 7, 3), dtype=np.uint8)
    with store.episode_writer(eid, {"language": f"say {eid}"}) as wr:
        wr.append_frames(frames, np.arange(t) / 10.0)
        wr.commit()


def _flow(store, eid, version="v1", value=1.0):
    with store.product_writer(eid, layout.FLOW, version) as pw:
        pw.write(layout.FLOW, np.full((3, 2, 2, 2), value, np.float32))
        pw.write(layout.FLOW_INDEX, np.array([[0, 1], [1, 2], [2, 3]], np.int32))
        pw.commit({"config_hash": "c", "episode_committed_at": store.episode(eid).meta["committed_at"]})


@pytest.fixture(autouse=True)
def index_on(monkeypatch):
    monkeypatch.setenv("SOFDATA_STORE_INDEX", "1")  # opt-in (index.enabled)


@pytest.fixture
def trusting(monkeypatch):
    """Entries are trusted at once (no waiting out the racy window of freshly written files)."""
    monkeypatch.setattr(index, "RACY_S", 0.0)


def _reads(monkeypatch):
    """Count zarr.json files parsed by the store's listing (not the index's own shards)."""
    from sofdata.store import store as store_mod

    seen = []
    real = store_mod._read_attrs

    def counted(path):
        if layout.EPISODES in path.parts:  # episodes and their products, not the store's own zarr.json
            seen.append(path)
        return real(path)

    monkeypatch.setattr(store_mod, "_read_attrs", counted)
    return seen


def test_listing_reads_the_index_and_sees_every_change(tmp_path, monkeypatch, trusting, cli):
    store = sofdata.create_store(tmp_path / "s.zarr")
    for eid in ("a", "b", "c"):
        _write(store, eid)
    first = {e.id: e.meta for e in sofdata.open_store(store.root).episodes()}
    assert sorted(first) == ["a", "b", "c"]
    assert list((store.root / index.INDEX_DIR).glob("episodes-*.json"))

    seen = _reads(monkeypatch)
    again = {e.id: e.meta for e in sofdata.open_store(store.root).episodes()}
    assert again == first and seen == []  # all three from the index: no zarr.json parsed

    _write(store, "d")  # a new commit
    (store.root / layout.EPISODES / "b").rename(tmp_path / "b-gone")  # an episode removed by hand
    _flow(store, "a")  # a product committed
    ids = [e.id for e in sofdata.open_store(store.root).episodes()]
    assert ids == ["a", "c", "d"]
    assert [p.name for p in seen] == ["d"]  # only the new episode was read
    doc = json.loads(cli("inspect", store.root, "--json").output)
    assert {e["id"]: e["flows"] for e in doc["episodes"]} == {"a": ["v1"], "c": [], "d": []}
    assert sofdata.open_store(store.root).episode("a").product_lineage(layout.FLOW, "v1")["config_hash"] == "c"

    _flow(store, "a", value=2.0)  # no overwrite: the first commit stays
    with store.product_writer("a", layout.FLOW, "v1") as pw:  # an overwrite commit: a new lineage
        pw.write(layout.FLOW, np.zeros((3, 2, 2, 2), np.float32))
        pw.write(layout.FLOW_INDEX, np.zeros((3, 2), np.int32))
        pw.commit({"config_hash": "other"}, overwrite=True)
    assert sofdata.open_store(store.root).episode("a").product_lineage(layout.FLOW, "v1")["config_hash"] == "other"


def test_damage_after_indexing_is_seen_as_without_index(tmp_path, monkeypatch, trusting, caplog):
    store = sofdata.create_store(tmp_path / "s.zarr")
    for eid in ("a", "b"):
        _write(store, eid)
    assert len(sofdata.open_store(store.root).episodes()) == 2  # indexed
    meta = store.root / layout.EPISODES / "a" / "zarr.json"
    raw = meta.read_bytes()
    meta.write_bytes(b"\x00" * len(raw))  # same size, in place
    errors: list[str] = []
    assert [e.id for e in sofdata.open_store(store.root).episodes(errors=errors)] == ["b"]
    assert len(errors) == 1 and "episode a" in errors[0] and "corrupt metadata" in errors[0]
    monkeypatch.setenv("SOFDATA_STORE_INDEX", "0")
    errors_off: list[str] = []
    assert [e.id for e in sofdata.open_store(store.root).episodes(errors=errors_off)] == ["b"]
    assert errors_off == errors


def test_damaged_or_foreign_index_is_ignored_and_rebuilt(tmp_path, trusting):
    store = sofdata.create_store(tmp_path / "s.zarr")
    for eid in ("a", "b"):
        _write(store, eid)
    want = {e.id: e.meta for e in sofdata.open_store(store.root).episodes()}
    shards = sorted((store.root / index.INDEX_DIR).glob("episodes-*.json"))
    assert shards
    for i, f in enumerate(shards):  # garbage, JSON of another version, and a lie with a wrong stat
        f.write_bytes([b"\x00garbage", b'{"version": 99, "episodes": {}}'][i % 2])
    lie = store.root / index.INDEX_DIR / shards[0].name
    lie.write_text(json.dumps({"version": index.INDEX_VERSION,
                               "episodes": {"a": {"a:": [[1, 2, 3], {"num_frames": 999}]}}}))
    got = {e.id: e.meta for e in sofdata.open_store(store.root).episodes()}
    assert got == want
    assert {e.id: e.meta for e in sofdata.open_store(store.root).episodes()} == want  # rewritten, still right


def test_fresh_files_are_not_indexed_until_old_enough(tmp_path, monkeypatch):
    store = sofdata.create_store(tmp_path / "s.zarr")
    _write(store, "a")
    seen = _reads(monkeypatch)
    sofdata.open_store(store.root).episodes()
    sofdata.open_store(store.root).episodes()
    assert len(seen) == 2  # just written (within RACY_S): read from its zarr.json both times


def test_read_only_store_lists_without_writing_the_index(tmp_path, monkeypatch, trusting):
    store = sofdata.create_store(tmp_path / "s.zarr")
    _write(store, "a")

    def refuse(*_a, **_k):
        raise PermissionError("read-only file system")

    monkeypatch.setattr(index.os, "replace", refuse)
    assert [e.id for e in sofdata.open_store(store.root).episodes()] == ["a"]
    assert not list((store.root / index.INDEX_DIR).glob("episodes-*.json"))
