import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from fixtures import write_libero

import sofdata
from sofdata.flow import load_estimator
from sofdata.flow.viz import flow_to_color


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=(h + 40, w + 40, 3)).astype(np.float32)
    img = sum(cv2.GaussianBlur(noise, (0, 0), s) * wgt for s, wgt in ((1, 0.4), (3, 0.4), (6, 0.2)))
    img = 128 + 40 * img / img.std()
    return np.clip(img, 0, 255).astype(np.uint8)


def _affine_pair(h=128, w=128, dx=2.5, dy=-1.5):
    canvas = _texture(h, w)
    a = canvas[20 : 20 + h, 20 : 20 + w]
    m = np.float32([[1, 0, dx], [0, 1, dy]])  # a point p of image a appears at p + (dx, dy) in b
    b = cv2.warpAffine(canvas, m, canvas.shape[1::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return a[None], b[20 : 20 + h, 20 : 20 + w][None]


@pytest.mark.parametrize("preset", ["ultrafast", "medium"])
def test_dis_known_translation_epe(preset):
    a, b = _affine_pair()
    flow = load_estimator("dis", preset=preset)(a, b)
    assert flow.shape == (1, 128, 128, 2) and flow.dtype == np.float32
    inner = flow[0, 16:-16, 16:-16]
    epe = np.linalg.norm(inner - np.array([2.5, -1.5]), axis=-1).mean()
    assert epe < (0.5 if preset == "ultrafast" else 0.25), epe


def test_farneback_known_translation_epe():
    a, b = _affine_pair()
    flow = load_estimator("farneback")(a, b)
    epe = np.linalg.norm(flow[0, 16:-16, 16:-16] - np.array([2.5, -1.5]), axis=-1).mean()
    assert epe < 0.5, epe


def test_threaded_equals_single_thread():
    a, b = _affine_pair(64, 64)
    a, b = np.repeat(a, 6, 0), np.repeat(b, 6, 0)
    one = load_estimator("dis", threads=1)(a, b)
    two = load_estimator("dis", threads=2)(a, b)
    np.testing.assert_array_equal(one, two)


def test_colour_wheel_depends_on_direction():
    right = flow_to_color(np.tile([3.0, 0.0], (8, 8, 1)), 3)
    down = flow_to_color(np.tile([0.0, 3.0], (8, 8, 1)), 3)
    still = flow_to_color(np.zeros((8, 8, 2)), 3)
    assert np.abs(right.astype(int) - down).sum() > 1000
    assert (still == 255).all()


def _store(tmp_path, demos=None, h=32, w=40):
    f = tmp_path / "d_demo.hdf5"
    write_libero(f, demos or {0: 9, 1: 6}, h=h, w=w)
    from sofdata.ingest.stage import ingest

    ingest("libero", [f], tmp_path / "s.zarr")
    return tmp_path / "s.zarr"


def test_flow_cli_stores_versions_incrementally(tmp_path, cli):
    store = _store(tmp_path)
    r = cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    assert "2 episode(s) computed (13 pairs" in r.output
    st = sofdata.open_store(store)
    ep = st.episodes()[0]
    flow = ep.flow()
    assert flow.dtype == np.float32 and flow.shape == (ep.num_frames - 1, 32, 40, 2)
    direct = load_estimator("dis", preset="fast")(ep.frames()[:-1], ep.frames()[1:])
    np.testing.assert_allclose(flow, direct, atol=0.05)  # float16 storage
    lineage = ep.product_lineage("flow", "dis-fast")
    assert lineage["estimator"]["params"] == {"preset": "fast"}
    r = cli("flow", "--store", store, "--estimator", "dis", "--preset", "fast")
    assert "0 episode(s) computed" in r.output and "2 already done" in r.output
    cli("flow", "--store", store, "--estimator", "farneback", "--size", "16x20", "--stride", "2")
    ep = sofdata.open_store(store).episodes()[0]
    assert ep.product_names("flow") == ["dis-fast", "farneback-16x20-s2"]
    assert ep.flow("farneback-16x20-s2").shape == ((ep.num_frames - 1) // 2, 16, 20, 2)
    np.testing.assert_array_equal(ep.flow_index("farneback-16x20-s2")[:2], [[0, 2], [2, 4]])
    r = cli("flow", "--store", store, "--estimator", "dis", "--dry-run", "--preset", "medium")
    assert r.output.count("to compute") == 3  # header + 2 episodes
    png = tmp_path / "v.png"
    cli("viz", "flow", store, "--episode", ep.id, "--out", png, "--flow", "dis-fast")
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] == 256 and img.std() > 5
    cli("viz", "flow", store, "--episode", ep.id, "--out", tmp_path / "v.mp4", "--flow", "dis-fast")
    assert (tmp_path / "v.mp4").stat().st_size > 1000


def test_reingested_episode_makes_flow_stale(tmp_path, cli):
    store = _store(tmp_path)
    cli("flow", "--store", store, "--estimator", "dis")
    f = tmp_path / "d_demo.hdf5"
    write_libero(f, {0: 9, 1: 7})  # demo_1 changes length
    cli("ingest", "libero", f, "--store", store)
    r = cli("flow", "--store", store, "--estimator", "dis")
    assert "2 episode(s) computed" in r.output  # both re-ingested: the file fingerprint changed


def test_kill_flow_midway_then_resume(tmp_path):
    store = _store(tmp_path, {i: 60 for i in range(12)}, h=96, w=96)
    cmd = [sys.executable, "-m", "sofdata", "flow", "--store", str(store), "--estimator", "farneback"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    st = sofdata.open_store(store)
    deadline = time.time() + 120
    while time.time() < deadline and not any(e.product_names("flow") for e in st.episodes()):
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    st = sofdata.open_store(store)
    partial = [e for e in st.episodes() if e.product_names("flow")]
    assert 0 < len(partial) < 12
    for e in partial:
        assert e.flow().shape[0] == e.num_frames - 1  # visible means complete
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    assert f"{12 - len(partial)} episode(s) computed" in done.stderr + done.stdout
    assert all(e.flow().shape[0] == 59 for e in sofdata.open_store(store).episodes())


def test_dis_is_deterministic_across_fresh_instances():
    a, b = _affine_pair(64, 64)
    first = load_estimator("dis", preset="fast", threads=1)(a, b)
    est = load_estimator("dis", preset="fast", threads=1)
    est(b, a)
    np.testing.assert_array_equal(est(a, b), first)  # same result whatever the instance has seen


def test_dis_result_does_not_depend_on_earlier_frame_sizes():
    a, b = _affine_pair(128, 128)
    small_a, small_b = _affine_pair(32, 32)
    fresh = load_estimator("dis", preset="ultrafast", threads=1)(a, b)
    est = load_estimator("dis", preset="ultrafast", threads=1)
    est(small_a, small_b)  # a first call at another size must not change later results
    np.testing.assert_array_equal(est(a, b), fresh)


def test_float16_conversion_matches_numpy_bit_for_bit():
    from sofdata.flow.stage import FLOAT16_MAX, to_float16

    rng = np.random.default_rng(3)
    flow = (rng.standard_normal((5, 24, 40, 2)) * rng.choice([1e-6, 1e-3, 1, 300, 1e5], (5, 24, 40, 2)))
    flow = flow.astype(np.float32)
    flow[0, 0, 0] = [1 + 2**-11, 1 + 3 * 2**-11]  # exact half-way cases: round to nearest even
    flow[0, 0, 1] = [np.inf, -np.inf]
    flow[0, 0, 2] = [-0.0, 6e-8]  # signed zero, subnormal
    expected = np.clip(flow, -FLOAT16_MAX, FLOAT16_MAX).astype(np.float16)
    for src in (flow.copy(), np.asfortranarray(flow), flow.copy().transpose(0, 2, 1, 3).transpose(0, 2, 1, 3)):
        got = to_float16(src)
        assert got.dtype == np.float16 and got.shape == flow.shape
        np.testing.assert_array_equal(got.view(np.uint16), expected.view(np.uint16))
    ro = flow.copy()
    ro.flags.writeable = False
    np.testing.assert_array_equal(to_float16(ro).view(np.uint16), expected.view(np.uint16))


def test_gpu_batch_probe_runs_where_episodes_are_computed(tmp_path):
    """The batch probe runs once, only when episodes are computed here (not for a dry run), and sets the batch."""
    from sofdata.bench.flow_bench import texture_store
    from sofdata.flow.stage import FlowConfig, run_flow

    class Probed:
        name, default_batch = "dis", 32

        def __init__(self):
            self.inner, self.probes, self.batches = load_estimator("dis", threads=1), [], []

        def __call__(self, a, b):
            self.batches.append(len(a))
            return self.inner(a, b)

        def record(self):
            return self.inner.record()

        def probe_batch(self, h, w):
            self.probes.append((h, w))
            return 3

    store = texture_store(tmp_path / "s.zarr", 2, 8, 24, 40)
    est = Probed()
    run_flow(store.root, FlowConfig("dis"), estimator=est, dry_run=True)
    assert est.probes == []
    report = run_flow(store.root, FlowConfig("dis"), estimator=est)
    assert report.pairs == 14 and est.probes == [(24, 40)]
    assert est.batches == [3, 3, 1] * 2


@pytest.mark.parametrize("name, options", [("dis", {"preset": "medium"}), ("farneback", {})])
def test_threaded_cpu_estimators_equal_one_thread_and_restore_opencv_threads(name, options):
    """The pooled estimators run OpenCV single-threaded inside each call (no oversubscription): the flow
    equals the one-thread estimator's bit for bit, and OpenCV's own thread setting is back afterwards."""
    from sofdata.bench.flow_bench import moving_texture
    from sofdata.flow import load_estimator

    frames = moving_texture(6, 48, 64)
    one = load_estimator(name, threads=1, **options)(frames[:-1], frames[1:])
    before = cv2.getNumThreads()
    cv2.setNumThreads(3)
    try:
        pooled = load_estimator(name, threads=2, **options)(frames[:-1], frames[1:])
        assert cv2.getNumThreads() == 3
    finally:
        cv2.setNumThreads(before)
    np.testing.assert_array_equal(pooled, one)


@pytest.mark.parametrize("field,value,message", [("batch", 0, "--batch must be >= 1, got 0"),
                                                 ("gap", 0, "--gap must be >= 1, got 0"),
                                                 ("stride", 0, "--stride must be >= 1, got 0")])
def test_flow_config_rejects_sizes_below_one(field, value, message):
    from sofdata.errors import ConfigError
    from sofdata.flow.stage import FlowConfig

    with pytest.raises(ConfigError, match=message):
        FlowConfig(estimator="dis", **{field: value})
    assert FlowConfig(estimator="dis", **{field: 1}).frame_gap == 1
