"""Packed frames (schema 3): an episode's JPEG/PNG frames are the inner chunks of zarr 3 shards, one file for
an episode of up to FRAME_SHARD_MAX frames. Source bytes kept byte for byte, plain zarr reads, old
one-file-per-frame stores, damaged shards and kills during the write."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import cv2
import numpy as np
import pytest
import zarr
from fixtures import gradient_frames
from packed_frames import (
    flip_frame_byte,
    flip_index_byte,
    frame_span,
    replace_frame,
    truncate_shard,
)

import sofdata
from sofdata.errors import DamagedDataError
from sofdata.store import layout
from sofdata.store.frame_codec import EncodedFrames, decode_image, frame_layout, shard_path
from sofdata.store.verify import verify_store
from sofdata.store.writer import clean_stale_staging


def _jpegs(frames, quality=90):
    return [cv2.imencode(".jpg", f[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes() for f in frames]


def _write(store, eid, jpegs, chunk=4, codec="source"):
    dec = np.stack([decode_image(j) for j in jpegs])
    with store.episode_writer(eid, {"source": f"/src/{eid}"}, frame_codec=codec) as w:
        for s in range(0, len(jpegs), chunk):
            w.append_frames(EncodedFrames.wrap(dec[s: s + chunk], jpegs[s: s + chunk]), np.arange(s, s + len(
                dec[s: s + chunk])) / 10.0)
        assert w.commit()
    return dec


def _one_line(err) -> str:
    text = str(err)
    assert "\n" not in text
    return text


@pytest.mark.parametrize("shard_max", [1024, 4, 5])
def test_packed_episode_round_trips_byte_for_byte_and_reads_with_plain_zarr(tmp_path, monkeypatch, shard_max):
    monkeypatch.setattr(layout, "FRAME_SHARD_MAX", shard_max)
    jpegs = _jpegs(gradient_frames(10, h=24, w=40, seed=1))
    store = sofdata.create_store(tmp_path / "s.zarr")
    dec = _write(store, "e", jpegs, chunk=3)
    ep = sofdata.open_store(tmp_path / "s.zarr").episode("e")
    arr = ep.path / "frames"
    want_shard = min(10, shard_max)
    assert frame_layout(arr) == want_shard and ep.meta["frame_layout"] == "packed"
    files = sorted(p.relative_to(arr).as_posix() for p in arr.rglob("*") if p.is_file())
    assert files == sorted(["zarr.json"] + [f"c/{k}/0/0/0" for k in range(-(-10 // want_shard))])
    assert [ep.frame_bytes(t) for t in range(10)] == jpegs  # source bytes, byte for byte
    np.testing.assert_array_equal(ep.frames(), dec)
    np.testing.assert_array_equal(ep.frames(3, 9), dec[3:9])  # across shard boundaries
    np.testing.assert_array_equal(ep.frames(9, 10), dec[9:])
    plain = zarr.open_array(str(arr), mode="r")
    assert plain.shape == (10, 24, 40, 3) and plain.dtype == np.uint8
    np.testing.assert_array_equal(plain[7], dec[7])
    np.testing.assert_array_equal(plain[:], dec)
    # the bytes as the spec lays them out: frame t is [offset, offset + nbytes - 4), then its crc32c
    path, off, n = frame_span(ep, 7)
    assert path.read_bytes()[off: off + n - 4] == jpegs[7]
    report = verify_store(tmp_path / "s.zarr")
    assert report.ok and not report.unchecked and report.bytes_checked > sum(map(len, jpegs))


def test_png_frames_larger_than_the_read_buffer(tmp_path):
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (3, 600, 700, 3), dtype=np.uint8)  # noise: PNG of ~1.2 MB each
    store = sofdata.create_store(tmp_path / "s.zarr")
    with store.episode_writer("e", {}, frame_codec="png") as w:
        w.append_frames(frames, np.arange(3) / 10)
        w.commit()
    ep = sofdata.open_store(tmp_path / "s.zarr").episode("e")
    assert min(len(ep.frame_bytes(t)) for t in range(3)) > 1 << 20
    np.testing.assert_array_equal(ep.frames(), frames)
    np.testing.assert_array_equal(ep.frames(1, 2)[0], frames[1])


def _old_store(tmp_path, monkeypatch):
    """A store as sofdata wrote it before packing: schema 2, one file per frame, no frame_layout anywhere."""
    monkeypatch.setenv(layout.FRAME_LAYOUT_ENV, layout.FILES)
    root = tmp_path / "old.zarr"
    store = sofdata.create_store(root)
    jpegs = _jpegs(gradient_frames(6, h=16, w=24, seed=2))
    dec = _write(store, "old", jpegs)
    monkeypatch.delenv(layout.FRAME_LAYOUT_ENV)
    doc = json.loads((root / "zarr.json").read_text())
    doc["attributes"]["sofdata"]["schema_version"] = 2
    (root / "zarr.json").write_text(json.dumps(doc))
    ep_json = root / "episodes" / "old" / "zarr.json"
    edoc = json.loads(ep_json.read_text())
    del edoc["attributes"]["sofdata"]["frame_layout"]
    ep_json.write_text(json.dumps(edoc))
    arr_json = root / "episodes" / "old" / "frames" / "zarr.json"
    adoc = json.loads(arr_json.read_text())
    del adoc["attributes"]["sofdata"]["frame_layout"]
    arr_json.write_text(json.dumps(adoc))
    return root, jpegs, dec


def test_an_old_one_file_per_frame_store_reads_verifies_and_takes_packed_episodes(tmp_path, monkeypatch, cli):
    root, jpegs, dec = _old_store(tmp_path, monkeypatch)
    frames_dir = root / "episodes" / "old" / "frames"
    assert (frames_dir / "c" / "5" / "0" / "0" / "0").read_bytes() == jpegs[5]  # cv2.imread-able files
    st = sofdata.open_store(root)
    old = st.episode("old")
    assert frame_layout(frames_dir) is None
    np.testing.assert_array_equal(old.frames(), dec)
    assert [old.frame_bytes(t) for t in range(6)] == jpegs
    np.testing.assert_array_equal(zarr.open_array(str(frames_dir), mode="r")[2], dec[2])
    assert verify_store(root).ok
    new = _write(st, "new", _jpegs(gradient_frames(5, h=16, w=24, seed=3)))
    st = sofdata.open_store(root)
    assert st.meta["schema_version"] == 3 and st.meta["upgraded_from"] == 2
    np.testing.assert_array_equal(st.episode("new").frames(), new)
    np.testing.assert_array_equal(st.episode("old").frames(), dec)
    assert frame_layout(root / "episodes" / "new" / "frames") == 5
    assert verify_store(root).ok
    assert "old" in cli("inspect", root).output


@pytest.mark.parametrize("damage", ["index byte", "truncated", "frame byte", "not a jpeg", "shard gone"])
def test_a_damaged_shard_is_one_line_naming_the_episode(tmp_path, damage, cli):
    store = sofdata.create_store(tmp_path / "s.zarr")
    jpegs = _jpegs(gradient_frames(8, h=24, w=32, seed=4))
    _write(store, "good", jpegs)
    _write(store, "bad", jpegs)
    ep = sofdata.open_store(tmp_path / "s.zarr").episode("bad")
    if damage == "index byte":
        flip_index_byte(ep, back=30)
    elif damage == "truncated":
        truncate_shard(ep, keep=len(shard_path(ep.path / "frames", 0).read_bytes()) - 100)
    elif damage == "frame byte":
        flip_frame_byte(ep, 5)
    elif damage == "not a jpeg":
        replace_frame(ep, 5, b"\xff\xd8 not a jpeg")
    else:
        shard_path(ep.path / "frames", 0).unlink()
    st = sofdata.open_store(tmp_path / "s.zarr")
    with pytest.raises(DamagedDataError) as info:
        st.episode("bad").frames()
    text = _one_line(info.value)
    assert "episode bad" in text
    if damage in ("frame byte", "not a jpeg"):
        assert "frame 5" in text
        np.testing.assert_array_equal(st.episode("bad").frames(0, 5), st.episode("good").frames(0, 5))
    np.testing.assert_array_equal(st.episode("good").frames().shape, (8, 24, 32, 3))
    res = cli("proxies", "--store", tmp_path / "s.zarr", "--size", "16", ok=False)
    assert res.exit_code == 1 and "episode bad" in res.output and "Traceback" not in res.output
    report = verify_store(tmp_path / "s.zarr")
    if damage == "not a jpeg":  # stored with a right crc32c: verify checks checksums (as for every array, no
        assert report.ok        # decoding); the bytes are what the writer wrote, and readers' decoding names it
        return
    assert [d.name for d in report.damaged] == ["bad"]
    reasons = report.damaged[0].reasons
    assert reasons and all("\n" not in r and "episode bad: frames" in r for r in reasons)
    assert verify_store(tmp_path / "s.zarr", repair=True).damaged[0].repaired
    st = sofdata.open_store(tmp_path / "s.zarr")
    assert [e.id for e in st.episodes()] == ["good"] and verify_store(tmp_path / "s.zarr").ok


@pytest.mark.parametrize("write_bytes, write_parts, short", [(1, 1000, False), (10_000, 3, False),
                                                             (1 << 30, 1000, True)])
def test_shard_bytes_do_not_depend_on_how_the_writes_are_batched(tmp_path, monkeypatch, write_bytes, write_parts,
                                                                 short):
    """The queued writev of a shard (every frame flushed at once, every few frames, or a writev the kernel
    cut short and plain writes finished) writes the same file as one frame at a time would: frames and
    their crc32c in order, the index and its crc32c at the end; verify and plain zarr read it."""
    from sofdata.store import frame_codec

    jpegs = _jpegs(gradient_frames(9, h=24, w=40, seed=7))
    ref = sofdata.create_store(tmp_path / "ref.zarr")
    _write(ref, "e", jpegs, chunk=2)
    monkeypatch.setattr(frame_codec.ShardWriter, "WRITE_BYTES", write_bytes)
    monkeypatch.setattr(frame_codec.ShardWriter, "WRITE_PARTS", write_parts)
    calls = []
    if short:
        real = os.writev

        def short_writev(fd, parts):  # writes only part of its first buffer: the rest goes by os.write
            calls.append(len(parts))
            return os.write(fd, bytes(parts[0])[: max(1, len(parts[0]) // 2)])

        monkeypatch.setattr(frame_codec.os, "writev", short_writev)
    store = sofdata.create_store(tmp_path / "s.zarr")
    dec = _write(store, "e", jpegs, chunk=2)
    if short:
        monkeypatch.setattr(frame_codec.os, "writev", real)
        assert calls == [2 * len(jpegs) + 2]  # one writev for the whole shard, index included
    a = shard_path(ref.episode("e").path / "frames", 0).read_bytes()
    b = shard_path(sofdata.open_store(store.root).episode("e").path / "frames", 0).read_bytes()
    assert a == b
    ep = sofdata.open_store(store.root).episode("e")
    np.testing.assert_array_equal(ep.frames(), dec)
    assert [ep.frame_bytes(t) for t in range(len(jpegs))] == jpegs
    assert verify_store(store.root).ok
    np.testing.assert_array_equal(zarr.open_array(str(ep.path / "frames"), mode="r")[:], dec)


_SLOW_WRITER = textwrap.dedent('''
    import sys, time
    import numpy as np
    import sofdata
    from sofdata.store.frame_codec import EncodedFrames, ShardWriter, decode_image
    ShardWriter.WRITE_BYTES = 1  # each frame written as it comes (not queued): the kill lands in a half-written shard
    jpegs = [open(p, "rb").read() for p in sys.argv[2:]]
    dec = np.stack([decode_image(j) for j in jpegs])
    store = sofdata.open_store(sys.argv[1])
    with store.episode_writer("first", {}) as w:
        w.append_frames(EncodedFrames.wrap(dec, jpegs), np.arange(len(jpegs)) / 10)
        w.commit()
    with store.episode_writer("second", {}) as w:
        for t in range(10_000):
            w.append_frames(EncodedFrames.wrap(dec[:1], jpegs[:1]), np.array([t / 10]))
            if t == 20:
                print("writing", flush=True)
            time.sleep(0.002)
        w.commit()
''')


def test_a_kill_during_the_shard_write_leaves_no_episode_that_looks_complete(tmp_path):
    root = tmp_path / "s.zarr"
    sofdata.create_store(root)
    paths = []
    for t, data in enumerate(_jpegs(gradient_frames(6, h=24, w=32, seed=5))):
        paths.append(tmp_path / f"{t}.jpg")
        paths[-1].write_bytes(data)
    script = tmp_path / "writer.py"
    script.write_text(_SLOW_WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(root), *map(str, paths)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing", proc.stderr.read()
        staged = [p for p in (root / ".staging").iterdir() if p.name.startswith("second.")]
        deadline = time.time() + 30
        while time.time() < deadline and not any(p.stat().st_size for p in staged[0].rglob("c/0/0/0/0")):
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    shard = next(staged[0].rglob("c/0/0/0/0"))
    assert shard.stat().st_size > 0  # killed with the shard half written (no index yet)
    st = sofdata.open_store(root)
    assert [e.id for e in st.episodes()] == ["first"]  # the half episode is not visible
    assert not (root / "episodes" / "second").exists()
    assert verify_store(root).ok and [ep.frame_bytes(0) for ep in st.episodes()] == [paths[0].read_bytes()]
    jpegs = [p.read_bytes() for p in paths]
    _write(st, "third", jpegs)
    assert clean_stale_staging(root) and not any((root / ".staging").iterdir())  # what the dead writer left
    assert sorted(e.id for e in sofdata.open_store(root).episodes()) == ["first", "third"]


def test_long_reads_go_in_bounded_spans(tmp_path, monkeypatch):
    """A range of frames is read in spans of at most _SPAN_BYTES (the thread's read buffer stays bounded
    whatever the range): the frames are the same for any span size, a frame larger than the span included."""
    from sofdata.store import frame_codec

    jpegs = _jpegs(gradient_frames(12, h=24, w=40, seed=6))
    store = sofdata.create_store(tmp_path / "s.zarr")
    dec = _write(store, "e", jpegs)
    small = np.stack([frame_codec.decode_image_at(np.frombuffer(j, np.uint8), (24, 40), (12, 12))
                      for j in jpegs[5:11]])  # frame by frame, no span
    for span in (1, max(map(len, jpegs)) + 4, 3 * max(map(len, jpegs)), 1 << 30):
        monkeypatch.setattr(frame_codec, "_SPAN_BYTES", span)
        ep = sofdata.open_store(tmp_path / "s.zarr").episode("e")
        np.testing.assert_array_equal(ep.frames(), dec)
        np.testing.assert_array_equal(ep.frames(5, 11, size=12), small)
