"""Scale-out: a real Dask scheduler with two workers (one killed mid-run), and torchrun DDP."""

import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from fixtures import write_libero

import sofdata

BIN = Path(sys.executable).parent


def _spawn(args, **kw):
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, **kw)


def _kill(proc):
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


@contextmanager
def _cluster(where: Path):
    """A real Dask scheduler and two single-thread workers, each its own process group (so that one can be
    SIGKILLed with its nanny)."""
    sched_file = where / "scheduler.json"
    sched_file.unlink(missing_ok=True)
    sched = _spawn([BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                    "--scheduler-file", sched_file])
    workers = [_spawn([BIN / "dask", "worker", "--scheduler-file", sched_file, "--nthreads", "1", "--nworkers", "1",
                       "--no-dashboard", "--host", "127.0.0.1"]) for _ in range(2)]
    try:
        deadline = time.time() + 60
        while not sched_file.exists() and time.time() < deadline:
            time.sleep(0.1)
        import json

        address = json.loads(sched_file.read_text())["address"]
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        yield address, workers
    finally:
        for p in [*workers, sched]:
            _kill(p)


@pytest.fixture
def dask_cluster(tmp_path):
    with _cluster(tmp_path) as cluster:
        yield cluster


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Input files and the store they make in one process (ingest + farneback flow): what a cluster run
    that loses a worker must reproduce bit for bit."""
    from typer.testing import CliRunner

    from sofdata.cli.app import app

    base = tmp_path_factory.mktemp("dead-worker")
    data = base / "data"
    data.mkdir()
    for k in range(2):
        write_libero(data / f"t{k}_demo.hdf5", {i: 40 for i in range(3)}, h=64, w=64)
    local = base / "local.zarr"
    for args in (["ingest", "libero", data, "--store", local], ["flow", "--store", local, "--estimator", "farneback"]):
        r = CliRunner().invoke(app, [str(a) for a in args])
        assert r.exit_code == 0, r.output
    return data, local


def _dead_worker_round(tmp_path: Path, address: str, workers: list, reference) -> int:
    """Ingest on the cluster, then flow with worker 0 SIGKILLed as soon as the first episode's flow is
    committed; the store must equal the one-process reference and hold nothing else (no staging folder,
    no run marker). Returns how many episodes had their flow when the worker died."""
    from typer.testing import CliRunner

    from sofdata.cli.app import app

    data, local = reference
    remote = tmp_path / "remote.zarr"
    r = CliRunner().invoke(app, ["ingest", "libero", str(data), "--store", str(remote), "--scheduler", address])
    assert r.exit_code == 0, r.output
    flow = subprocess.Popen([str(BIN / "sofdata"), "flow", "--store", remote, "--estimator", "farneback",
                             "--scheduler", address], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    st = sofdata.open_store(remote)
    deadline = time.time() + 120
    done = 0
    while time.time() < deadline and flow.poll() is None:
        done = sum(bool(e.product_names("flow")) for e in st.episodes())
        if done:
            break
        time.sleep(0.02)
    _kill(workers[0])  # dies mid-run, with an episode in flight
    output, _ = flow.communicate(timeout=300)
    assert flow.returncode == 0, output
    a, b = sofdata.open_store(local), sofdata.open_store(remote)
    assert a.episode_ids() == b.episode_ids() and len(a.episode_ids()) == 6
    for ea, eb in zip(a.episodes(), b.episodes()):
        np.testing.assert_array_equal(ea.frames(), eb.frames())
        np.testing.assert_array_equal(ea.flow(), eb.flow())  # bit for bit
    assert not list((remote / ".staging").iterdir())
    assert not list((remote / ".writers").glob("run.*"))
    return done


def test_ingest_and_flow_on_a_cluster_survive_a_dead_worker(tmp_path, dask_cluster, reference):
    address, workers = dask_cluster
    _dead_worker_round(tmp_path, address, workers, reference)


@pytest.mark.slow
def test_dead_worker_twenty_runs_in_a_row(tmp_path, reference):
    """The dead-worker round 20 times, each on a fresh cluster: no staging folder outlives any run."""
    killed_mid_run = 0
    for k in range(20):
        where = tmp_path / f"round{k}"
        where.mkdir()
        with _cluster(where) as (address, workers):
            killed_mid_run += _dead_worker_round(where, address, workers, reference) < 6
    print(f"\ndead-worker rounds: 20 of 20 passed, {killed_mid_run} with the kill before the last episode's flow")


def test_rlds_ingest_in_batches_survives_a_dead_worker(tmp_path, dask_cluster):
    """RLDS records run in batches of a shard's records (2 a task here); worker 0 is SIGKILLed once the first
    episode is committed: the run ends well and the store equals a one-process ingest's, every record with
    its source record, no staging folder or run marker left."""
    from sofdata.bench.rlds_bench import write_bench_dataset
    from sofdata.ingest.stage import ingest

    address, workers = dask_cluster
    version = write_bench_dataset(tmp_path / "tfds", episodes=16, steps=6, size=32, shards=2)
    local = tmp_path / "local.zarr"
    assert ingest("rlds", [version], local).ok
    remote = tmp_path / "remote.zarr"
    run = subprocess.Popen([str(BIN / "sofdata"), "ingest", "rlds", str(version), "--store", str(remote),
                            "--scheduler", address], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and run.poll() is None:
        if (remote / "episodes").is_dir() and any((remote / "episodes").iterdir()):
            break
        time.sleep(0.01)
    mid_run = run.poll() is None
    _kill(workers[0])
    output, _ = run.communicate(timeout=300)
    assert run.returncode == 0, output
    print(f"\nrlds dead worker: killed {'mid-run' if mid_run else 'after the run'}")
    a, b = sofdata.open_store(local), sofdata.open_store(remote)
    assert a.episode_ids() == b.episode_ids() and len(b.episode_ids()) == 16
    for ea, eb in zip(a.episodes(), b.episodes(), strict=True):
        np.testing.assert_array_equal(ea.frames(), eb.frames())
        np.testing.assert_array_equal(ea.actions(), eb.actions())
    assert sorted(b.source_records()) == sorted(a.source_records()) and len(b.source_records()) == 16
    assert not list((remote / ".staging").iterdir())
    assert not list((remote / ".writers").glob("run.*"))


def test_batches_keep_groups_and_order():
    from sofdata.parallel.dask_runner import batch_size, batches

    units = [("a", 0), ("a", 1), ("a", 2), ("b", 3), ("a", 4), ("c", 5), ("c", 6)]
    got = batches(units, lambda u: u[0], 2)
    assert got == [[("a", 0), ("a", 1)], [("a", 2)], [("b", 3)], [("a", 4)], [("c", 5), ("c", 6)]]
    assert [u for b in got for u in b] == units
    assert batch_size(24, 2) == 3 and batch_size(5, 2) == 1 and batch_size(1000, 0) == 250


def test_run_units_batches_commit_each_unit_and_report_each_failure(tmp_path):
    """run_units(batch=...): consecutive units of one group share a task (3 of 18 units a task on 2 workers);
    each is committed, or fails, on its own: the unit that raised fails, the others of its task commit."""
    from sofdata.parallel.dask_runner import run_units

    def task(units):  # on a worker: one outcome per unit, the exception of the unit that raised
        return [ValueError(f"unit {u} is bad") if u.endswith("bad") else (u.upper(), len(units)) for u in units]

    store = sofdata.create_store(tmp_path / "s.zarr")
    units = [f"a{i}" for i in range(7)] + ["abad"] + [f"b{i}" for i in range(10)]
    done, failed = {}, {}
    run_units(store, units, task, key=lambda u: f"t-{u}", commit=lambda u, r: done.__setitem__(u, r),
              on_error=lambda u, e: failed.__setitem__(u, str(e)), workers=2, scheduler=None,
              batch=lambda u: u[0])
    assert {u: r[0] for u, r in done.items()} == {u: u.upper() for u in units if u != "abad"}
    assert failed == {"abad": "unit abad is bad"}
    assert done["a6"][1] == 2 and max(n for _, n in done.values()) == 3  # a6 shared its task with abad
    staging = store.root / ".staging"
    assert not staging.is_dir() or not list(staging.iterdir())


def test_store_must_be_visible_to_workers(tmp_path, dask_cluster):
    from distributed import Client

    from sofdata.errors import ConfigError
    from sofdata.parallel.dask_runner import check_store_visible

    address, _ = dask_cluster
    with Client(address) as client, pytest.raises(ConfigError, match="cannot see the store"):
        check_store_visible(client, tmp_path / "nowhere.zarr")


def test_torchrun_two_ranks_identical_weights_one_checkpoint(tmp_path):
    sys.path.insert(0, str(Path(__file__).parents[1] / "skills"))
    from synthetic import pattern_store

    pattern_store(tmp_path / "s.zarr", episodes_per_pattern=2, t=24)
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([BIN / "torchrun", "--standalone", "--nproc_per_node", "2",
                        Path(__file__).parent / "ddp_script.py", tmp_path / "s.zarr", out],
                       check=False, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "world 2" in r.stdout
    assert (out / "rank0.sha").read_text() == (out / "rank1.sha").read_text()
    assert [p.name for p in out.glob("*.pt")] == ["checkpoint.pt"]
    assert len((out / "metrics.csv").read_text().splitlines()) >= 2
    shutil.rmtree(out)


def test_bench_scale_times_all_modes_on_identical_output(cli):
    """The benchmark runs (its figures are printed, not asserted) and refuses to time wrong output:
    it checks every mode wrote bit-identical flow."""
    import json

    doc = json.loads(cli("bench", "scale", "--episodes", "2", "--repeats", "1", "--size", "48", "--json").output)
    assert doc["pairs"] == 2 * 63 and doc["workers"] == 2
    assert set(doc["seconds"]) == {"one_core", "in_process", "cluster"}
    assert all(len(ts) == 1 and ts[0] > 0 for ts in doc["seconds"].values())
    assert doc["machine_ceiling"] > 0 and doc["memory_ceiling"] > 0 and doc["bare_pairs_per_s"]["one_process"][0] > 0


def test_bench_scale_rejects_differing_output(tmp_path):
    from sofdata.bench.flow_bench import texture_store
    from sofdata.bench.scale_bench import _check_same_flow
    from sofdata.flow.stage import FlowConfig, run_flow

    store = texture_store(tmp_path / "s.zarr", 1, 6, 32, 32)
    for name, preset in (("one_core-0", "medium"), ("in_process-0", "medium"), ("cluster-0", "medium")):
        run_flow(store.root, FlowConfig("dis", {"preset": preset}), name=name)
    modes = ["one_core", "in_process", "cluster"]
    _check_same_flow(store.root, modes, 1)
    run_flow(store.root, FlowConfig("dis", {"preset": "ultrafast"}), name="cluster-0", overwrite=True)
    with pytest.raises(RuntimeError, match="cluster run 0 differs"):
        _check_same_flow(store.root, modes, 1)


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2
                    or not os.path.isdir("/proc/self/task"), reason="needs Linux thread affinity and 2+ CPUs")
def test_one_core_pins_every_thread_and_restores():
    """The benchmarks' one-core baseline really is one core: threads started before (zarr's I/O loop, a
    pool) and inside the block run on one CPU, and every thread gets the full affinity back after."""
    import threading

    import cv2

    from sofdata.bench.flow_bench import one_core

    full = os.sched_getaffinity(0)
    threads_before = cv2.getNumThreads()
    stop = threading.Event()
    early = threading.Thread(target=stop.wait, daemon=True)
    early.start()
    seen: dict[str, set[int]] = {}

    def inside() -> None:
        seen["late"] = os.sched_getaffinity(0)
        stop.wait()

    try:
        with one_core():
            late = threading.Thread(target=inside, daemon=True)
            late.start()
            while "late" not in seen:
                stop.wait(0.01)
            affinities = {int(t): os.sched_getaffinity(int(t)) for t in os.listdir("/proc/self/task")}
            assert cv2.getNumThreads() == 1
            assert early.native_id in affinities and late.native_id in affinities
            assert all(a == {min(full)} for a in affinities.values()), affinities
        assert seen["late"] == {min(full)}
        assert os.sched_getaffinity(early.native_id) == full
        assert os.sched_getaffinity(late.native_id) == full
        assert os.sched_getaffinity(0) == full
        assert cv2.getNumThreads() == threads_before
    finally:
        stop.set()
