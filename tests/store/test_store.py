import json
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

import sofdata
from sofdata.errors import ProductError, StoreError
from sofdata.store import layout


def _write(store, eid, t=5, h=6, w=7, actions=True):
    frames = np.random.default_rng(len(eid)).integers(0, 255, (t, h, w, 3), dtype=np.uint8)
    with store.episode_writer(eid, {"language": eid}) as wr:
        wr.append_frames(frames, np.arange(t) / 10.0)
        if actions:
            wr.set_actions(np.ones((t, 4)))
        wr.commit()
    return frames


@settings(max_examples=15, deadline=None)
@given(t=st.integers(1, 40), h=st.integers(1, 9), w=st.integers(1, 9), split=st.integers(1, 17))
def test_roundtrip_any_shape_and_append_pattern(tmp_path_factory, t, h, w, split):
    store = sofdata.create_store(tmp_path_factory.mktemp("s") / "s.zarr")
    frames = np.random.default_rng(t).integers(0, 255, (t, h, w, 3), dtype=np.uint8)
    with store.episode_writer("e", {}) as wr:
        for s in range(0, t, split):
            wr.append_frames(frames[s : s + split], np.arange(s, min(t, s + split)) * 0.5)
        wr.commit()
    ep = sofdata.open_store(store.root).episode("e")
    np.testing.assert_array_equal(ep.frames(), frames)
    np.testing.assert_allclose(ep.timestamps(), np.arange(t) * 0.5)
    assert ep.num_frames == t and ep.actions() is None


def test_exception_inside_writer_leaves_nothing(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    with pytest.raises(RuntimeError):
        with store.episode_writer("e", {}) as wr:
            wr.append_frames(np.zeros((3, 4, 4, 3), np.uint8), np.arange(3.0))
            raise RuntimeError("boom")
    assert store.episode_ids() == []
    assert not any((store.root / layout.STAGING).iterdir())


def test_frame_action_length_mismatch_rejected(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    with store.episode_writer("e", {}) as wr:
        wr.append_frames(np.zeros((5, 4, 4, 3), np.uint8), np.arange(5.0))
        wr.set_actions(np.zeros((2, 3)))
        with pytest.raises(StoreError, match="5 frames but 2 actions"):
            wr.commit()
    assert store.episode_ids() == []


@pytest.mark.parametrize("bad", ["../x", "a/b", ".hidden", "", "a..b", "x" * 300, "é"])
def test_episode_ids_cannot_escape(tmp_path, bad):
    store = sofdata.create_store(tmp_path / "s.zarr")
    with pytest.raises(StoreError, match="invalid episode id"):
        store.episode_writer(bad, {})


def test_sanitize_makes_valid_ids():
    for text in ["../../etc/passwd", "a b/c", "...", "demo_3", "ÄÖ"]:
        assert layout.is_valid_id(layout.sanitize_id(text))


def test_unknown_schema_version_fails_clearly(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    doc = json.loads((store.root / "zarr.json").read_text())
    doc["attributes"]["sofdata"]["schema_version"] = 99
    (store.root / "zarr.json").write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="schema_version 99"):
        sofdata.open_store(store.root)
    with pytest.raises(StoreError, match="no sofdata store"):
        sofdata.open_store(tmp_path / "nope.zarr")


def test_product_versions_side_by_side_and_resolution(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    _write(store, "e")
    with pytest.raises(ProductError, match="no flow version yet"):
        store.resolve_product("flow", None)
    for name, value in (("dis-a", 1.0), ("dis-b", 2.0)):
        store.register_product("flow", name, {"estimator": "dis"})
        with store.product_writer("e", "flow", name) as pw:
            pw.append("flow", np.full((4, 6, 7, 2), value, np.float16))
            pw.write("index", np.zeros((4, 2), np.int32))
            pw.commit({"version": name})
    ep = store.episode("e")
    assert ep.product_names("flow") == ["dis-a", "dis-b"]
    assert ep.flow("dis-b")[0, 0, 0, 0] == 2.0
    with pytest.raises(ProductError, match="pass --flow NAME"):
        ep.flow()


def _parallel_writer(args):
    root, eid = args
    store = sofdata.open_store(root)
    return eid, int(_write(store, eid, t=33, h=16, w=16).sum())


def test_parallel_writers_distinct_episodes(tmp_path):
    store = sofdata.create_store(tmp_path / "s.zarr")
    ids = [f"ep{i}" for i in range(8)]
    with ProcessPoolExecutor(4) as pool:
        sums = dict(pool.map(_parallel_writer, [(str(store.root), e) for e in ids]))
    reopened = sofdata.open_store(store.root)
    assert reopened.episode_ids() == sorted(ids)
    for ep in reopened.episodes():
        assert int(ep.frames().sum()) == sums[ep.id]


@pytest.mark.parametrize("fixed", [True, False])
@pytest.mark.parametrize("rows", [63, 64, 5])
def test_product_chunks_written_directly_equal_zarrs_own(tmp_path, fixed, rows):
    """ProductWriter writes whole chunks with the array's codecs itself: every file (chunks, zarr.json)
    equals what zarr writes for the same array and data, whole-chunk writes and others alike."""
    import zarr

    from sofdata.store.integrity import open_checked

    store = sofdata.create_store(tmp_path / "s.zarr")
    with store.episode_writer("e0", {"source": "t"}) as w:
        w.append_frames(np.zeros((2, 8, 8, 3), np.uint8), np.arange(2.0))
        w.commit()
    rng = np.random.default_rng(rows)
    dtype = "int16" if fixed else "float16"
    data = (rng.normal(size=(rows, 6, 10, 2)) * 300).astype(dtype)
    pw = store.product_writer("e0", "flow", "v")
    pw.create("flow", data.shape, dtype, fixed_scale=layout.FLOW_FIXED_SCALE if fixed else None)
    assert pw._direct["flow"].supported
    pw.write_rows("flow", 0, data[:16])  # whole chunks: written directly
    pw.write_rows("flow", 16, data[16:19])  # not whole chunks: through zarr
    pw.write_rows("flow", 19, data[19:24])  # completes the chunk through zarr
    if rows > 24:
        pw.write_rows("flow", 24, data[24:])  # whole chunks to the end, the last one short: directly
    staged = pw.path
    pw._final_meta.clear()  # compare the int16 array as written (its float32 zarr.json is zarr-made)
    ref = zarr.create_array(str(tmp_path / "ref"), shape=data.shape, dtype=dtype,
                            chunks=(layout.FLOW_CHUNK_T, *data.shape[1:]), fill_value=0,
                            compressors=layout.checksummed(layout.FLOW_FIXED_CODEC if fixed else layout.FLOW_CODEC),
                            config={"write_empty_chunks": True})
    ref[:] = data
    got = {p.relative_to(staged / "flow"): p.read_bytes() for p in (staged / "flow").rglob("*") if p.is_file()}
    want = {p.relative_to(tmp_path / "ref"): p.read_bytes() for p in (tmp_path / "ref").rglob("*") if p.is_file()}
    assert got.keys() == want.keys() and got == want
    np.testing.assert_array_equal(open_checked(staged / "flow", "flow", None)[:], data)
    pw.abort()


@pytest.mark.parametrize("rows", [63, 1, 5000])
def test_whole_arrays_and_group_metadata_written_directly_equal_zarrs_own(tmp_path, rows):
    """Arrays written whole (flow index, timestamps, actions): the files equal what zarr writes itself; the
    committed group's zarr.json (compact JSON, see ``writer._group_doc``) is zarr's document once parsed."""
    import zarr

    store = sofdata.create_store(tmp_path / "s.zarr")
    with store.episode_writer("e0", {"source": "t"}) as w:
        w.append_frames(np.zeros((2, 8, 8, 3), np.uint8), np.arange(2.0))
        w.commit()
    rng = np.random.default_rng(rows)
    arrays = {"index": np.stack([np.arange(rows), np.arange(rows) + 1], 1).astype(np.int32),
              "times": rng.normal(size=rows), "acts": rng.normal(size=(rows, 7)).astype(np.float32)}
    pw = store.product_writer("e0", "flow", "v")
    for name, data in arrays.items():
        pw.write(name, data)
    attrs = {"kind": "flow", "x": [1.5, None, "é"], "nested": {"a": 1}}
    assert pw.commit(attrs)
    final = layout.product_dir(store.root, "e0", "flow", "v")
    ref = zarr.open_group(str(tmp_path / "ref"), mode="w")
    for name, data in arrays.items():
        ref.create_array(name, shape=data.shape, dtype=data.dtype, chunks=(min(4096, rows), *data.shape[1:]),
                         compressors=layout.checksummed(layout.NUMERIC_CODEC))[...] = data

    def files(root):
        return {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.is_file() and p.parent != root}

    assert files(final) == files(tmp_path / "ref")
    doc = json.loads((final / "zarr.json").read_text())
    ref.attrs[layout.META_KEY] = doc["attributes"][layout.META_KEY]
    assert doc == json.loads((tmp_path / "ref" / "zarr.json").read_text())
    assert doc["attributes"][layout.META_KEY]["x"] == attrs["x"]
    store.register_product("flow", "v", {})
    ep = sofdata.open_store(store.root).episode("e0")
    np.testing.assert_array_equal(ep._product_array("flow", "v", "index")[:], arrays["index"])
    assert ep.product_lineage("flow", "v")["nested"] == {"a": 1}


def test_direct_row_reads_equal_zarr_and_catch_damage(tmp_path):
    """Row slices of Blosc+crc32c arrays are decoded by the array's codecs without zarr's pipeline: the
    values equal zarr's for every slice; a lost chunk and a corrupt one are DamagedDataError."""
    import zarr

    from sofdata.errors import DamagedDataError

    store = sofdata.create_store(tmp_path / "s.zarr")
    frames = np.random.default_rng(0).integers(0, 256, (37, 12, 10, 3), dtype=np.uint8)
    with store.episode_writer("e0", {"source": "t"}, frame_codec="raw") as w:
        w.append_frames(frames, np.arange(37.0))
        w.commit()
    ep = sofdata.open_store(store.root).episode("e0")
    plain = zarr.open_array(str(ep.path / "frames"), mode="r")
    for lo, hi in [(0, 37), (3, 5), (15, 17), (16, 32), (36, 37), (5, 5), (30, 99), (-4, None)]:
        np.testing.assert_array_equal(ep.frames(lo, hi), plain[lo:hi])
    assert ep._raw_frames._direct is not None  # the direct path was taken
    np.testing.assert_array_equal(ep.timestamps(), np.arange(37.0))
    (ep.path / "frames" / "c" / "1" / "0" / "0" / "0").unlink()
    with pytest.raises(DamagedDataError, match="missing"):
        ep.frames(10, 20)
    np.testing.assert_array_equal(ep.frames(0, 16), frames[:16])
    chunk = ep.path / "frames" / "c" / "2" / "0" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    with pytest.raises(DamagedDataError, match="corrupt"):
        ep.frames(33, 35)


def test_direct_row_reads_of_fixed_point_flow_equal_zarr(tmp_path):
    """fixed16 flow (FixedScaleOffset filter before Blosc) is read by the direct path too, value for value."""
    import zarr

    from sofdata.errors import DamagedDataError
    from sofdata.store.integrity import open_checked

    store = sofdata.create_store(tmp_path / "s.zarr")
    with store.episode_writer("e0", {"source": "t"}) as w:
        w.append_frames(np.zeros((2, 8, 8, 3), np.uint8), np.arange(2.0))
        w.commit()
    data = np.round(np.random.default_rng(1).normal(size=(21, 6, 10, 2)) * 300).astype(np.int16)
    pw = store.product_writer("e0", "flow", "v")
    pw.create("flow", data.shape, "int16", fixed_scale=layout.FLOW_FIXED_SCALE)
    pw.write_rows("flow", 0, data)
    assert pw.commit({"kind": "flow"})
    path = layout.product_dir(store.root, "e0", "flow", "v") / "flow"
    arr = open_checked(path, "flow", None)
    plain = zarr.open_array(str(path), mode="r")
    assert plain.dtype == np.float32
    for lo, hi in [(0, 21), (3, 5), (7, 9), (8, 16), (20, 21), (4, 4)]:
        got = arr[lo:hi]
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, plain[lo:hi])
    np.testing.assert_allclose(arr[0:21], data / layout.FLOW_FIXED_SCALE, rtol=0, atol=1e-6)
    assert arr._direct is not None  # the direct path was taken
    chunk = path / "c" / "1" / "0" / "0" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    with pytest.raises(DamagedDataError, match="corrupt"):
        arr[9:10]


@pytest.mark.parametrize("scale, offset", [(64, 0), (1024, 0), (10, 0), (64, 0.5)])
def test_fixed_scale_decode_equals_numcodecs(scale, offset):
    import numcodecs

    from sofdata.store.integrity import _fixed_scale_decode

    codec = numcodecs.get_codec({"id": "fixedscaleoffset", "offset": offset, "scale": scale, "dtype": "<f4",
                                 "astype": "<i2"})
    x = np.random.default_rng(scale).integers(-32768, 32768, (3, 5, 7, 2)).astype(np.int16)
    got = _fixed_scale_decode(codec, x)
    assert got.dtype == np.float32 and got.shape == x.shape
    np.testing.assert_array_equal(got, codec.decode(x).reshape(x.shape))


def test_group_doc_is_zarrs(tmp_path):
    """The episode and product group documents the writer makes itself (compact JSON) are the document zarr
    writes once parsed, and plain zarr opens a group from one with the same attributes."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.group import GroupMetadata

    from sofdata.store.writer import _group_doc

    for i, attrs in enumerate(({}, {"sofdata": {"id": "e", "fps": 5.0, "nan": float("nan"), "keys": ["a", "b"],
                                                "n": None, "nested": {"x": [1, 2.5, {"y": True}]},
                                                "text": "caf\u00e9 \u2713"}})):
        zarrs = GroupMetadata(attributes=attrs).to_buffer_dict(default_buffer_prototype())["zarr.json"].to_bytes()
        ours = _group_doc(attrs)
        assert json.dumps(json.loads(ours), sort_keys=True) == json.dumps(json.loads(zarrs), sort_keys=True)
        assert b"\n" not in ours  # compact
        (tmp_path / f"g{i}").mkdir()
        (tmp_path / f"g{i}" / "zarr.json").write_bytes(ours)
        got = dict(zarr.open_group(str(tmp_path / f"g{i}"), mode="r").attrs)
        assert json.dumps(got, sort_keys=True) == json.dumps(attrs, sort_keys=True)


def _old_fingerprint(path):
    """The fingerprint's definition before its walk was rewritten (pathlib rglob): the reference."""
    import hashlib

    from sofdata.store.lineage import _EDGE_BYTES

    if path.is_dir():
        h = hashlib.sha256()
        for child in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(str(child.relative_to(path)).encode())
            h.update(_old_fingerprint(child).encode())
        return "dir:" + h.hexdigest()[:24]
    st = path.stat()
    h = hashlib.sha256(f"{st.st_size}:{st.st_mtime_ns}".encode())
    with open(path, "rb") as f:
        h.update(f.read(_EDGE_BYTES))
        if st.st_size > 2 * _EDGE_BYTES:
            f.seek(-_EDGE_BYTES, os.SEEK_END)
            h.update(f.read(_EDGE_BYTES))
    return h.hexdigest()[:24]


def test_folder_fingerprint_is_the_same_digest_as_before_its_walk_was_rewritten(tmp_path):
    """Stored source fingerprints must not change (every episode would be ingested again): nested folders,
    hidden files, names that sort differently as strings and as paths, symlinks to files and folders, a
    broken symlink, a file over 2 MiB."""
    from sofdata.store.lineage import file_fingerprint

    top = tmp_path / "traj"
    (top / "images0").mkdir(parents=True)
    (top / "images0-b").mkdir()
    (top / "a" / "b" / "c").mkdir(parents=True)
    for i in (0, 1, 10, 2):
        (top / "images0" / f"im_{i}.jpg").write_bytes(bytes([i]) * (100 + i))
    (top / "images0-b" / "x").write_bytes(b"x")
    (top / "images0.txt").write_text("sorts between the folders as a string")
    (top / ".hidden").write_text("h")
    (top / "a" / "b" / "c" / "deep.bin").write_bytes(os.urandom(3 * 2**20))
    (top / "link-to-file").symlink_to(top / "images0.txt")
    (top / "link-to-dir").symlink_to(top / "a")
    (top / "broken").symlink_to(top / "nowhere")
    os.utime(top / ".hidden", ns=(1, 123456789))
    assert file_fingerprint(top) == _old_fingerprint(top)
    assert file_fingerprint(top / "a" / "b" / "c" / "deep.bin") == _old_fingerprint(top / "a" / "b" / "c" / "deep.bin")
    (top / "images0" / "im_2.jpg").write_bytes(b"changed")
    assert file_fingerprint(top) == _old_fingerprint(top)
