"""Compact frames: source bytes kept as they are, re-encoding codecs, plain-zarr reads, old stores."""

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import zarr
from fixtures import gradient_frames, write_libero

import sofdata
from sofdata.errors import StoreError
from sofdata.store.frame_codec import chunk_path, frame_bytes, parse_frame_codec

JPEG_PSNR_DB = 35.0  # jpeg:90 on smooth gradient frames stays above this


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def write_bridge_traj(traj, frames, quality=90):
    (traj / "images0").mkdir(parents=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(traj / "images0" / f"im_{i}.jpg"), f[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    (traj / "lang.txt").write_text("wipe the table\nconfidence: 1\n")


def _decoded_sources(traj, n):
    return [cv2.imread(str(traj / "images0" / f"im_{i}.jpg"))[..., ::-1] for i in range(n)]


def test_bridge_source_bytes_kept_byte_for_byte(tmp_path, cli):
    frames = gradient_frames(7, h=48, w=64)
    traj = tmp_path / "raw" / "traj_group0" / "traj0"
    write_bridge_traj(traj, frames)
    store = tmp_path / "s.zarr"
    cli("ingest", "bridge", tmp_path / "raw", "--store", store)
    st = sofdata.open_store(store)
    (ep,) = st.episodes()
    assert ep.frame_codec == "source" and ep.meta["frame_formats"] == {"jpeg": 7}
    arr_dir = ep.path / "frames"
    assert ep.meta["frame_layout"] == "packed"  # the episode's 7 frames are one shard file
    assert sorted(p.relative_to(arr_dir).as_posix() for p in arr_dir.rglob("*") if p.is_file()) == \
        ["c/0/0/0/0", "zarr.json"]
    for i in range(7):  # each inner chunk IS the source JPEG (then its crc32c)
        assert ep.frame_bytes(i) == (traj / "images0" / f"im_{i}.jpg").read_bytes()
        assert frame_bytes(arr_dir, i) == ep.frame_bytes(i)  # the reader that needs no Episode
    want = np.stack(_decoded_sources(traj, 7))
    np.testing.assert_array_equal(ep.frames(), want)  # bit-exact w.r.t. the recording
    np.testing.assert_array_equal(ep.frames(2, 5), want[2:5])
    np.testing.assert_array_equal(np.concatenate(list(ep.iter_frames(3))), want)
    # plain zarr (the codec registers itself through sofdata's import / the zarr.codecs entry point)
    plain = zarr.open_array(str(arr_dir), mode="r")
    assert plain.shape == (7, 48, 64, 3) and plain.dtype == np.uint8
    np.testing.assert_array_equal(plain[4], want[4])
    np.testing.assert_array_equal(plain[:], want)
    assert st.summary()["schema_version"] == 3
    assert st.summary()["episodes"][0]["frame_codec"] == "source"
    assert "source" in cli("inspect", store).output


@pytest.mark.parametrize("codec", ["raw", "png", "jpeg:90"])
def test_libero_codec_round_trips(tmp_path, cli, codec):
    src = tmp_path / "in" / "pick_demo.hdf5"
    src.parent.mkdir()
    write_libero(src, {0: 9}, h=40, w=48)
    raw_store, store = tmp_path / "raw.zarr", tmp_path / "c.zarr"
    cli("ingest", "libero", src, "--store", raw_store)
    cli("ingest", "libero", src, "--store", store, "--frame-codec", codec)
    (ref,) = sofdata.open_store(raw_store).episodes()
    (ep,) = sofdata.open_store(store).episodes()
    assert ref.frame_codec == "raw"  # a raw source keeps the lossless default
    assert ep.frame_codec == codec
    got, want = ep.frames(), ref.frames()
    if codec in ("raw", "png"):
        np.testing.assert_array_equal(got, want)
    else:
        assert _psnr(got, want) > JPEG_PSNR_DB
    if codec != "raw":
        np.testing.assert_array_equal(zarr.open_array(str(ep.path / "frames"), mode="r")[:], got)


def test_zarr_writes_through_the_codec(tmp_path):
    frames = gradient_frames(3, h=24, w=32)
    from sofdata.store.frame_codec import ImageCodec

    arr = zarr.create_array(str(tmp_path / "a.zarr"), shape=(3, 24, 32, 3), dtype=np.uint8, chunks=(1, 24, 32, 3),
                            serializer=ImageCodec(format="png"), compressors=None)
    arr[:] = frames
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "a.zarr"), mode="r")[:], frames)
    assert (tmp_path / "a.zarr" / "c" / "1" / "0" / "0" / "0").read_bytes()[:4] == b"\x89PNG"


def test_bad_codec_names_are_one_line_errors(tmp_path, cli):
    for bad in ("webp", "jpeg:0", "jpeg:x"):
        with pytest.raises(StoreError):
            parse_frame_codec(bad)
    src = tmp_path / "in" / "pick_demo.hdf5"
    src.parent.mkdir()
    write_libero(src, {0: 3}, h=16, w=16)
    res = cli("ingest", "libero", src, "--store", tmp_path / "s.zarr", "--frame-codec", "webp", ok=False)
    assert res.exit_code != 0 and "--frame-codec" in res.output


def test_schema_1_store_opens_and_upgrades_on_first_image_episode(tmp_path, cli):
    src = tmp_path / "in" / "pick_demo.hdf5"
    src.parent.mkdir()
    write_libero(src, {0: 5}, h=16, w=16)
    store = tmp_path / "s.zarr"
    cli("ingest", "libero", src, "--store", store)
    # make it look like a store written before frame codecs existed
    doc = json.loads((store / "zarr.json").read_text())
    doc["attributes"]["sofdata"]["schema_version"] = 1
    (store / "zarr.json").write_text(json.dumps(doc))
    (ep_dir,) = [p for p in (store / "episodes").iterdir() if p.is_dir()]
    edoc = json.loads((ep_dir / "zarr.json").read_text())
    del edoc["attributes"]["sofdata"]["frame_codec"]
    (ep_dir / "zarr.json").write_text(json.dumps(edoc))
    st = sofdata.open_store(store)
    (old,) = st.episodes()
    assert old.frame_codec == "raw" and old.frames().shape == (5, 16, 16, 3)
    traj = tmp_path / "raw" / "traj_group0" / "traj0"
    write_bridge_traj(traj, gradient_frames(3, h=16, w=16))
    cli("ingest", "bridge", tmp_path / "raw", "--store", store)
    st = sofdata.open_store(store)
    assert st.meta["schema_version"] == 3 and st.meta["upgraded_from"] == 1
    assert sorted(e.frame_codec for e in st.episodes()) == ["raw", "source"]
    doc = json.loads((store / "zarr.json").read_text())
    doc["attributes"]["sofdata"]["schema_version"] = 99
    (store / "zarr.json").write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="schema_version 99.*Upgrade sofdata"):
        sofdata.open_store(store)


def _snapshot(store):
    st = sofdata.open_store(store)
    out = {}
    for e in st.episodes():
        files = sorted((e.path / "frames").rglob("*"))
        out[e.id] = (e.frame_codec, e.frames().tobytes(),
                     [p.read_bytes() for p in files if p.is_file() and p.name != "zarr.json"])
    return out


@pytest.mark.slow
@pytest.mark.parametrize("codec", ["source", "jpeg:80"])
def test_kill_midway_then_rerun_is_bit_identical(tmp_path, codec):
    raw = tmp_path / "raw"
    for g in range(24):
        write_bridge_traj(raw / f"traj_group{g}" / "traj0", gradient_frames(12, h=96, w=128, seed=g))
    clean, killed = tmp_path / "clean.zarr", tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "sofdata", "ingest", "bridge", str(raw), "--frame-codec", codec, "--store"]
    subprocess.run([*cmd, str(clean)], check=True, capture_output=True)
    proc = subprocess.Popen([*cmd, str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline:
        eps = killed / "episodes"
        if eps.is_dir() and sum(1 for p in eps.iterdir() if p.is_dir()) >= 3:
            break
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial, full = _snapshot(killed), _snapshot(clean)
    assert 0 < len(partial) < 24, "kill should land mid-run"
    for eid, snap in partial.items():
        assert full[eid] == snap
    subprocess.run([*cmd, str(killed)], check=True, capture_output=True)
    assert _snapshot(killed) == full


@pytest.mark.parametrize("kind", ["mcap", "rosbag"])
def test_ros_compressed_image_bytes_kept(tmp_path, cli, kind):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from ros_fixtures import write_mcap_ros2

    f = tmp_path / "ros2.mcap"
    write_mcap_ros2(f, [100.0 + 0.1 * i for i in range(6)])
    with open(f, "rb") as fh:
        sent = [bytes(m.data) for *_, m in make_reader(fh, decoder_factories=[DecoderFactory()])
                .iter_decoded_messages(topics=["/compressed"], log_time_order=True)]
    cli("ingest", kind, f, "--store", tmp_path / "s.zarr", "--image-topic", "/compressed")
    (ep,) = sofdata.open_store(tmp_path / "s.zarr").episodes()
    assert ep.frame_codec == "source" and ep.num_frames == len(sent)
    assert [ep.frame_bytes(i) for i in range(len(sent))] == sent
    cli("ingest", kind, f, "--store", tmp_path / "raw.zarr", "--image-topic", "/raw")
    assert sofdata.open_store(tmp_path / "raw.zarr").episodes()[0].frame_codec == "raw"  # raw Image: lossless


def test_verify_checks_one_file_per_frame_episodes_and_reads_fail_on_damage(tmp_path, cli, monkeypatch):
    """The layout before packing (SOFDATA_FRAME_LAYOUT=files, schema 2): image chunks carry no crc32c (each
    is a whole JPEG): verify decodes them, and a missing or garbled frame is damage, named in one line,
    never zeros."""
    from sofdata.errors import DamagedDataError
    from sofdata.store.verify import verify_store

    monkeypatch.setenv("SOFDATA_FRAME_LAYOUT", "files")
    traj = tmp_path / "raw" / "traj_group0" / "traj0"
    write_bridge_traj(traj, gradient_frames(6, h=48, w=64))
    store = tmp_path / "s.zarr"
    cli("ingest", "bridge", tmp_path / "raw", "--store", store)
    assert verify_store(store).ok
    (ep,) = sofdata.open_store(store).episodes()
    assert ep.meta["frame_layout"] == "files" and "sharding" not in (ep.path / "frames" / "zarr.json").read_text()
    assert chunk_path(ep.path / "frames", 3).read_bytes() == (traj / "images0" / "im_3.jpg").read_bytes()
    chunk_path(ep.path / "frames", 2).write_bytes(b"\xff\xd8 not a jpeg")
    chunk_path(ep.path / "frames", 4).unlink()
    report = verify_store(store)
    assert not report.ok
    text = "\n".join(p for d in report.damaged for p in d.reasons)
    assert "frames" in text and "c/4/0/0/0" in text and "c/2/0/0/0" in text
    with pytest.raises(DamagedDataError):
        ep.frames(2, 3)
    with pytest.raises(DamagedDataError):
        ep.frames(4, 5)


def test_chunk_reads_larger_than_the_read_buffer_and_across_threads(tmp_path):
    """A PNG chunk above the 1 MiB reusable read buffer grows it (exact frame back), and threads each read
    through their own buffer (frames read concurrently equal the ones read alone)."""
    from concurrent.futures import ThreadPoolExecutor

    from sofdata.store.frame_codec import FrameCodec, encode_image, read_frames

    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (3, 600, 700, 3), dtype=np.uint8)  # noise: PNG of ~1.2 MB each
    arr = tmp_path / "frames"
    sizes = []
    for t, f in enumerate(frames):
        chunk_path(arr, t).parent.mkdir(parents=True)
        data = encode_image(f, FrameCodec("png"))
        chunk_path(arr, t).write_bytes(data)
        sizes.append(len(data))
    assert min(sizes) > 1 << 20
    np.testing.assert_array_equal(read_frames(arr, (600, 700), 0, 3), frames)
    with ThreadPoolExecutor(3) as pool:
        got = list(pool.map(lambda t: read_frames(str(arr), (600, 700), t, t + 1)[0], [0, 1, 2] * 4))
    for i, g in enumerate(got):
        np.testing.assert_array_equal(g, frames[i % 3])
