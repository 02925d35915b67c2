"""Killing an ingest midway never leaves a half episode; the rerun ends where a clean run ends."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
from fixtures import write_libero

import sofdata


def _snapshot(store):
    st = sofdata.open_store(store)
    return {e.id: e.frames().sum(dtype=np.int64) for e in st.episodes()}


def test_sigkill_midway_then_rerun_equals_clean_run(tmp_path):
    src = tmp_path / "in" / "many_demo.hdf5"
    src.parent.mkdir()
    write_libero(src, {i: 40 for i in range(30)}, h=64, w=64)
    clean, killed = tmp_path / "clean.zarr", tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "sofdata", "ingest", "libero", str(src), "--store"]
    subprocess.run([*cmd, str(clean)], check=True, capture_output=True)

    proc = subprocess.Popen([*cmd, str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline:
        eps = killed / "episodes"
        if eps.is_dir() and sum(1 for p in eps.iterdir() if p.is_dir()) >= 3:
            break
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = _snapshot(killed)
    assert 0 < len(partial) < 30, "kill should land mid-run"
    full = _snapshot(clean)
    for eid, total in partial.items():  # every visible episode is complete
        assert full[eid] == total

    subprocess.run([*cmd, str(killed)], check=True, capture_output=True)
    assert _snapshot(killed) == full
    assert not list((killed / ".staging").iterdir()), "stale staging is cleaned by the next run"
