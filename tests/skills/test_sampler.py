"""Streaming loaders: the same samples as the in-memory ones for a seed, bounded memory, same training."""

import threading

import numpy as np
import pytest
import torch
from synthetic import pattern_store

import sofdata
from sofdata.policy.bc import bc_preset
from sofdata.policy.flow2action import f2a_preset
from sofdata.policy.streaming import stream_actions
from sofdata.policy.train import bc_batch, f2a_batch, load_actions, train_bc, train_flow2action
from sofdata.skills.model import preset
from sofdata.skills.sampler import ChunkCache, LoaderConfig, Prefetcher, stream_segments
from sofdata.skills.segments import load_segments
from sofdata.skills.train import train_tokenizer
from sofdata.train.runs import step_rng

TINY = {"horizon": 8, "batch": 16}


def _labeled_store(root, episodes=5, t=27, size=20, codec="jpeg:90"):
    rng = np.random.default_rng(3)
    store = sofdata.create_store(root)
    store.register_product("flow", "syn", {"estimator": {"name": "synthetic"}, "config_hash": "x"})
    yy, xx = np.mgrid[0:size, 0:size]
    for e in range(episodes):
        frames = np.stack([np.stack([(xx * 9 + i * 4) % 256, (yy * 7 + e * 30) % 256, (xx + yy) * 3 % 256], -1)
                           for i in range(t)]).astype(np.uint8)
        with store.episode_writer(f"ep{e}", {"task": f"task{e % 2}", "language": f"task {e % 2}"},
                                  frame_codec=codec) as w:
            w.append_frames(frames, np.arange(t) / 10)
            w.set_actions(rng.normal(0, 0.3, (t - 1, 3)).astype(np.float32))
            w.commit()
        flow = rng.normal(0, 1, (t - 1, 12, 12, 2)).astype(np.float16)
        with store.product_writer(f"ep{e}", "flow", "syn") as pw:
            pw.append("flow", flow)
            pw.write("index", np.stack([np.arange(t - 1), np.arange(1, t)], 1).astype(np.int32))
            pw.commit({"kind": "flow"})
    return store


def _steps_rows(n, batch, steps=6, seed=5):
    return [step_rng(seed, s).integers(0, n, batch) for s in range(steps)]


def test_stream_segments_equal_memory_for_a_seed(tmp_path):
    store = pattern_store(tmp_path / "s.zarr", episodes_per_pattern=2, t=30)
    mem = load_segments(store, "synthetic", 16, 32)
    tiny = ChunkCache(120_000)  # a few chunks: every batch evicts
    stream = stream_segments(store, "synthetic", 16, 32, cache=tiny)
    np.testing.assert_array_equal(stream.samples, mem.samples)
    assert stream.episode_ids == mem.episode_ids and len(stream) == len(mem)
    for rows in _steps_rows(len(mem), 24):
        for a, b in zip(mem.batch(rows, 16), stream.batch(rows, 16)):
            np.testing.assert_array_equal(a, b)
    ids = set(mem.episode_ids[::2])
    ms, ss = mem.subset(ids), stream.subset(ids)
    rows = np.arange(len(ms))
    for a, b in zip(ms.batch(rows, 8), ss.batch(rows, 8)):
        np.testing.assert_array_equal(a, b)
    assert tiny.peak_bytes <= tiny.budget and tiny.hits > 0
    # the per-episode strided sample the tokenizer takes its flow scale from
    for f_mem, f_stream in zip(mem.flows, stream.flows):
        np.testing.assert_array_equal(f_mem.reshape(-1, 2)[::7], f_stream.reshape(-1, 2)[::7])


@pytest.mark.parametrize("size", [20, 96])  # 96 px frames read at 16 px decode at a quarter scale
def test_stream_actions_equal_memory_on_an_image_coded_store(tmp_path, size):
    store = _labeled_store(tmp_path / "s.zarr", size=size)
    eps = store.episodes()
    assert {e.frame_codec for e in eps} == {"jpeg:90"}
    mem = load_actions(eps, "syn", 8, 16, ["task0", "task1"])
    stream = stream_actions(eps, "syn", 8, 16, ["task0", "task1"], cache=ChunkCache(30_000))
    cpu = torch.device("cpu")
    for rows in _steps_rows(len(mem.samples), 16):
        for a, b in zip(f2a_batch(mem, rows, 4, cpu), f2a_batch(stream, rows, 4, cpu)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        for a, b in zip(bc_batch(mem, rows, 3, cpu), bc_batch(stream, rows, 3, cpu)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def _weights(run_dir):
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)["model"]


def _assert_same_weights(a, b):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


@pytest.mark.slow
def test_tokenizer_trains_the_same_streamed_or_in_memory(tmp_path, monkeypatch):
    pattern_store(tmp_path / "s.zarr", episodes_per_pattern=2, t=30)
    cfg = preset("tiny", **TINY)
    monkeypatch.setenv("SOFDATA_LOADER", "memory")
    mem = train_tokenizer(tmp_path / "s.zarr", tmp_path / "mem", cfg, steps=6, seed=2)
    monkeypatch.setenv("SOFDATA_LOADER", "stream")
    monkeypatch.setenv("SOFDATA_CACHE_MB", "0.3")  # a quarter of the data at working size: evictions all along
    stream = train_tokenizer(tmp_path / "s.zarr", tmp_path / "stream", cfg, steps=6, seed=2)
    _assert_same_weights(_weights(tmp_path / "mem"), _weights(tmp_path / "stream"))
    assert mem.report["val_l1_px"] == stream.report["val_l1_px"]


@pytest.mark.parametrize("stage", ["flow2action", "bc"])
def test_action_stages_train_the_same_streamed_or_in_memory(tmp_path, monkeypatch, stage):
    _labeled_store(tmp_path / "s.zarr")
    runs = {}
    for mode in ("memory", "stream"):
        monkeypatch.setenv("SOFDATA_LOADER", mode)
        monkeypatch.setenv("SOFDATA_CACHE_MB", "0.05")
        if stage == "flow2action":
            cfg = f2a_preset("tiny", horizon=4, resolution=8)
            runs[mode] = train_flow2action(tmp_path / "s.zarr", tmp_path / mode, cfg, steps=4, seed=1)
        else:
            cfg = bc_preset("tiny", image_size=16, chunk=3)
            runs[mode] = train_bc(tmp_path / "s.zarr", tmp_path / mode, cfg, steps=4, seed=1)
    _assert_same_weights(_weights(tmp_path / "memory"), _weights(tmp_path / "stream"))


def test_prefetcher_follows_the_loop_schedule_and_shards_under_ddp(monkeypatch):
    seen, lock = [], threading.Lock()

    def build(rows):
        with lock:
            seen.append(tuple(rows))
        return ("batch", tuple(rows))

    fetch = Prefetcher(build, num_samples=100, batch=8, seed=3, steps=20, workers=1, depth=2)
    assert fetch(fetch.rows(5)) == ("batch", tuple(fetch.rows(5)))  # a resumed run: found in the schedule, built now
    assert fetch(fetch.rows(6)) == ("batch", tuple(fetch.rows(6)))  # built ahead by the worker, handed over
    assert fetch(fetch.rows(7)) == ("batch", tuple(fetch.rows(7)))
    off = np.arange(8)  # rows off the schedule: built here, the schedule is left as it is
    assert fetch(off) == ("batch", tuple(off))
    for pending in fetch.futures.values():
        pending.result()
    fetch.close()
    assert (fetch.prefetched, fetch.built_here) == (2, 2)
    assert seen.count(tuple(fetch.rows(6))) == 1 and seen.count(tuple(fetch.rows(7))) == 1  # each batch built once
    assert {tuple(fetch.rows(s)) for s in (6, 7, 8, 9)} <= set(seen)
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    sharded = Prefetcher(lambda rows: None, num_samples=100, batch=8, seed=3, steps=20, workers=0)
    np.testing.assert_array_equal(sharded.rows(4), step_rng(3, 4).integers(0, 100, 8)[1::2])


def _rss_kb(field: str) -> int:
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(field)


@pytest.mark.slow
def test_streaming_memory_stays_bounded_on_a_store_many_times_the_cache(tmp_path):
    """A full pass over a store whose working-size data is ~80x the cache; peak RSS growth is bounded."""
    store = pattern_store(tmp_path / "s.zarr", episodes_per_pattern=3, t=321, size=32)
    resolution, image_size, horizon, batch = 32, 32, 8, 32
    budget = 1 << 19
    stream = stream_segments(store, "synthetic", resolution, image_size, cache=ChunkCache(budget))
    per_sample = resolution * resolution * 2 * 4 + image_size * image_size * 3
    data_bytes = len(stream) * per_sample
    assert data_bytes > 60 * budget
    batch_bytes = batch * (horizon * resolution * resolution * 2 * 4 + image_size * image_size * 3)
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset the peak-RSS counter (VmHWM)
    except OSError:
        pytest.skip("cannot reset the peak RSS counter here (/proc/self/clear_refs)")
    base = _rss_kb("VmRSS")
    order = np.random.default_rng(0).permutation(len(stream))
    for s in range(0, len(order), batch):
        stream.batch(order[s : s + batch], horizon)
    growth = (_rss_kb("VmHWM") - base) * 1024
    cache = stream.flows[0].reader.cache
    assert cache.peak_bytes <= budget and cache.misses > len(stream) // 2
    bound = budget + 4 * batch_bytes + 16 * 2**20  # cache + a few batches in flight + allocator slack
    assert growth < bound < data_bytes, (growth, bound, data_bytes)


def test_loader_config_from_env(monkeypatch):
    monkeypatch.setenv("SOFDATA_LOADER", "memory")
    assert not LoaderConfig.from_env().streaming
    monkeypatch.setenv("SOFDATA_LOADER", "disk")
    with pytest.raises(sofdata.SofdataError):
        LoaderConfig.from_env()
