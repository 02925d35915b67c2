"""The chunk record a commit writes is made from what the writer wrote (not read back from the staged tree):
it must be exactly the record computed from the committed files, and every crc32c stored with a chunk must be
the checksum of the bytes on disk."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import zarr

import sofdata
from sofdata.store import layout
from sofdata.store.frame_codec import EncodedFrames
from sofdata.store.integrity import array_dirs, check_array, chunk_record


def _frames(t: int, h: int = 24, w: int = 32, seed: int = 0) -> EncodedFrames:
    rng = np.random.default_rng(seed)
    raw = cv2.GaussianBlur(rng.integers(0, 255, (t * h, w, 3), dtype=np.uint8), (0, 0), 2).reshape(t, h, w, 3)
    enc = [cv2.imencode(".jpg", f[..., ::-1])[1].tobytes() for f in raw]
    dec = np.stack([cv2.imdecode(np.frombuffer(e, np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for e in enc])
    return EncodedFrames.wrap(np.ascontiguousarray(dec), enc)


def _record_of(group_dir):
    doc = json.loads((group_dir / "zarr.json").read_bytes())
    return doc["attributes"][layout.META_KEY][layout.INTEGRITY_KEY]


@pytest.fixture
def read_back(monkeypatch):
    """Counts the commits whose record was read back from the staged files (zarr wrote into the group)."""
    from sofdata.store import writer

    calls = []

    def counted(path):
        calls.append(path)
        return chunk_record(path)

    monkeypatch.setattr(writer, "chunk_record", counted)
    return calls


def _assert_on_disk(group_dir):
    """The committed record equals the one computed from the files, and every chunk's checksum holds."""
    recorded = _record_of(group_dir)
    assert recorded == chunk_record(group_dir)
    assert recorded["arrays"]  # something was recorded
    for name, path in array_dirs(group_dir):
        check = check_array(path, recorded["arrays"][name], name)
        assert check.problems == [], check.problems
        assert check.bytes > 0 or recorded["arrays"][name]["absent"]


@pytest.mark.parametrize("codec,frame_layout", [("source", "packed"), ("source", "files"), ("png", "packed"),
                                                ("raw", "packed")])
def test_episode_record_equals_files(tmp_path, monkeypatch, read_back, codec, frame_layout):
    monkeypatch.setenv(layout.FRAME_LAYOUT_ENV, frame_layout)
    monkeypatch.setattr(layout, "FRAME_SHARD_MAX", 4)  # 10 frames: three shards when packed
    st = sofdata.create_store(tmp_path / "s.zarr")
    rng = np.random.default_rng(1)
    t = 10
    for i, heldout in enumerate((False, True)):
        with st.episode_writer(f"ep{i}", {"language": "pick"}, frame_codec=codec) as w:
            w.append_frames(_frames(6, seed=i), np.arange(6) / 10)
            w.append_frames(_frames(4, seed=i + 5), np.arange(6, 10) / 10)
            w.set_actions(rng.normal(size=(t - 1, 7)).astype(np.float32), heldout=heldout)
            w.set_state("joint", rng.normal(size=(t, 8)).astype(np.float32))
            w.set_state("gripper", rng.normal(size=t).astype(np.float32))
            assert w.commit()
    # made in memory, except where zarr wrote the frames (raw: a Blosc array appended through zarr)
    assert len(read_back) == (2 if codec == "raw" else 0)
    for ep in st.episodes():
        _assert_on_disk(ep.path)
        names = set(_record_of(ep.path)["arrays"])
        assert {"frames", "timestamps", "states/joint", "states/gripper"} <= names
        np.testing.assert_array_equal(ep.timestamps(), np.arange(10) / 10)
        assert ep.frames().shape == (10, 24, 32, 3)
        plain = zarr.open_group(str(ep.path), mode="r")  # readable with plain zarr
        np.testing.assert_array_equal(plain["timestamps"][:], np.arange(10) / 10)
        assert plain["states/joint"].shape == (10, 8)
        assert isinstance(plain["states"], zarr.Group)  # a group of its own (zarr 3 has no implicit groups)
        assert sorted(plain["states"].array_keys()) == ["gripper", "joint"]


def test_product_record_equals_files(tmp_path, read_back):
    st = sofdata.create_store(tmp_path / "s.zarr")
    with st.episode_writer("ep0", {}) as w:
        w.append_frames(_frames(9), np.arange(9) / 10)
        w.commit()
    rng = np.random.default_rng(2)
    # preallocated arrays written in whole chunks, one chunk left unwritten (absent), a fixed-point array
    with st.product_writer("ep0", layout.FLOW, "v1") as pw:
        pw.create("flow", (8, 6, 5, 2), "float32", chunk_t=3)
        pw.write_rows("flow", 0, rng.normal(size=(3, 6, 5, 2)).astype(np.float32))
        pw.write_rows("flow", 6, rng.normal(size=(2, 6, 5, 2)).astype(np.float32))
        pw.create("fixed", (8, 6, 5, 2), "float32", chunk_t=4, fixed_scale=64)
        pw.write_rows("fixed", 0, rng.integers(-100, 100, (8, 6, 5, 2)).astype(np.int16))
        pw.write("conf", rng.normal(size=(8,)).astype(np.float32))
        assert pw.commit({"estimator": "test"})
    assert read_back == []
    product = layout.product_dir(st.root, "ep0", layout.FLOW, "v1")
    _assert_on_disk(product)
    assert _record_of(product)["arrays"]["flow"]["absent"] == ["c/1/0/0/0"]
    # rows that are not whole chunks go through zarr: the record is then read back from the files
    with st.product_writer("ep0", layout.SKILLS, "v1") as pw:
        pw.create("tokens", (7, 3), "float32", chunk_t=4)
        pw.write_rows("tokens", 1, rng.normal(size=(2, 3)).astype(np.float32))
        pw.append("codes", rng.integers(0, 9, (5, 2)).astype(np.int32), chunk_t=2)
        assert pw.commit({"model": "test"})
    assert len(read_back) == 1
    _assert_on_disk(layout.product_dir(st.root, "ep0", layout.SKILLS, "v1"))
