"""The overlapped flow stage (reader pool, estimator loop, write-behind queue) and the flow encodings."""

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

import sofdata
from sofdata.bench.flow_bench import moving_texture
from sofdata.flow import load_estimator, stage
from sofdata.flow.stage import FlowConfig, run_flow
from sofdata.store import create_store, layout

LENGTHS = [2, 17, 40, 9, 1, 33, 5]  # one pair, several batches, a lone frame (an error), chunk edges


def _store(tmp_path: Path, lengths=LENGTHS, h=48, w=64):
    store = create_store(tmp_path / "s.zarr")
    for i, t in enumerate(lengths):
        with store.episode_writer(f"ep{i:02d}", {"source": "test"}) as wr:
            wr.append_frames(moving_texture(t, h, w, seed=i), np.arange(t) / 10)
            wr.commit()
    return store


def _flows(store, version):
    return {ep.id: ep.flow(version) for ep in sofdata.open_store(store.root).episodes() if ep.has_product("flow", version)}


def _same_bits(a: dict, b: dict) -> None:
    assert a.keys() == b.keys() and a
    for k, x in a.items():
        assert x.shape == b[k].shape and np.array_equal(x.view(np.uint32), b[k].view(np.uint32)), k


@pytest.mark.parametrize(("estimator", "options", "encoding", "stride", "size"), [
    ("dis", {"preset": "medium"}, "float16", 1, None),
    ("dis", {"preset": "ultrafast", "threads": 1}, "fixed16", 2, (40, 56)),
    ("farneback", {}, "fixed16", 1, None),
])
def test_overlapped_equals_sequential_bit_for_bit(tmp_path, estimator, options, encoding, stride, size):
    store = _store(tmp_path)
    est = load_estimator(estimator, **options)
    cfg = FlowConfig(estimator, options, size_hw=size, stride=stride, batch=4, encoding=encoding)
    seq = run_flow(store.root, cfg, name="seq", estimator=est, overlap=False)
    ovl = run_flow(store.root, cfg, name="ovl", estimator=est, overlap=True)
    assert sorted(seq.computed) == sorted(ovl.computed) and seq.pairs == ovl.pairs > 0
    assert sorted(seq.errors) == sorted(ovl.errors) and any("ep04" in e for e in ovl.errors)  # the lone frame
    _same_bits(_flows(store, "seq"), _flows(store, "ovl"))
    ep = sofdata.open_store(store.root).episode("ep02")
    lineage = ep.product_lineage("flow", "ovl")
    assert lineage["size_hw"] == list(size or (48, 64)) and lineage["storage"]["encoding"] == encoding
    assert ep.flow("ovl").shape == ((40 - 1) // stride, *(size or (48, 64)), 2)


def test_overlapped_uses_every_reader_and_batch_layout(tmp_path):
    """Many readers, deep queues, batch of 1 and the default: all bit-identical."""
    store = _store(tmp_path)
    est = load_estimator("dis", preset="fast", threads=1)
    ref = run_flow(store.root, FlowConfig("dis", {"preset": "fast"}, batch=1), name="ref", estimator=est,
                   overlap=False)
    rep = stage.FlowReport("v")
    todo = sofdata.open_store(store.root).episodes()
    stage.prepare_version(store, FlowConfig("dis", {"preset": "fast"}, batch=7), est.record(), "many", False)
    stage.run_pipeline(store, todo, "many", FlowConfig("dis", {"preset": "fast"}, batch=7), est, rep,
                       readers=3, read_depth=5, write_depth=1)
    assert len(rep.computed) == len(ref.computed)
    _same_bits(_flows(store, "ref"), _flows(store, "many"))


def _no_staging_left(store) -> bool:
    base = store.root / layout.STAGING
    return not base.is_dir() or not any(base.iterdir())


@pytest.mark.parametrize("where", ["write", "commit", "read"])
def test_a_failing_episode_leaves_nothing_and_the_rest_goes_on(tmp_path, monkeypatch, where):
    store = _store(tmp_path)
    est = load_estimator("dis", preset="ultrafast", threads=1)
    cfg = FlowConfig("dis", {"preset": "ultrafast"}, batch=4)
    ref = _flows(store, "none")
    run_flow(store.root, cfg, name="ref", estimator=est, overlap=False)
    ref = _flows(store, "ref")
    bad = "ep02"  # 40 frames: fails after some of its batches were written
    if where == "write":
        original = stage._EpisodeOutput.add
        calls = {"n": 0}

        def add(self, flow):
            if self.ep.id == bad:
                calls["n"] += 1
                if calls["n"] == 3:
                    raise OSError("disk full (injected)")
            return original(self, flow)

        monkeypatch.setattr(stage._EpisodeOutput, "add", add)
    elif where == "commit":
        original_commit = stage._EpisodeOutput.commit

        def commit(self, record, version):
            if self.ep.id == bad:
                self.writer.write("index", self.pairs)  # half of the commit done, then it fails
                raise OSError("no space left (injected)")
            return original_commit(self, record, version)

        monkeypatch.setattr(stage._EpisodeOutput, "commit", commit)
    else:
        original_frames = sofdata.store.store.Episode.frames

        def frames(self, start=0, stop=None):
            if self.id == bad and start > 0:
                raise ValueError("corrupt chunk (injected)")
            return original_frames(self, start, stop)

        monkeypatch.setattr(sofdata.store.store.Episode, "frames", frames)
    rep = run_flow(store.root, cfg, name="v", estimator=est)
    assert [e for e in rep.errors if bad in e] and "injected" in " ".join(rep.errors)
    assert bad not in rep.computed and len(rep.computed) == len(LENGTHS) - 2  # the bad one and the lone frame
    got = _flows(store, "v")
    assert bad not in got
    assert not (store.root / "episodes" / bad / "flow" / "v").exists()  # nothing half-committed
    assert _no_staging_left(store)
    _same_bits({k: v for k, v in ref.items() if k != bad}, got)
    monkeypatch.undo()
    again = run_flow(store.root, cfg, name="v", estimator=est)  # a rerun computes only what is missing
    assert again.computed == [bad]
    _same_bits(ref, _flows(store, "v"))


def test_a_fatal_error_stops_the_run_and_cleans_staging(tmp_path):
    """Fatal errors (errors.FATAL: interrupts, MemoryError) end the run; any other error fails one episode."""
    store = _store(tmp_path)

    class Broken:
        name, default_batch = "dis", 4

        def __init__(self):
            self.calls = 0

        def __call__(self, a, b):
            self.calls += 1
            if self.calls == 5:
                raise MemoryError("estimator crashed")
            return np.zeros((*a.shape[:3], 2), np.float32)

        def record(self):
            return {"name": "dis", "version": "t", "params": {}, "weights_sha256": None}

    with pytest.raises(MemoryError, match="estimator crashed"):
        run_flow(store.root, FlowConfig("dis", batch=4), name="v", estimator=Broken())
    assert _no_staging_left(store)
    for ep in sofdata.open_store(store.root).episodes():  # whatever was committed is complete
        if ep.has_product("flow", "v"):
            assert ep.flow("v").shape[0] == ep.num_frames - 1


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="RSS is read from /proc (Linux)")
def test_queue_memory_stays_bounded_on_many_episodes(tmp_path, monkeypatch):
    """A fast estimator and a slow writer: without bounds the flow of every episode would pile up (here
    ~600 MB of float32 flow); with them the process grows by a few batches."""
    n_eps, frames, size = 80, 21, (224, 224)
    store = create_store(tmp_path / "s.zarr")
    small = moving_texture(frames, 16, 16)
    for i in range(n_eps):
        with store.episode_writer(f"ep{i:03d}", {}) as wr:
            wr.append_frames(small, np.arange(frames) / 10)
            wr.commit()

    class Fast:
        name, default_batch = "dis", 10

        def __call__(self, a, b):
            return np.full((*a.shape[:3], 2), 0.25, np.float32)  # touched memory, not a lazy calloc

        def record(self):
            return {"name": "dis", "version": "t", "params": {}, "weights_sha256": None}

    original = stage._EpisodeOutput.add

    def slow_add(self, flow):
        time.sleep(0.002)
        return original(self, flow)

    monkeypatch.setattr(stage._EpisodeOutput, "add", slow_add)
    per_batch_mb = 10 * size[0] * size[1] * 2 * 4 / 2**20
    total_mb = n_eps * (frames - 1) * size[0] * size[1] * 2 * 4 / 2**20
    base, peak, stop = _rss_mb(), [0.0], threading.Event()

    def sample():
        while not stop.is_set():
            peak[0] = max(peak[0], _rss_mb())
            time.sleep(0.002)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        rep = run_flow(store.root, FlowConfig("dis", size_hw=size, batch=10), name="v", estimator=Fast())
    finally:
        stop.set()
        sampler.join()
    assert len(rep.computed) == n_eps and not rep.errors
    grown = peak[0] - base
    bound = 12 * per_batch_mb + 60  # queues and frame windows: a dozen batches, plus allocator slack
    assert total_mb > 4 * bound and grown < bound, (grown, bound, total_mb)


def test_fixed16_storage_error_is_bounded_and_plain_zarr_reads_it(tmp_path):
    store = _store(tmp_path, [12, 7])
    est = load_estimator("dis", preset="medium", threads=1)
    rep = run_flow(store.root, FlowConfig("dis", {"preset": "medium"}, batch=4), name="fx", estimator=est)
    assert not rep.errors
    ep = sofdata.open_store(store.root).episode("ep00")
    frames = ep.frames()
    direct = est(frames[:-1], frames[1:])
    stored = ep.flow("fx")
    assert stored.dtype == np.float32
    err = np.abs(stored - direct).max()
    lineage = ep.product_lineage("flow", "fx")["storage"]
    assert lineage["encoding"] == "fixed16" and lineage["clipped_values"] == 0
    assert err <= lineage["max_abs_error_px"] == 0.5 / layout.FLOW_FIXED_SCALE < 0.01
    assert abs(lineage["max_abs_flow_px"] - np.abs(direct).max()) < 1e-3
    # a plain zarr reader (no sofdata) decodes the same float32 values through the filter
    plain = zarr.open_array(str(ep.path / "flow" / "fx" / "flow"), mode="r")
    assert np.array_equal(plain[:], stored)
    raw = zarr.open_group(str(ep.path / "flow" / "fx"))["flow"].metadata.to_dict()
    assert "fixedscaleoffset" in str(raw["codecs"]).lower()


def test_fixed16_clips_out_of_range_and_reports_it(tmp_path):
    store = _store(tmp_path, [4])

    class Huge:
        name, default_batch = "dis", 8

        def __call__(self, a, b):
            out = np.zeros((*a.shape[:3], 2), np.float32)
            out[:, 0, 0, 0] = 1000.0  # past the fixed-point range
            out[:, 1, 1, 1] = -3.3
            return out

        def record(self):
            return {"name": "dis", "version": "t", "params": {}, "weights_sha256": None}

    run_flow(store.root, FlowConfig("dis"), name="v", estimator=Huge())
    ep = sofdata.open_store(store.root).episode("ep00")
    flow = ep.flow("v")
    storage = ep.product_lineage("flow", "v")["storage"]
    assert storage["clipped_values"] == 3 and flow[:, 0, 0, 0].tolist() == [layout.FLOW_FIXED_LIMIT] * 3
    assert storage["max_abs_error_px"] == pytest.approx(1000.0 - layout.FLOW_FIXED_LIMIT)
    assert np.allclose(flow[:, 1, 1, 1], -3.3, atol=0.5 / layout.FLOW_FIXED_SCALE)


def test_flow_cli_size_and_encoding_are_in_lineage(tmp_path, cli):
    store = _store(tmp_path, [6, 5])
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "ultrafast", "--size", "32x40")
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "ultrafast", "--flow-encoding", "float16",
        "--name", "f16")
    ep = sofdata.open_store(store.root).episode("ep00")
    lin = ep.product_lineage("flow", "dis-ultrafast-32x40")
    assert lin["size_hw"] == [32, 40] and lin["resized"] and lin["storage"]["encoding"] == "fixed16"
    assert ep.flow("dis-ultrafast-32x40").shape == (5, 32, 40, 2)
    assert ep.product_lineage("flow", "f16")["storage"]["encoding"] == "float16"
    r = cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "ultrafast", "--size", "32x40")
    assert "0 episode(s) computed" in r.output


def test_bench_flow_prints_bare_store_alone_and_stage(cli):
    import json

    doc = json.loads(cli("bench", "flow", "--size", "32x32", "--batch", "4", "--seconds", "0.2", "--repeats", "1",
                         "--preset", "ultrafast", "--json").output)
    assert set(doc["pairs_per_s"]) == {"bare_one", "bare_all", "store_alone", "stage"}
    assert all(v > 0 for v in doc["pairs_per_s"].values())
    assert doc["ceiling"] in ("bare estimator", "store work alone") and doc["shared_cpu_pairs_per_s"] > 0


def test_a_float16_version_made_before_encodings_still_counts_as_done(tmp_path, cli):
    """Old versions (float16, no encoding in their config) keep their hash: reruns skip them, and asking
    for the default fixed16 under the same name says how to go on."""
    store = _store(tmp_path, [5, 4])
    est = load_estimator("dis", preset="ultrafast")
    old = FlowConfig("dis", {"preset": "ultrafast"}, encoding="float16")
    assert "encoding" not in old.identity()
    run_flow(store.root, old, estimator=est)
    r = cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "ultrafast", "--flow-encoding", "float16")
    assert "0 episode(s) computed" in r.output
    r = cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "ultrafast", ok=False)
    assert r.exit_code != 0 and "--flow-encoding float16" in r.output
