"""Integrity: every committed array carries crc32c chunk checksums and a record of the chunks written, so
damage is found (`sofdata verify`), read as an error naming the item (never as zeros), skipped by the stages,
and repaired so a rerun recomputes exactly what was damaged."""

from __future__ import annotations

import json
import os
import socket

import numpy as np
import pytest
from fixtures import write_libero

import sofdata
from sofdata.errors import DamagedDataError
from sofdata.store.integrity import CheckedArray
from sofdata.store.verify import verify_store


@pytest.fixture
def flowed(tmp_path, cli):
    """A store of 3 ingested episodes (one HDF5 source) with a DIS flow version."""
    src = tmp_path / "d_demo.hdf5"
    write_libero(src, {0: 40, 1: 40, 2: 40}, h=16, w=20)
    store = tmp_path / "s.zarr"
    cli("ingest", "libero", src, "--store", store)
    cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    return src, store


def _chunk(ep, name="frames", i=1):
    return ep.path / name / "c" / str(i) / "0" / "0" / "0"


def test_records_and_checksums_are_written(flowed):
    _, store = flowed
    st = sofdata.open_store(store)
    ep = st.episodes()[0]
    rec = ep.meta["integrity"]["arrays"]
    assert rec["frames"] == {"chunks": 3, "absent": []} and "timestamps" in rec and "actions" in rec
    meta = json.loads((ep.path / "frames" / "zarr.json").read_text())
    assert meta["codecs"][-1]["name"] == "crc32c"
    lineage = ep.product_lineage("flow", "dis-fast")
    assert set(lineage["integrity"]["arrays"]) == {"flow", "index"}
    report = verify_store(store)
    assert report.ok and report.episodes == 3 and report.products == 3 and report.unchecked == []
    assert report.bytes_checked > 0


def test_all_zero_chunks_are_recorded_absent_not_damage(tmp_path):
    st = sofdata.create_store(tmp_path / "s.zarr")
    frames = np.zeros((40, 8, 8, 3), np.uint8)
    frames[:16] = 200
    with st.episode_writer("e", {}) as w:
        w.append_frames(frames, np.arange(40) / 10)
        w.commit()
    ep = st.episode("e")
    assert ep.meta["integrity"]["arrays"]["frames"]["absent"] == ["c/1/0/0/0", "c/2/0/0/0"]
    np.testing.assert_array_equal(ep.frames(), frames)
    assert verify_store(st.root).ok


def test_deleted_chunk_is_an_error_and_repair_recomputes_exactly_it(flowed, cli):
    src, store = flowed
    st = sofdata.open_store(store)
    eps = st.episodes()
    bad = eps[1]
    _chunk(bad).unlink()
    with pytest.raises(DamagedDataError, match=f"episode {bad.id}: frames: chunk c/1/0/0/0 is missing"):
        bad.frames()
    np.testing.assert_array_equal(bad.frames(0, 16).shape, (16, 16, 20, 3))  # the chunks still there read
    assert isinstance(bad._array("frames"), CheckedArray)
    r = cli("verify", store, ok=False)
    assert r.exit_code == 1 and f"episode {bad.id}" in r.output and "c/1/0/0/0 is missing" in r.output
    assert "Traceback" not in r.output and "1 damaged" in r.output
    # a new flow version: the damaged episode fails with one line, the others land
    r = cli("flow", "--store", store, "--estimator", "farneback", ok=False)
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert sum(bad.id in line for line in r.output.splitlines()) == 1, r.output
    fb = st.resolve_product("flow", next(v.name for v in st.product_versions("flow") if v.name != "dis-fast"))
    assert [e.has_product("flow", fb) for e in st.episodes()] == [True, False, True]
    # repair: the episode goes, its source record too; ingest writes exactly it again, flow computes exactly it
    r = cli("verify", store, "--repair")
    assert "removed" in r.output and str(src) in r.output
    assert not st.has_episode(bad.id) and verify_store(store).ok
    r = cli("ingest", "libero", src, "--store", store)
    assert "1 episode(s) written" in r.output and "2 already present" in r.output
    r = cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    assert "dis-fast: 1 episode(s) computed" in r.output, r.output
    assert all(e.has_product("flow", "dis-fast") for e in st.episodes())
    np.testing.assert_array_equal(st.episode(bad.id).frames().shape, (40, 16, 20, 3))


def test_corrupted_chunk_fails_checksum(flowed, cli):
    _, store = flowed
    st = sofdata.open_store(store)
    bad = st.episodes()[2]
    f = _chunk(bad, i=0)
    data = bytearray(f.read_bytes())
    data[len(data) // 2: len(data) // 2 + 64] = os.urandom(64)
    f.write_bytes(bytes(data))
    with pytest.raises(DamagedDataError, match=f"episode {bad.id}: frames: a chunk is corrupt"):
        bad.frames()
    report = verify_store(store)
    assert [d.name for d in report.damaged] == [bad.id]
    assert "fails its crc32c checksum" in report.damaged[0].reasons[0]
    # a damaged product: flow noise in one episode; verify names the product, repair removes only it
    good = st.episodes()[0]
    pf = good.path / "flow" / "dis-fast" / "flow" / "c" / "0" / "0" / "0" / "0"
    pf.write_bytes(pf.read_bytes()[:-10])
    with pytest.raises(DamagedDataError, match="flow dis-fast/flow: a chunk is corrupt"):
        good.flow()
    report = verify_store(store, repair=True)
    assert sorted(d.kind for d in report.damaged) == ["episode", "product"]
    assert st.has_episode(good.id) and not good.has_product("flow", "dis-fast")
    r = cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    assert good.has_product("flow", "dis-fast") and "Traceback" not in r.output


def test_truncated_metadata(flowed, cli, caplog):
    _, store = flowed
    st = sofdata.open_store(store)
    eps = st.episodes()
    meta = eps[0].path / "zarr.json"
    meta.write_text(meta.read_text()[:50])
    lineage = eps[1].path / "flow" / "dis-fast" / "zarr.json"
    lineage.write_bytes(b"\x00\xff\xfe binary")
    arr_meta = eps[2].path / "timestamps" / "zarr.json"
    arr_meta.write_text("{")
    r = cli("inspect", store)
    assert "Traceback" not in r.output and "2 episodes" in r.output
    assert f"episode {eps[0].id} left out" in caplog.text  # a one-line warning on stderr
    with pytest.raises(DamagedDataError, match="timestamps"):
        eps[2].timestamps()
    report = verify_store(store)
    damaged = {d.name: d for d in report.damaged}
    assert set(damaged) == {eps[0].id, f"{eps[1].id}/flow/dis-fast", eps[2].id}
    assert "corrupt metadata" in damaged[eps[0].id].reasons[0]
    r = cli("verify", store, ok=False)
    assert r.exit_code == 1 and "3 damaged" in r.output and "Traceback" not in r.output


def test_binary_root_metadata_and_store_that_is_a_file(tmp_path, cli):
    root = tmp_path / "s.zarr"
    sofdata.create_store(root)
    (root / "zarr.json").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    for args in (("inspect", root), ("verify", root), ("flow", "--store", root, "--estimator", "dis")):
        r = cli(*args, ok=False)
        assert r.exit_code == 1 and "Traceback" not in r.output and "corrupt metadata" in r.output
        assert len([ln for ln in r.output.splitlines() if ln.strip()]) == 1, r.output
    f = tmp_path / "file.zarr"
    f.write_text("x")
    src = tmp_path / "d_demo.hdf5"
    write_libero(src, {0: 5})
    for args in (("inspect", f), ("ingest", "libero", src, "--store", f)):
        r = cli(*args, ok=False)
        assert r.exit_code == 1 and "is a file, not a store directory" in r.output and "Traceback" not in r.output


def test_corrupt_source_record_is_read_again(flowed, cli):
    src, store = flowed
    rec = next((store / "sources").glob("*.json"))
    rec.write_bytes(b"\xff\x00garbage")
    r = cli("ingest", "libero", src, "--store", store)
    assert "Traceback" not in r.output and "3 already present" in r.output
    assert json.loads(rec.read_text())["episodes"]  # rewritten by the ingest


def test_half_written_staging_and_old_stores(flowed, cli):
    _, store = flowed
    host = socket.gethostname().replace(".", "_")
    stage = store / ".staging" / f"ep.{host}.999999.deadbeef"
    (stage / "frames" / "c" / "0").mkdir(parents=True)
    (stage / "frames" / "c" / "0" / "0").write_bytes(b"half")
    report = verify_store(store)
    assert report.ok and any("interrupted writer" in s for s in report.staging)
    # an episode committed before records: it opens and reads, and verify says what it could not check
    st = sofdata.open_store(store)
    ep = st.episodes()[0]
    doc = json.loads((ep.path / "zarr.json").read_text())
    del doc["attributes"]["sofdata"]["integrity"]
    (ep.path / "zarr.json").write_text(json.dumps(doc))
    assert st.episode(ep.id).frames().shape == (40, 16, 20, 3)
    r = cli("verify", store, "--verbose", "--repair")
    assert "committed before chunk records" in r.output and f"episode {ep.id}" in r.output and "all intact" in r.output
    assert not stage.exists()


def test_ingest_rewrites_an_episode_with_damaged_metadata_and_training_skips_damage(flowed, cli, caplog):
    src, store = flowed
    st = sofdata.open_store(store)
    eps = st.episodes()
    (eps[0].path / "zarr.json").write_text("{")
    r = cli("ingest", "libero", src, "--store", store)
    assert "1 episode(s) written" in r.output and "re-ingesting" in caplog.text
    assert verify_store(store).ok
    from sofdata.skills.segments import load_segments

    _chunk(eps[1], "frames", 0).unlink()
    data = load_segments(st, "dis-fast", 8, 16)
    # demo_0 was written again (its old flow went with it), demo_1 is damaged: demo_2 is trained on
    assert data.episode_ids == [eps[2].id] and "left out of training" in caplog.text
    assert data.samples[:, 0].max() == 0  # positions of the episodes kept


def test_store_written_before_checksums_and_records(tmp_path, cli, monkeypatch):
    """A store from an older sofdata (no crc32c codec, no chunk record) opens, reads, and verify decodes its
    chunks instead; a noisy chunk there is one line naming the episode, not a blosc traceback."""
    from sofdata.store import layout, writer

    src = tmp_path / "d_demo.hdf5"
    write_libero(src, {0: 40, 1: 40}, h=16, w=20)
    with monkeypatch.context() as m:
        m.setattr(layout, "checksummed", lambda *codecs: list(codecs))
        m.setattr(writer, "chunk_record", lambda _path: None)
        cli("ingest", "libero", src, "--store", tmp_path / "s.zarr")
    st = sofdata.open_store(tmp_path / "s.zarr")
    eps = st.episodes()
    assert "crc32c" not in (eps[0].path / "frames" / "zarr.json").read_text() and not eps[0].meta.get("integrity")
    report = verify_store(st.root)
    assert report.ok and any("committed before chunk records" in u for u in report.unchecked)
    assert any("no checksums" in u for u in report.unchecked)
    f = _chunk(eps[1], i=0)
    data = bytearray(f.read_bytes())
    data[20:80] = os.urandom(60)
    f.write_bytes(bytes(data))
    report = verify_store(st.root)
    assert [d.name for d in report.damaged] == [eps[1].id] and "cannot be decoded" in report.damaged[0].reasons[0]
    with pytest.raises(DamagedDataError, match=f"episode {eps[1].id}: frames: a chunk is corrupt"):
        eps[1].frames()
    r = cli("flow", "--store", st.root, "--estimator", "dis", "--preset", "fast", ok=False)
    assert r.exit_code != 0 and "Traceback" not in r.output and len(r.output.splitlines()) < 6, r.output
    assert st.episode(eps[0].id).has_product("flow", "dis-fast")


def test_damaged_version_record_is_replaced(flowed, cli, caplog):
    _, store = flowed
    rec = store / "products" / "flow" / "dis-fast" / "zarr.json"
    rec.write_text("{")
    assert [d.kind for d in verify_store(store).damaged] == ["version record"]
    r = cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    assert "Traceback" not in r.output and "left out" in caplog.text
    assert verify_store(store).ok and json.loads(rec.read_text())["attributes"]["sofdata"]["name"] == "dis-fast"
