"""`sofdata proxies`: working-size frame copies read in place of the stored frames, with the same pixels."""

import json
import shutil

import numpy as np
import pytest
import torch
from packed_frames import replace_frame

import sofdata
from sofdata.ingest.proxies import make_proxies
from sofdata.skills.model import preset
from sofdata.skills.sampler import ChunkCache, stream_segments
from sofdata.skills.segments import load_segments
from sofdata.skills.train import train_tokenizer
from sofdata.store import layout, open_store
from sofdata.store.status import store_status
from sofdata.store.verify import verify_store


def _frames(t, h=96, w=128, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([(xx * 2) % 256, (yy * 3) % 256, ((xx + yy) // 2) % 256], -1)
    return np.stack([np.roll(base, 3 * i, axis=1) + rng.integers(0, 20, (h, w, 3)) for i in range(t)]).clip(0, 255
                                                                                                         ).astype(np.uint8)


def _store(path, codec="jpeg:90", lengths=(7, 20, 70)):
    store = sofdata.create_store(path)
    for i, t in enumerate(lengths):
        with store.episode_writer(f"ep{i}", {"task": f"task{i % 2}", "language": f"do {i % 2}"}, frame_codec=codec) as w:
            w.append_frames(_frames(t, seed=i), np.arange(t) / 10)
            w.commit()
    return store


def _chunk_files(array_dir):
    return [p for p in (array_dir / "c").rglob("*") if p.is_file()]


@pytest.mark.parametrize("codec", ["raw", "jpeg:90", "png"])
def test_proxies_hold_the_pixels_frames_at_a_size_decodes_and_are_read_in_their_place(cli, tmp_path, codec):
    store = _store(tmp_path / "s.zarr", codec)
    want = {ep.id: (ep.frames(size=16), ep.frames(5, 19, size=(24, 32))) for ep in store.episodes()}
    out = cli("proxies", "--store", tmp_path / "s.zarr", "--size", "16", "--size", "24x32").output
    assert "3 episode(s) written" in out and "(194 frames" in out  # 97 frames at two sizes
    assert "proxies version 16x16: 3/3 episodes" in cli("inspect", tmp_path / "s.zarr").output
    store = open_store(tmp_path / "s.zarr")
    for ep in store.episodes():
        assert ep.proxy((16, 16)) is not None and ep.proxy((24, 32)) is not None
        assert ep.frame_chunk(16) == layout.proxy_chunk_t((16, 16)) == 256 and ep.frame_chunk(24) != 256
        shutil.rmtree(ep.path / layout.FRAMES / "c")  # the stored frames gone: sized reads come from the proxies
    for ep in open_store(tmp_path / "s.zarr").episodes():
        np.testing.assert_array_equal(ep.frames(size=16), want[ep.id][0])
        np.testing.assert_array_equal(ep.frames(5, 19, size=(24, 32)), want[ep.id][1])
        with pytest.raises(sofdata.errors.DamagedDataError):
            ep.frames(size=(20, 20))  # no proxy at this size: decodes the stored frames, which are gone


def test_proxies_are_incremental_checked_by_verify_and_ignored_when_they_do_not_match(cli, tmp_path):
    store = _store(tmp_path / "s.zarr")
    make_proxies(tmp_path / "s.zarr", [(16, 16)])
    again = make_proxies(tmp_path / "s.zarr", [(16, 16), (96, 128)])  # the stored size needs no proxy
    assert again.computed == [] and len(again.skipped) == 3 and again.frames == 0
    pdir = layout.product_dir(store.root, "ep1", layout.PROXIES, "16x16")
    assert {r["stage"]: r["state"] for r in store_status(store.root)}["proxies:16x16"] == "done"

    chunk = _chunk_files(pdir / layout.FRAMES)[0]
    chunk.write_bytes(chunk.read_bytes()[:-3] + b"xyz")  # a flipped proxy chunk: verify names it
    report = verify_store(store.root)
    assert [d.path for d in report.damaged] == [str(pdir)]

    doc = json.loads((pdir / "zarr.json").read_text())  # a proxy whose lineage is not this episode's: not used
    doc["attributes"]["sofdata"]["num_frames"] = 3
    (pdir / "zarr.json").write_text(json.dumps(doc))
    ep = open_store(store.root).episode("ep1")
    assert ep.proxy((16, 16)) is None
    np.testing.assert_array_equal(ep.frames(size=16), ep.decoded_frames(hw=(16, 16)))
    redo = make_proxies(tmp_path / "s.zarr", [(16, 16)])  # and the next run writes it again
    assert redo.computed == ["ep1"] and open_store(store.root).episode("ep1").proxy((16, 16)) is not None


def test_a_damaged_episode_is_one_line_and_the_others_get_their_proxies(cli, tmp_path):
    store = _store(tmp_path / "s.zarr")
    replace_frame(store.episode("ep2"), 4, b"not a jpeg")
    result = cli("proxies", "--store", tmp_path / "s.zarr", "--size", "16", ok=False)
    assert result.exit_code == 1
    assert "episode ep2" in result.output and "1 error(s)" in result.output
    store = open_store(tmp_path / "s.zarr")
    assert store.episode("ep0").proxy((16, 16)) is not None and store.episode("ep2").proxy((16, 16)) is None
    assert not any((store.root / layout.STAGING).iterdir())  # nothing half-written left behind
    bad = cli("proxies", "--store", tmp_path / "s.zarr", "--size", "2x300", ok=False)
    assert bad.exit_code != 0 and "4..4096" in bad.output


def _flow_store(path):
    """JPEG frames and a synthetic flow version (so the tokenizer can train on it)."""
    store = _store(path, lengths=(20, 24, 30, 26))
    from sofdata.store.lineage import upstream

    store.register_product(layout.FLOW, "synthetic", {"config_hash": "x"})
    for ep in store.episodes():
        n = ep.num_frames - 1
        with store.product_writer(ep.id, layout.FLOW, "synthetic") as w:
            rng = np.random.default_rng(len(ep.id) + n)
            w.append(layout.FLOW, rng.normal(0, 1, (n, 24, 32, 2)).astype(np.float32))
            w.append(layout.FLOW_INDEX, np.stack([np.arange(n), np.arange(1, n + 1)], 1).astype(np.int32))
            w.commit({"config_hash": "x", **upstream(ep, layout.FLOW)})
    return store


def test_streamed_training_reads_proxies_and_trains_the_same_weights(tmp_path, monkeypatch):
    _flow_store(tmp_path / "s.zarr")
    cfg = preset("tiny", horizon=4, batch=8, resolution=8, image_size=16)
    monkeypatch.setenv("SOFDATA_LOADER", "stream")
    monkeypatch.setenv("SOFDATA_CACHE_MB", "0.05")
    plain = train_tokenizer(tmp_path / "s.zarr", tmp_path / "plain", cfg, steps=5, seed=3)
    cache = ChunkCache(1 << 22)
    before = stream_segments(open_store(tmp_path / "s.zarr"), "synthetic", 8, 16, cache=cache)
    rows = np.arange(len(before))
    want = before.batch(rows, 4)[2]  # the cache now holds one entry per decoded frame
    make_proxies(tmp_path / "s.zarr", [(16, 16)])
    store = open_store(tmp_path / "s.zarr")
    data = stream_segments(store, "synthetic", 8, 16, cache=cache)  # the same cache, now with proxies
    np.testing.assert_array_equal(data.batch(rows, 4)[2], want)
    np.testing.assert_array_equal(load_segments(store, "synthetic", 8, 16).batch(rows, 4)[2], want)
    chunked = [k for k in cache._items if k[0] == "frames" and k[3] == 256]
    assert len(chunked) == 4  # one proxy chunk per episode (<= 256 frames at 16x16), not one per frame
    proxied = train_tokenizer(tmp_path / "s.zarr", tmp_path / "proxied", cfg, steps=5, seed=3)
    a = torch.load(tmp_path / "plain" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "proxied" / "checkpoint.pt", weights_only=True)["model"]
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert plain.report["val_l1_px"] == proxied.report["val_l1_px"]
