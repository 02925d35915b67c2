"""Concurrent use of one store: lock-free commits with an honest count, and stages that say whom they saw."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fixtures import write_libero

import sofdata
from sofdata.ingest.stage import IngestOptions, ingest_unit
from sofdata.sources.base import get_source
from sofdata.store.writers import other_writers, writing

ROOT = Path(__file__).resolve().parents[2]


def test_lost_commit_race_is_already_present_not_written(tmp_path):
    src = tmp_path / "d_demo.hdf5"
    write_libero(src, {0: 20})
    store = sofdata.open_store(tmp_path / "s.zarr", create=True)
    source = get_source("libero")
    (unit,) = source.units([src])
    other = sofdata.open_store(tmp_path / "s.zarr")

    def commit_elsewhere_first(_n):  # another process commits the same episode while this one reads it
        eid = f"{unit.name}.demo_0"
        if not other.has_episode(eid):
            with other.episode_writer(eid, {"source_fingerprint": "other"}) as w:
                w.append_frames(__import__("numpy").zeros((2, 8, 8, 3), "uint8"), [0.0, 0.1])
                w.commit()

    res = ingest_unit(store, source, unit, IngestOptions(), on_frames=commit_elsewhere_first)
    assert res.written == [] and res.raced == [f"{unit.name}.demo_0"] and res.skipped == res.raced
    assert res.errors == [] and res.frames == 0


@pytest.mark.slow  # two CLI processes ingesting 2 x 960 frames: 10-70 s on a shared 2-core machine
def test_two_identical_ingests_in_two_processes_count_8_written(tmp_path):
    src = tmp_path / "d_demo.hdf5"
    write_libero(src, {i: 120 for i in range(8)}, h=96, w=128)  # long enough for the two runs to overlap
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "sofdata", "ingest", "libero", str(src), "--store", str(tmp_path / "s.zarr")]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
             for _ in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    counts = [re.search(r"(\d+) episode\(s\) written .*?, (\d+) already present", o) for o in outs]
    assert all(counts), outs
    written = sum(int(m.group(1)) for m in counts)
    present = sum(int(m.group(2)) for m in counts)
    assert (written, present) == (8, 8), outs
    assert len(sofdata.open_store(tmp_path / "s.zarr").episodes()) == 8


def test_a_stage_says_who_else_writes(tmp_path, cli, caplog):
    src = tmp_path / "d_demo.hdf5"
    write_libero(src, {0: 6})
    store = sofdata.open_store(tmp_path / "s.zarr", create=True)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        host = __import__("socket").gethostname().replace(".", "_")
        wdir = store.root / ".writers"
        wdir.mkdir()
        (wdir / f"flow.{host}.{sleeper.pid}.abcd1234").write_text(json.dumps({"started_at": time.time()}))
        (wdir / f"ingest.{host}.999999.deadbeef").write_text("{}")  # a writer that is gone
        assert len(other_writers(store.root)) == 1
        cli("ingest", "libero", src, "--store", store.root)
        assert f"flow (pid {sleeper.pid}" in caplog.text and "already present here" in caplog.text
        assert not (wdir / f"ingest.{host}.999999.deadbeef").exists()
        with writing(store, "tokenize") as others:
            assert len(others) == 1 and len(list(wdir.iterdir())) == 2
        assert len(list(wdir.iterdir())) == 1
    finally:
        sleeper.kill()
        sleeper.wait()


def test_dask_dashboard_binds_localhost(monkeypatch):
    import distributed

    from sofdata.parallel import dask_runner

    seen = {}

    class FakeCluster:
        def __init__(self, **kw):
            seen.update(kw)

        def close(self):
            pass

    class FakeClient:
        def __init__(self, cluster):
            pass

        def close(self):
            pass

    monkeypatch.setitem(sys.modules, "bokeh", __import__("types").ModuleType("bokeh"))  # as if installed
    monkeypatch.setattr(distributed, "LocalCluster", FakeCluster)
    monkeypatch.setattr(distributed, "Client", FakeClient)
    monkeypatch.delenv("SOFDATA_DASHBOARD", raising=False)
    with dask_runner.dask_client(1, None):
        pass
    assert seen["dashboard_address"] == "127.0.0.1:0"
    monkeypatch.setenv("SOFDATA_DASHBOARD", "0.0.0.0:8787")
    with dask_runner.dask_client(1, None):
        pass
    assert seen["dashboard_address"] == "0.0.0.0:8787"
