"""Eight SIGKILLs per store stage (ingest, flow, tokenize, proxies), each landing mid-run at a different moment; after a
rerun the store equals an uninterrupted run's, array for array (issue 14's kill-resume bar)."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fixtures import write_libero

import sofdata

KILLS = 8


def _run(args: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "sofdata", *args], check=True, capture_output=True, env=_env())


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(sofdata.__file__).parents[1])}


def _snapshot(store: Path) -> dict[str, object]:
    st = sofdata.open_store(store)
    out: dict[str, object] = {}
    for ep in st.episodes():
        out[f"{ep.id}/frames"] = ep.frames().tobytes()
        for v in ep.product_names("flow"):
            out[f"{ep.id}/flow/{v}"] = (ep.flow(v).tobytes(), ep.flow_index(v).tobytes())
        for v in ep.product_names("skills"):
            codes, starts = ep.skills(v)
            out[f"{ep.id}/skills/{v}"] = (codes.tobytes(), starts.tobytes())
        for v in ep.product_names("proxies"):
            out[f"{ep.id}/proxies/{v}"] = ep.proxy(tuple(map(int, v.split("x"))))[:].tobytes()
    return out


def _committed(store: Path, stage: str) -> int:
    """Items of ``stage`` visible (committed) in ``store``: episodes, or episodes holding the product."""
    eps = store / "episodes"
    if not eps.is_dir():
        return 0
    sub = {"ingest": None, "flow": "flow/v", "tokenize": "skills", "proxies": "proxies/16x16"}[stage]
    return sum(1 for ep in eps.iterdir() if ep.is_dir() and (sub is None or (ep / sub).is_dir()))


def _kill_midway(args: list[str], store: Path, stage: str, more: int) -> bool:
    """Start the stage and SIGKILL it once ``more`` further items are committed; True if the kill landed while
    it still ran (mid-run), False if it finished first."""
    target = _committed(store, stage) + more
    proc = subprocess.Popen([sys.executable, "-m", "sofdata", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=_env())
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline and _committed(store, stage) < target:
        time.sleep(0.005)
    alive = proc.poll() is None
    if alive:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return alive


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["ingest", "flow", "tokenize", "proxies"])
def test_eight_kills_then_rerun_equals_clean_run(tmp_path, stage):
    src = tmp_path / "in" / "many_demo.hdf5"
    src.parent.mkdir()
    write_libero(src, {i: 24 for i in range(40)}, h=48, w=48)
    clean = tmp_path / "clean.zarr"
    ingest = ["ingest", "libero", str(src), "--store"]
    flow = ["flow", "--estimator", "dis", "--preset", "ultrafast", "--name", "v", "--store"]
    _run([*ingest, str(clean)])
    if stage in ("flow", "tokenize"):
        _run([*flow, str(clean)])
    proxies = ["proxies", "--size", "16", "--size", "40x32", "--store"]
    if stage == "proxies":
        _run([*proxies, str(clean)])
    tok = tmp_path / "tok"
    if stage == "tokenize":
        _run(["train-tokenizer", "--store", str(clean), "--out", str(tok), "--preset", "tiny", "--steps", "20",
              "--horizon", "8"])
        _run(["tokenize", "--store", str(clean), "--tokenizer", str(tok)])
    want = _snapshot(clean)

    args = {"ingest": ingest, "flow": flow, "tokenize": ["tokenize", "--tokenizer", str(tok), "--store"],
            "proxies": proxies}[stage]
    killed = tmp_path / "killed.zarr"
    if stage != "ingest":  # the same inputs as the clean run: its store without this stage's products
        shutil.copytree(clean, killed)
        for ep in (killed / "episodes").iterdir():
            shutil.rmtree(ep / {"tokenize": "skills", "flow": "flow", "proxies": "proxies"}[stage], ignore_errors=True)
        if stage == "flow":
            shutil.rmtree(killed / "products" / "flow", ignore_errors=True)
            for ep in (killed / "episodes").iterdir():
                shutil.rmtree(ep / "skills", ignore_errors=True)
        shutil.rmtree(killed / "products" / "skills", ignore_errors=True)
        shutil.rmtree(killed / "products" / "proxies", ignore_errors=True)
    mid = 0
    for k in range(KILLS):  # each run resumes what the last left and is killed 1-3 commits later
        mid += _kill_midway([*args, str(killed)], killed, stage, more=1 + k % 3)
        if killed.exists():
            for eid, value in _snapshot(killed).items():  # whatever is visible is complete and right
                assert value == want[eid], eid
    _run([*args, str(killed)])
    assert _snapshot(killed) == want
    print(f"\n{stage}: {mid} of {KILLS} kills landed while the stage ran; rerun equals the clean run", end="")
    assert mid == KILLS, f"only {mid} of {KILLS} kills landed while the stage was running"
    staging = killed / ".staging"
    assert not staging.exists() or not any(staging.iterdir())
