"""The episode index (store/index.py): listings read a few files, and an index lost, behind or stale is never
wrong, only slower."""

import json
import os
import shutil

import numpy as np
import pytest

import sofdata
from sofdata.bench.scale_episodes import count_file_ops
from sofdata.store import index, layout
from sofdata.store.status import store_status


@pytest.fixture(autouse=True)
def index_on(monkeypatch):
    monkeypatch.setenv(index.ENV, "1")


def _write(store, eid, t=4, language=None):
    frames = np.random.default_rng(len(eid)).integers(0, 255, (t, 6, 7, 3), dtype=np.uint8)
    with store.episode_writer(eid, {"language": language or f"say {eid}"}) as wr:
        wr.append_frames(frames, np.arange(t) / 10.0)
        return wr.commit(overwrite=True)


def _flow(store, eid, version="v1", value=1.0):
    with store.product_writer(eid, layout.FLOW, version) as pw:
        pw.write(layout.FLOW, np.full((3, 2, 2, 2), value, np.float32))
        pw.write(layout.FLOW_INDEX, np.array([[0, 1], [1, 2], [2, 3]], np.int32))
        pw.commit({"config_hash": "c", "episode_committed_at": store.episode(eid).meta["committed_at"]})


def _store(path, n, flow=True):
    store = sofdata.create_store(path)
    store.register_product(layout.FLOW, "v1", {"config_hash": "c"})
    for i in range(n):
        _write(store, f"e{i:03d}")
        if flow:
            _flow(store, f"e{i:03d}")
    store.save_index()
    return store


def _view(root):
    """What a fresh handle lists: {episode: (language, flow versions)}, from the tree when the index is off."""
    st = sofdata.open_store(root)
    view = {e.id: (e.language, tuple(e.product_names(layout.FLOW))) for e in st.episodes()}
    st.save_index()  # as every stage does at its end
    return view


def _tree_view(root, monkeypatch):
    with monkeypatch.context() as m:
        m.setenv(index.ENV, "0")
        return _view(root)


def _pending(root):
    pdir = root / index.INDEX_DIR / index.PENDING
    return sorted(p.name for p in pdir.iterdir() if not p.name.startswith(".")) if pdir.is_dir() else []


def _ops(fn):
    with count_file_ops() as ops:
        fn()
    return dict(ops)


@pytest.mark.parametrize("mode", ["trust", "1"])
def test_listing_costs_the_same_file_operations_for_3_and_30_episodes(tmp_path, monkeypatch, mode):
    """A listing, status and the planning of a store of 30 episodes make as many file operations as one of 3
    (trust mode): O(1) per stage, not per episode (counted, not timed); checked mode (the default) adds one
    ``stat`` per document looked up, and no more opens or listings."""
    monkeypatch.setenv(index.ENV, mode)
    counts = {}
    for n in (3, 30):
        store = _store(tmp_path / f"s{n}.zarr", n)
        _view(store.root)  # folds the commits in
        assert not _pending(store.root)
        root = store.root

        def plan(root=root):
            st = sofdata.open_store(root)
            eps = st.episodes()
            return [e.id for e in eps if not e.has_product(layout.FLOW, "v1")]

        assert plan() == []
        sofdata.open_store(root).summary()  # the sections of kinds never computed (skills, proxies), once
        counts[n] = (_ops(plan), _ops(lambda root=root: store_status(root)),
                     _ops(lambda root=root: sofdata.open_store(root).summary()))
    if mode == "1":
        for small, big in zip(counts[3], counts[30], strict=True):
            assert {k: v for k, v in small.items() if k != "stat"} == {k: v for k, v in big.items() if k != "stat"}
            assert big["stat"] - small["stat"] <= 4 * 27  # an episode, its flow, skills and proxies documents
        return
    assert counts[3] == counts[30], counts
    listing, status, summary = counts[30]
    # pending + episodes/; the store's zarr.json and 2 sections, each a snapshot and its log
    assert listing.get("listdir", 0) <= 2 and listing.get("open", 0) <= 5
    assert sum(status.values()) < 40 and sum(summary.values()) < 40


def test_ingest_and_flow_reruns_with_nothing_to_do_make_o1_store_operations(cli, tmp_path, monkeypatch):
    """Through the CLI: the store-side file operations of an ingest or flow rerun do not grow with episodes
    (the source side, fingerprinting every input file, does)."""
    from sofdata.bench.scale_episodes import write_tiny_trajectory

    monkeypatch.setenv(index.ENV, "trust")
    ops = {}
    for n in (2, 8):
        raw = tmp_path / f"raw{n}"
        for i in range(n):
            write_tiny_trajectory(raw / "traj_group0" / f"traj{i}", i, 3, 16)
        store = tmp_path / f"s{n}.zarr"
        cli("ingest", "bridge", raw, "--store", store)
        cli("flow", "--store", store, "--estimator", "dis", "--preset", "ultrafast")
        store_ops = {}
        for stage, args in (("ingest", ("ingest", "bridge", raw, "--store", store)),
                            ("flow", ("flow", "--store", store, "--estimator", "dis", "--preset", "ultrafast"))):
            seen = []
            real = os.scandir, os.listdir, os.stat

            def counted(fn, kind, seen=seen, store=store):
                def wrap(path=".", *a, **k):
                    if isinstance(path, (str, os.PathLike)) and str(store) in os.fspath(path):
                        seen.append(kind)
                    return fn(path, *a, **k)
                return wrap

            os.scandir, os.listdir, os.stat = counted(real[0], "list"), counted(real[1], "list"), counted(real[2], "stat")
            try:
                r = cli(*args)
            finally:
                os.scandir, os.listdir, os.stat = real
            assert "written" in r.output or "computed" in r.output
            store_ops[stage] = (seen.count("list"), seen.count("stat"))
        ops[n] = store_ops
    assert ops[2] == ops[8], ops


def test_index_lost_behind_or_stale_gives_the_tree_s_answer(tmp_path, monkeypatch):
    store = _store(tmp_path / "s.zarr", 4)
    root = store.root
    want = _tree_view(root, monkeypatch)
    assert _view(root) == want and (root / index.INDEX_DIR / "catalog-episodes.json").exists()

    shutil.rmtree(root / index.INDEX_DIR)  # lost: rebuilt from the tree
    assert _view(root) == want and (root / index.INDEX_DIR / "catalog-flow.json").exists()

    for name in ("catalog-episodes.json", "catalog-flow.json"):  # damaged or foreign: rebuilt
        (root / index.INDEX_DIR / name).write_bytes(b"\x00 not json")
    assert _view(root) == want
    (root / index.INDEX_DIR / "catalog-episodes.json").write_text(json.dumps({"version": 99, "entries": {"x": 1}}))
    assert _view(root) == want

    # behind: commits whose records were never folded in (the writer was killed before its stage's end)
    before = (root / index.INDEX_DIR / "catalog-flow.json").read_bytes()
    other = sofdata.open_store(root)
    _write(other, "e100")
    _flow(other, "e100")
    _flow(other, "e000", version="v2")
    # products have an intent record each; an episode has none (the listing's scandir sees it)
    assert (root / index.INDEX_DIR / "catalog-flow.json").read_bytes() == before and len(_pending(root)) == 2
    want = _tree_view(root, monkeypatch)
    assert want["e100"] == ("say e100", ("v1",)) and want["e000"][1] == ("v1", "v2")
    assert _view(root) == want and not _pending(root)  # and the listing folded them in

    # stale: episodes replaced, removed or added behind the index's back, a store copied elsewhere
    shutil.rmtree(root / layout.EPISODES / "e001")
    src = _store(tmp_path / "other.zarr", 1, flow=False)
    _write(src, "e777", language="copied in")
    shutil.copytree(src.root / layout.EPISODES / "e777", root / layout.EPISODES / "e777")
    shutil.copytree(src.root / layout.EPISODES / "e000", root / "e002.new")  # replaced (a new folder): no flow
    shutil.rmtree(root / layout.EPISODES / "e002")
    os.rename(root / "e002.new", root / layout.EPISODES / "e002")
    want = _tree_view(root, monkeypatch)
    assert "e001" not in want and want["e777"] == ("copied in", ()) and want["e002"] == ("say e000", ())
    assert _view(root) == want
    copy = tmp_path / "copy.zarr"
    shutil.copytree(root, copy)
    for ep in (copy / layout.EPISODES).iterdir():  # a copy, then its flow removed: new inodes, read again
        shutil.rmtree(ep / layout.FLOW, ignore_errors=True)
    assert all(v == () for _, v in _view(copy).values())


def test_a_commit_killed_around_its_rename_is_never_listed_wrongly(tmp_path, monkeypatch):
    """A product's intent record is written before its rename: killed between them (staging left, or gone),
    the product is not listed; nor is an episode killed before its rename; renamed but not folded in, both are."""
    from sofdata.store import writer

    store = _store(tmp_path / "s.zarr", 2)
    root = store.root
    real = writer._move_into_place

    def killed(*a, **k):
        raise KeyboardInterrupt  # dies after the intent record, before the rename

    monkeypatch.setattr(writer, "_move_into_place", killed)
    with pytest.raises(KeyboardInterrupt):
        _flow(store, "e000", version="v9")
    with pytest.raises(KeyboardInterrupt):
        _write(store, "e050")
    monkeypatch.setattr(writer, "_move_into_place", real)
    assert len(_pending(root)) == 1  # the product's (an episode has none: the listing's scandir sees it)
    view = _view(root)
    assert "e050" not in view and view["e000"][1] == ("v1",)
    assert len(_pending(root)) == 1  # its staging folder is there: in flight for all the index knows
    shutil.rmtree(root / layout.STAGING)  # what the next writer does with a dead writer's staging
    view = _view(root)
    assert "e050" not in view and view["e000"][1] == ("v1",)
    assert not _pending(root)  # resolved, folded in, deleted
    _flow(store, "e000", version="v9")
    assert _view(root)["e000"][1] == ("v1", "v9")


def test_two_handles_in_one_process_see_each_other_s_commits(tmp_path):
    store = _store(tmp_path / "s.zarr", 2)
    a, b = sofdata.open_store(store.root), sofdata.open_store(store.root)
    ep = a.episodes()[0]
    assert ep.product_names(layout.FLOW) == ["v1"]
    _flow(b, ep.id, version="v2")
    assert ep.product_names(layout.FLOW) == ["v1", "v2"] and ep.has_product(layout.FLOW, "v2")
    _write(b, "e009")
    assert "e009" in [e.id for e in a.episodes()]
    b.delete_episode("e009")
    assert "e009" not in [e.id for e in a.episodes()]


def test_source_records_through_the_index(cli, tmp_path):
    from fixtures import gradient_frames, write_video

    write_video(tmp_path / "a.mkv", gradient_frames(4, 16, 16))
    cli("ingest", "video", tmp_path / "a.mkv", "--store", tmp_path / "s.zarr")
    st = sofdata.open_store(tmp_path / "s.zarr")
    (key,) = st.source_records()
    assert st.source_record(key)["episodes"]
    assert "1 already present" in cli("ingest", "video", tmp_path / "a.mkv", "--store", tmp_path / "s.zarr").output
    st.forget_source(key)
    assert sofdata.open_store(tmp_path / "s.zarr").source_record(key) is None
    assert "1 already present" in cli("ingest", "video", tmp_path / "a.mkv", "--store", tmp_path / "s.zarr").output
    assert sofdata.open_store(tmp_path / "s.zarr").source_record(key)["episodes"]


def test_edits_in_place_are_seen_after_verify_and_the_index_off_drops_it(tmp_path, monkeypatch, cli):
    """Checked mode sees a product folder removed by hand at once; trust mode (no stat) once `sofdata verify`
    has read the tree; a writer with the index off drops it, so it is rebuilt when on."""
    store = _store(tmp_path / "s.zarr", 3)
    root = store.root
    _view(root)
    shutil.rmtree(layout.product_dir(root, "e001", layout.FLOW, "v1"))
    assert _view(root)["e001"][1] == ()  # checked (the default): its stat fails
    _flow(store, "e001")
    _view(root)
    monkeypatch.setenv(index.ENV, "trust")
    shutil.rmtree(layout.product_dir(root, "e001", layout.FLOW, "v1"))
    assert _view(root)["e001"][1] == ("v1",)  # trusted: the documented blind spot
    cli("verify", root)
    assert _view(root)["e001"][1] == ()
    monkeypatch.setenv(index.ENV, "1")
    with monkeypatch.context() as m:
        m.setenv(index.ENV, "0")
        _flow(sofdata.open_store(root), "e001")
        assert not (root / index.INDEX_DIR / "catalog-flow.json").exists()
    assert _view(root)["e001"][1] == ("v1",)


def test_read_only_store_lists_without_writing_the_index(tmp_path, monkeypatch):
    store = _store(tmp_path / "s.zarr", 2)
    shutil.rmtree(store.root / index.INDEX_DIR)
    want = _tree_view(store.root, monkeypatch)
    os.chmod(store.root, 0o555)
    try:
        assert _view(store.root) == want
    finally:
        os.chmod(store.root, 0o755)


@pytest.mark.parametrize("mode", ["0", "1", "trust"])
def test_disk_bytes_from_the_index_equal_the_walk(tmp_path, monkeypatch, mode):
    """`inspect`'s store size: with the index, the episodes' and products' bytes recorded at commit (or
    walked where it has none) plus a walk of the rest: the same figure as walking every file."""
    from sofdata.store.index import tree_bytes as walk_bytes

    store = _store(tmp_path / "s.zarr", 5)
    _flow(store, "e001", version="v2")
    shutil.rmtree(store.root / index.INDEX_DIR)  # e000..: figures from the records; after a rebuild: walked
    _write(store, "e010")
    monkeypatch.setenv(index.ENV, mode)
    for _ in range(2):
        st = sofdata.open_store(store.root)
        st.summary()
        assert st.disk_bytes() == walk_bytes(str(store.root))


def _snapshot(root, name):
    return json.loads((root / index.INDEX_DIR / f"catalog-{name}.json").read_bytes())


def _log(root, name):
    return root / index.INDEX_DIR / f"catalog-{name}.{_snapshot(root, name)['gen']}.log"


def test_a_save_appends_what_changed_whatever_the_store_s_size(tmp_path):
    """Folding one new product into the index writes one log line: about the same bytes for 3 episodes and
    for 30 (the digits of stamps and inodes aside), the snapshot untouched."""
    grew, snap = {}, {}
    for n in (3, 30):
        store = _store(tmp_path / f"s{n}.zarr", n)
        _view(store.root)
        before, size = _snapshot(store.root, "flow"), _log(store.root, "flow").stat().st_size
        _flow(store, "e001", version="v2")
        _view(store.root)
        assert _snapshot(store.root, "flow") == before
        grew[n] = _log(store.root, "flow").stat().st_size - size
        snap[n] = len(json.dumps(before))
        assert _view(store.root)["e001"][1] == ("v1", "v2")
    assert 0 < grew[30] < grew[3] + 64 and grew[30] < snap[30] / 10, (grew, snap)


def test_the_log_is_compacted_into_a_new_snapshot(tmp_path, monkeypatch):
    monkeypatch.setattr(index, "COMPACT_MIN", 1)  # every log longer than its snapshot
    store = _store(tmp_path / "s.zarr", 3)
    _view(store.root)
    gen = _snapshot(store.root, "flow")["gen"]
    for i in range(3):
        _flow(store, f"e00{i}", version="v2")
        _view(store.root)
    want = _tree_view(store.root, monkeypatch)
    assert _snapshot(store.root, "flow")["gen"] != gen  # compacted
    logs = sorted(p.name for p in (store.root / index.INDEX_DIR).glob("catalog-flow.*.log"))
    assert logs == [_log(store.root, "flow").name]  # the old log removed
    assert _view(store.root) == want and all(v == ("v1", "v2") for _, v in want.values())


def test_a_torn_log_line_is_skipped_and_a_lost_log_rebuilt(tmp_path, monkeypatch):
    store = _store(tmp_path / "s.zarr", 3)
    root = store.root
    _view(root)
    with open(_log(root, "flow"), "ab") as f:  # a writer killed in its write
        f.write(b'["e000",[123,{"v7"')
    assert _view(root) == _tree_view(root, monkeypatch)
    _flow(store, "e002", version="v3")  # the next writer ends the torn line and appends after it
    assert _view(root) == _tree_view(root, monkeypatch)
    lines = _log(root, "flow").read_bytes().split(b"\n")
    assert lines[-2].startswith(b'["e002"') and any(line.startswith(b'["e000",[123') for line in lines)
    assert sofdata.open_store(root).episode("e002").product_names(layout.FLOW) == ["v1", "v3"]
    _log(root, "flow").unlink()  # lost: the snapshot alone would be behind, so the section is rebuilt
    want = _tree_view(root, monkeypatch)
    assert _view(root) == want and want["e002"][1] == ("v1", "v3")


def test_a_version_4_catalog_is_read_then_written_as_version_5(tmp_path, monkeypatch):
    """An index written before the log (one JSON per section): read as it is (no episode's zarr.json opened,
    trust mode), then replaced by a snapshot and its log at the next save."""
    store = _store(tmp_path / "s.zarr", 4)
    root = store.root
    want = _view(root)
    for name in ("episodes", "flow"):
        doc = _snapshot(root, name)
        doc.pop("gen")
        doc["version"] = 4
        _log(root, name).unlink()
        (root / index.INDEX_DIR / f"catalog-{name}.json").write_text(json.dumps(doc))
    monkeypatch.setenv(index.ENV, "trust")
    st = sofdata.open_store(root)
    ops = _ops(lambda: [(e.id, e.product_names(layout.FLOW)) for e in st.episodes()])
    assert ops.get("open", 0) <= 5, ops  # the store's zarr.json, two snapshots (no log to open), no episode
    assert _view(root) == want
    for name in ("episodes", "flow"):
        assert _snapshot(root, name)["version"] == index.INDEX_VERSION and _log(root, name).exists()
