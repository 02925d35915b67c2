"""Hugging Face export round trip, and LeRobot v2.1 / v3.0 folders written here with pyarrow + PyAV."""

import json
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import sofdata

sys.path.insert(0, str(Path(__file__).parent / "skills"))


@pytest.fixture(scope="module")
def tokenized(tmp_path_factory):
    from synthetic import pattern_store

    from sofdata.skills.model import preset
    from sofdata.skills.tokenize import run_tokenize
    from sofdata.skills.train import train_tokenizer

    root = tmp_path_factory.mktemp("hf")
    store = pattern_store(root / "s.zarr", episodes_per_pattern=2, t=20)
    with store.episode_writer("labeled", {"task": "right", "language": "move right", "source": "x"}) as w:
        w.append_frames(np.zeros((20, 16, 16, 3), np.uint8), np.arange(20) / 10)
        w.set_actions(np.arange(19 * 4, dtype=np.float32).reshape(19, 4))
        w.commit()
    src = sofdata.open_store(root / "s.zarr").episode("right-0")
    with store.product_writer("labeled", "flow", "synthetic") as pw:
        pw.append("flow", src.flow("synthetic").astype(np.float16))
        pw.write("index", src.flow_index("synthetic"))
        pw.commit({"kind": "flow"})
    train_tokenizer(root / "s.zarr", root / "tok", preset("tiny", horizon=8, batch=16), steps=3)
    run_tokenize(root / "s.zarr", root / "tok", stride=2)
    return root


def test_export_hf_roundtrip(tokenized, cli):
    import datasets

    out = tokenized / "export"
    cli("export", "hf", "--store", tokenized / "s.zarr", "--out", out, "--flow", "synthetic", "--flow-size", "8",
        "--with-frames")
    ds = datasets.load_from_disk(str(out))
    assert set(ds) == {"train", "validation"}
    st = sofdata.open_store(tokenized / "s.zarr")
    rows = {(r["episode_id"], r["start"]): r for split in ds.values() for r in split}
    total = 0
    for ep in st.episodes():
        codes, starts = ep.skills()
        total += len(starts)
        for c, s in zip(codes, starts):
            row = rows[(ep.id, int(s))]
            assert row["codes"] == c.tolist() and row["language"] == ep.language and row["task"] == ep.task
            assert np.asarray(row["first_frame"]).shape == (16, 16, 3)
            np.testing.assert_array_equal(np.asarray(row["first_frame"]), ep.frames(int(s), int(s) + 1)[0])
            assert np.asarray(row["flow"]).shape == (8, 8, 8, 2)
    assert len(rows) == total
    lab = rows[("labeled", 2)]
    assert lab["has_actions"] and np.asarray(lab["actions"]).shape == (8, 4) and lab["actions"][0][0] == 8
    assert ds["train"].features["codes"].feature.dtype == "int16"
    card = (out / "README.md").read_text()
    assert "skill version" in card and "tokenizer checkpoint sha256" in card and "estimator synthetic" in card


def _video(path: Path, frames: np.ndarray, fps: int):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        s.options = {"crf": "10"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _frames(n, seed):
    yy, xx = np.mgrid[0:32, 0:48]
    out = np.zeros((n, 32, 48, 3), np.uint8)
    for i in range(n):
        out[i, ..., 0] = 40 + seed * 60
        out[i, ..., 1] = (xx * 4 + 8 * i) % 256
        out[i, ..., 2] = yy * 6
    return out


FEATURES = {"observation.images.top": {"dtype": "video", "shape": [32, 48, 3]},
            "observation.state": {"dtype": "float32", "shape": [2]}, "action": {"dtype": "float32", "shape": [2]},
            "timestamp": {"dtype": "float32", "shape": [1]}}


def _table(e, n, start_index, task_index):
    return {"timestamp": (np.arange(n) / 10).astype(np.float32), "frame_index": np.arange(n),
            "episode_index": np.full(n, e), "index": start_index + np.arange(n), "task_index": np.full(n, task_index),
            "observation.state": [[float(i), float(e)] for i in range(n)], "action": [[float(e), float(i)] for i in range(n)]}


def lerobot_v3(root: Path, lengths=(6, 5)):
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10, "features": FEATURES,
                                                          "total_episodes": len(lengths)}))
    pq.write_table(pa.table({"task_index": [0, 1], "task": ["pick the cube", "push the cube"]}), root / "meta" / "tasks.parquet")
    rows, eps, frames, t0, idx = {}, [], [], 0.0, 0
    for e, n in enumerate(lengths):
        for k, v in _table(e, n, idx, e).items():
            rows.setdefault(k, []).extend(list(v))
        eps.append({"episode_index": e, "tasks": [["pick the cube", "push the cube"][e]], "length": n,
                    "dataset_from_index": idx, "dataset_to_index": idx + n, "data/chunk_index": 0, "data/file_index": 0,
                    "videos/observation.images.top/chunk_index": 0, "videos/observation.images.top/file_index": 0,
                    "videos/observation.images.top/from_timestamp": t0,
                    "videos/observation.images.top/to_timestamp": t0 + n / 10})
        frames.append(_frames(n, e))
        t0 += n / 10
        idx += n
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(rows), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.Table.from_pylist(eps), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    _video(root / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4", np.concatenate(frames), 10)
    return frames


def lerobot_v21(root: Path, lengths=(4, 7)):
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 10, "chunks_size": 1000,
                                                          "features": FEATURES}))
    (root / "meta" / "tasks.jsonl").write_text('{"task_index": 0, "task": "stack the blocks"}\n')
    frames = []
    with open(root / "meta" / "episodes.jsonl", "w") as f:
        for e, n in enumerate(lengths):
            f.write(json.dumps({"episode_index": e, "tasks": ["stack the blocks"], "length": n}) + "\n")
            (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(_table(e, n, 0, 0)), root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
            fr = _frames(n, e)
            _video(root / "videos" / "chunk-000" / "observation.images.top" / f"episode_{e:06d}.mp4", fr, 10)
            frames.append(fr)
    return frames


@pytest.mark.parametrize("layout", ["v3.0", "v2.1"])
def test_lerobot_ingest(tmp_path, cli, layout):
    root = tmp_path / "ds"
    frames = lerobot_v3(root) if layout == "v3.0" else lerobot_v21(root)
    cli("ingest", "lerobot", root, "--store", tmp_path / "s.zarr", "--camera", "observation.images.top")
    eps = sofdata.open_store(tmp_path / "s.zarr").episodes()
    assert [e.num_frames for e in eps] == [len(f) for f in frames]
    for e, (ep, want) in enumerate(zip(eps, frames)):
        assert np.abs(ep.frames().astype(int) - want).mean() < 4  # h264 tolerance
        assert ep.actions().shape == (len(want), 2) and ep.actions()[1].tolist() == [e, 1]
        np.testing.assert_allclose(ep.timestamps(), np.arange(len(want)) / 10, atol=1e-5)
    want_tasks = ["pick the cube", "push the cube"] if layout == "v3.0" else ["stack the blocks"] * 2
    assert [e.language for e in eps] == want_tasks


def test_lerobot_ingest_on_local_workers_equals_in_process(tmp_path, cli):
    roots = [tmp_path / "v3", tmp_path / "v21"]
    lerobot_v3(roots[0]), lerobot_v21(roots[1])
    cam = ("--camera", "observation.images.top")
    cli("ingest", "lerobot", *roots, "--store", tmp_path / "one.zarr", *cam)
    cli("ingest", "lerobot", *roots, "--store", tmp_path / "many.zarr", *cam, "--workers", "2")
    one, many = sofdata.open_store(tmp_path / "one.zarr"), sofdata.open_store(tmp_path / "many.zarr")
    assert many.episode_ids() == one.episode_ids() and len(one) == 4
    for a, b in zip(one.episodes(), many.episodes()):
        np.testing.assert_array_equal(a.frames(), b.frames())
        np.testing.assert_array_equal(a.actions(), b.actions())
        assert a.language == b.language


def test_lerobot_bad_inputs(tmp_path, cli):
    root = tmp_path / "ds"
    lerobot_v21(root)
    r = cli("ingest", "lerobot", root, "--store", tmp_path / "a.zarr", "--camera", "observation.state", ok=False)
    assert "is not a camera" in r.output
    (root / "videos" / "chunk-000" / "observation.images.top" / "episode_000001.mp4").unlink()
    r = cli("ingest", "lerobot", root, "--store", tmp_path / "b.zarr", ok=False)
    assert "missing video file" in r.output and "episode_000001" in r.output
    assert len(sofdata.open_store(tmp_path / "b.zarr").episodes()) == 1
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v9.9"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    r = cli("ingest", "lerobot", root, "--store", tmp_path / "c.zarr", ok=False)
    assert "unknown LeRobot codebase_version 'v9.9'" in r.output
