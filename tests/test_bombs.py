"""Bounded resources on hostile input (issue 43): sizes are read from headers and checked against the
memory budget before anything is decoded; bombs end in one line, the batch goes on, memory stays flat.

The bomb corpus is built by ``bombs.py`` with the formats' own writers (then patched or hand-deflated).
The fuzz suite (test_fuzz_inputs.py) runs every bomb through the CLI next to good files; the slow test
here runs each in a fresh interpreter and measures its peak RSS above the baseline after imports.
"""

from __future__ import annotations

import json
import resource
import struct
import threading

import cv2
import numpy as np
import pytest
from bombs import (
    CASES,
    LENGTH_CASES,
    build_case,
    build_length_case,
    jpeg_bomb,
    patch_sof,
    peak_rss,
    png_bomb,
    write_zarr_bomb_episode,
)

import sofdata
from sofdata.errors import BudgetError, item_line
from sofdata.sources.images import (
    CHUNK_BYTES,
    chunk_frames,
    current_budget,
    decode_image_bytes,
    frame_budget,
    image_size,
    parse_pixels,
)


def _jpeg(h: int, w: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 90, np.uint8))
    assert ok
    return buf.tobytes()


def test_image_size_reads_the_header_not_the_pixels():
    assert image_size(_jpeg(24, 40)) == (24, 40)
    assert image_size(jpeg_bomb()) == (30000, 30000)
    _, png = cv2.imencode(".png", np.zeros((7, 9, 3), np.uint8))
    assert image_size(png.tobytes()) == (7, 9)
    assert image_size(png_bomb(1000)) == (1000, 1000)
    _, webp = cv2.imencode(".webp", np.zeros((5, 6, 3), np.uint8))  # another format: Pillow's lazy header read
    assert image_size(webp.tobytes()) == (5, 6)
    assert image_size(b"\x00garbage" * 10) is None
    # an EXIF thumbnail (a whole JPEG inside APP1) is not taken for the frame header
    main, thumb = _jpeg(32, 48), patch_sof(_jpeg(8, 8), 30000, 30000)
    app1 = b"Exif\x00\x00" + thumb
    with_exif = main[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + main[2:]
    assert image_size(with_exif) == (32, 48)
    assert decode_image_bytes(with_exif).shape == (32, 48, 3)


def test_frames_over_the_budget_are_refused_before_decoding():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(BudgetError, match=r"im_1.jpg: claims 30000x30000 pixels \(900.0 Mpx\), above the limit"):
        decode_image_bytes(jpeg_bomb(), "im_1.jpg")
    with pytest.raises(BudgetError, match="30000x30000"):
        decode_image_bytes(png_bomb())
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 200, grown_mb  # decoded, either would be 2.7 GB (5 GB with OpenCV's copy)
    small = _jpeg(24, 40)
    assert decode_image_bytes(small).shape == (24, 40, 3)
    with pytest.raises(BudgetError, match="40x24 pixels"):
        decode_image_bytes(small, max_pixels=500)  # a keyword overrides the budget for one call
    with frame_budget(max_frame_pixels=500):  # the budget readers get without an argument
        with pytest.raises(BudgetError):
            decode_image_bytes(small)
        with frame_budget(max_frame_pixels=2000):
            assert decode_image_bytes(small).shape == (24, 40, 3)
        assert current_budget().max_frame_pixels == 500
    assert current_budget().max_frame_pixels == 4096 * 4096
    seen = []  # another thread (a Dask worker's) starts from the defaults, not from this thread's budget
    with frame_budget(max_frame_pixels=500):
        t = threading.Thread(target=lambda: seen.append(current_budget().max_frame_pixels))
        t.start()
        t.join()
    assert seen == [4096 * 4096]


def test_pixels_option_and_chunk_sizes():
    assert parse_pixels("4096x4096") == parse_pixels(16777216) == 4096 * 4096
    with pytest.raises(sofdata.errors.ConfigError):
        parse_pixels("big")
    assert chunk_frames(64, 64) == 64 and chunk_frames(4096, 4096) == CHUNK_BYTES // (4096 * 4096 * 3)
    assert chunk_frames(20000, 20000) == 1


def test_item_errors_say_each_thing_once():
    traj = "/data/raw/traj_group9/traj0"
    line = item_line(traj, f"{traj}/images0/im_1.jpg (frame 1): im_1.jpg: damaged image data, 1919 bytes")
    assert line == f"{traj}/images0/im_1.jpg (frame 1): damaged image data, 1919 bytes"
    assert item_line("episode e1", "episode e1: episode e1: frames: chunk 3 missing") == \
        "episode e1: frames: chunk 3 missing"
    assert item_line("/d/ds [episode_000001]", "/d/ds/videos/e.mp4: video stream 0: claims 9x9") == \
        "/d/ds [episode_000001]: videos/e.mp4: video stream 0: claims 9x9"
    assert item_line("f.hdf5 [demo_0]", "KeyError: 'obs'") == "f.hdf5 [demo_0]: KeyError: 'obs'"
    assert item_line("a.bag", "line one\n  line two") == "a.bag: line one line two"


def test_ingest_lines_have_no_empty_key_and_no_repeat(tmp_path, cli):
    from sources.test_bridge import write_traj

    raw = tmp_path / "raw"
    for g in range(2):
        write_traj(raw / f"traj_group{g}" / "traj0", t=2)
    bad = raw / "traj_group0" / "traj0" / "images0" / "im_1.jpg"
    bad.write_bytes(bad.read_bytes()[:200])
    r = cli("ingest", "bridge", raw, "--store", tmp_path / "s.zarr", ok=False)
    errors = [ln for ln in r.output.splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1 and "[]" not in errors[0] and errors[0].count("im_1.jpg") == 1, r.output
    assert f"ERROR: {bad} (frame 1): truncated JPEG" in errors[0]
    assert len(sofdata.open_store(tmp_path / "s.zarr").episodes()) == 1


def test_max_frame_pixels_option(tmp_path, cli):
    from fixtures import gradient_frames, write_video

    for i in range(2):
        write_video(tmp_path / f"v{i}.mkv", gradient_frames(4, 16, 24, seed=i))
    assert "--max-frame-pixels" in cli("ingest", "video", "--help").output
    r = cli("ingest", "video", tmp_path / "v0.mkv", tmp_path / "v1.mkv", "--store", tmp_path / "s.zarr",
            "--max-frame-pixels", "16x16", ok=False)
    errors = [ln for ln in r.output.splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 2 and all("claims 24x16 pixels" in e for e in errors), r.output
    cli("ingest", "video", tmp_path / "v0.mkv", tmp_path / "v1.mkv", "--store", tmp_path / "s.zarr",
        "--max-frame-pixels", "384")
    assert [e.num_frames for e in sofdata.open_store(tmp_path / "s.zarr").episodes()] == [4, 4]


def test_zarr_array_claiming_a_huge_shape_fails_its_episode(tmp_path, cli):
    from fixtures import write_libero

    write_libero(tmp_path / "a_demo.hdf5", {0: 6, 1: 6}, h=16, w=16)
    store = tmp_path / "s.zarr"
    cli("ingest", "libero", tmp_path / "a_demo.hdf5", "--store", store, "--frame-codec", "raw")
    bad, good = sofdata.open_store(store).episode_ids()
    write_zarr_bomb_episode(store, bad)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    r = cli("flow", "--store", store, "--estimator", "farneback", ok=False)
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024 < 500
    errors = [ln for ln in r.output.splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1 and bad in errors[0] and "claims shape (6, 30000, 30000, 3)" in errors[0], r.output
    st = sofdata.open_store(store)
    assert st.episode(good).flow().shape[0] == 5


def test_inspect_says_what_it_did_not_check(tmp_path, cli):
    import jsonschema
    from fixtures import write_libero

    from sofdata.store.schemas import load_schema

    write_libero(tmp_path / "a_demo.hdf5", {0: 3}, h=16, w=16)
    cli("ingest", "libero", tmp_path / "a_demo.hdf5", "--store", tmp_path / "s.zarr")
    out = cli("inspect", tmp_path / "s.zarr").output
    assert "data not verified" in out and "sofdata verify" in out
    doc = json.loads(cli("inspect", tmp_path / "s.zarr", "--json").output)
    jsonschema.validate(doc, load_schema("inspect"))
    assert doc["data_verified"] is False and "sofdata verify" in doc["verify_hint"]


@pytest.mark.slow
def test_a_budget_hit_on_a_dask_worker_fails_the_item_not_the_worker(tmp_path, cli):
    args, bad, good = build_case("bridge-jpeg", tmp_path / "in")
    r = cli(*args, "--store", tmp_path / "s.zarr", "--workers", "1", ok=False)
    errors = [ln for ln in r.output.splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1 and bad in errors[0] and "claims 30000x30000" in errors[0], r.output
    assert "failed on the cluster" not in r.output  # the task returned its item's error: the worker lived
    assert len(sofdata.open_store(tmp_path / "s.zarr").episodes()) == good


@pytest.mark.slow
def test_bomb_table_peak_rss_in_a_fresh_process(tmp_path):
    """Every bomb in its own interpreter: one line, the good items land, peak RSS < 1 GB above the baseline.
    Prints the table (run with -s)."""
    rows = []
    for name in (*CASES, *LENGTH_CASES):
        build = build_length_case if name in LENGTH_CASES else build_case
        args, bad, good = build(name, tmp_path / name)
        store = tmp_path / name / "s.zarr"
        r = peak_rss([*args, "--store", store])
        errors = [ln for ln in r["output"].splitlines() if ln.startswith("ERROR")]
        landed = len(sofdata.open_store(store).episodes()) if store.exists() else 0
        if len(errors) == 1 and bad in errors[0] and r["exit_code"] == 1:
            outcome = "one line"
        elif not errors and r["exit_code"] == 0 and name in LENGTH_CASES:  # the reader never trusts that field
            outcome, good = "accepted (claim not used)", good + 1
        else:
            outcome = "FAIL"
        rows.append((name, args[1], outcome, r["rise_mb"], landed, good, errors[0] if errors else r["output"][-300:],
                     r.get("peak_kb", 0) / 1024, r.get("base_kb", 0) / 1024))
    print("\n| input | reader | outcome | peak RSS above baseline (peak / baseline after imports) | good items landed |")
    for name, reader, outcome, rise, landed, good, _line, peak, base in rows:
        print(f"| {name} | {reader} | {outcome} | {rise:.0f} MB ({peak:.0f} / {base:.0f} MB) | {landed}/{good} |")
    for name, _reader, outcome, rise, landed, good, line, _peak, _base in rows:
        assert outcome != "FAIL" and rise < 1024 and landed == good, (name, rise, landed, line)


def test_a_damaged_episode_is_named_once(tmp_path, cli):
    from fixtures import write_libero

    write_libero(tmp_path / "a_demo.hdf5", {0: 4, 1: 4}, h=16, w=16)
    store = tmp_path / "s.zarr"
    cli("ingest", "libero", tmp_path / "a_demo.hdf5", "--store", store)
    bad = sofdata.open_store(store).episode_ids()[0]
    meta = next(p for p in (store / "episodes").rglob("zarr.json") if p.parent.name == bad)
    meta.write_text("{not json")
    r = cli("flow", "--store", store, "--estimator", "farneback", ok=False)
    errors = [ln for ln in r.output.splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1 and f"episode {bad}: episode" not in errors[0] and "corrupt metadata" in errors[0], r.output


def test_a_video_claiming_more_frames_than_bytes_is_refused(tmp_path, cli):
    from fixtures import gradient_frames, write_video

    write_video(tmp_path / "ok.mp4", gradient_frames(6, 32, 32), codec="libx264")
    data = bytearray((tmp_path / "ok.mp4").read_bytes())
    k = data.find(b"stts")  # time-to-sample box: version/flags, entry count, then (sample count, delta)
    data[k + 12 : k + 16] = struct.pack(">I", 10**9)
    (tmp_path / "bad.mp4").write_bytes(bytes(data))
    r = cli("ingest", "video", tmp_path / "ok.mp4", tmp_path / "bad.mp4", "--store", tmp_path / "s.zarr", ok=False)
    errors = [ln for ln in r.output.splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1 and "bad.mp4" in errors[0] and "claims 1000000000 frames in a file of" in errors[0], \
        r.output
    assert [e.num_frames for e in sofdata.open_store(tmp_path / "s.zarr").episodes()] == [6]
