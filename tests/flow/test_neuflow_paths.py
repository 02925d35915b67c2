"""NeuFlow's other paths: the asynchronous submit (pinned memory, CUDA streams), the probe, ONNX Runtime on
the CPU, and NeuFlow through the overlapped stage. GPU-only checks skip on machines without CUDA."""

import importlib.util

import numpy as np
import pytest
import torch
from conftest import SHARED

import sofdata
from sofdata.bench.flow_bench import moving_texture
from sofdata.flow import load_estimator
from sofdata.flow.stage import FlowConfig, run_flow
from sofdata.store import create_store

REF = SHARED / "reference" / "neuflow"
WEIGHTS = REF / "neuflow_v2_random_fp16.pth"
pytestmark = pytest.mark.skipif(not (REF / "neuflow_v2_vectors.npz").exists(),
                                reason=f"NeuFlow reference vectors not found at {REF} (../shared)")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (none on this machine)")
needs_ort = pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None,
                               reason="onnxruntime not installed (pip install 'sofdata[onnx]')")


@pytest.fixture(scope="module")
def vectors():
    return np.load(REF / "neuflow_v2_vectors.npz")


def _ref(vectors, case):
    return vectors[f"flow_{case}"].transpose(0, 2, 3, 1)


def test_submit_on_cpu_equals_the_eager_call(vectors):
    est = load_estimator("neuflow", weights=WEIGHTS, device="cpu")
    f = vectors["frames_batch2"]
    assert np.array_equal(est.submit(f[:, 0], f[:, 1])(), est(f[:, 0], f[:, 1]))


def test_neuflow_through_the_overlapped_stage_equals_sequential(tmp_path):
    store = create_store(tmp_path / "s.zarr")
    for i, t in enumerate([4, 7, 2]):
        with store.episode_writer(f"ep{i}", {}) as wr:
            wr.append_frames(moving_texture(t, 32, 48, seed=i), np.arange(t) / 10)
            wr.commit()
    est = load_estimator("neuflow", weights=WEIGHTS, device="cpu")
    cfg = FlowConfig("neuflow", {"weights": str(WEIGHTS), "device": "cpu"}, batch=4)
    seq = run_flow(store.root, cfg, name="seq", estimator=est, overlap=False)
    ovl = run_flow(store.root, cfg, name="ovl", estimator=est)
    assert not seq.errors and not ovl.errors and seq.pairs == ovl.pairs == 10
    for ep in sofdata.open_store(store.root).episodes():
        assert np.array_equal(ep.flow("seq"), ep.flow("ovl"))


@needs_ort
@pytest.mark.parametrize("case", ["128", "batch2"])
def test_onnxruntime_backend_matches_the_reference(vectors, case):
    est = load_estimator("neuflow", weights=WEIGHTS, device="cpu", backend="onnxruntime")
    f = vectors[f"frames_{case}"]
    err = np.abs(est(f[:, 0], f[:, 1]) - _ref(vectors, case)).max()
    assert err <= 1e-3, err
    assert est.record()["params"]["backend"] == "onnxruntime"


@needs_ort
@pytest.mark.slow
def test_onnxruntime_backend_pads_short_batches_and_other_sizes(vectors):
    est = load_estimator("neuflow", weights=WEIGHTS, device="cpu", backend="onnxruntime")
    f = vectors["frames_batch2"]
    est(f[:, 0], f[:, 1])  # a session for batch 2 at 128x128
    one = est(f[:1, 0], f[:1, 1])  # a short batch: padded to 2, cropped
    assert one.shape == (1, 128, 128, 2) and np.abs(one - _ref(vectors, "128")).max() <= 1e-3
    g = vectors["frames_96x160"]
    assert np.abs(est(g[:, 0], g[:, 1]) - _ref(vectors, "96x160")).max() <= 1e-3


def test_onnxruntime_backend_is_cpu_fp32_only():
    with pytest.raises(sofdata.errors.ConfigError, match="CPU in fp32"):
        load_estimator("neuflow", weights=WEIGHTS, device="cpu", backend="onnxruntime", precision="bf16")
    with pytest.raises(sofdata.errors.ConfigError, match="backend"):
        load_estimator("neuflow", weights=WEIGHTS, device="cpu", backend="tensorrt")


@needs_cuda
@pytest.mark.parametrize("case", ["128", "96x160", "batch2"])
def test_gpu_fp32_matches_the_cpu_reference(vectors, case):
    est = load_estimator("neuflow", weights=WEIGHTS, device="cuda")
    f = vectors[f"frames_{case}"]
    assert np.abs(est(f[:, 0], f[:, 1]) - _ref(vectors, case)).max() <= 1e-3
    assert np.abs(est.submit(f[:, 0], f[:, 1])() - _ref(vectors, case)).max() <= 1e-3


@needs_cuda
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
@pytest.mark.parametrize("channels_last", [False, True])
def test_gpu_half_precision_runs_and_reports_its_difference(vectors, precision, channels_last):
    est = load_estimator("neuflow", weights=WEIGHTS, device="cuda", precision=precision, channels_last=channels_last)
    f = vectors["frames_batch2"]
    flow = est.submit(f[:, 0], f[:, 1])()
    assert np.isfinite(flow).all() and flow.shape == (2, 128, 128, 2)
    diff = np.abs(flow - _ref(vectors, "batch2"))
    print(f"neuflow {precision} channels_last={channels_last}: max |flow - fp32 reference| = {diff.max():.4f} px, "
          f"mean {diff.mean():.4f} px")


@needs_cuda
def test_gpu_probe_finds_a_batch_that_runs():
    est = load_estimator("neuflow", weights=WEIGHTS, device="cuda", precision="fp16")
    batch = est.probe_batch(128, 128, limit=32)
    assert 1 <= batch <= 32
    frames = np.zeros((batch, 128, 128, 3), np.uint8)
    handles = [est.submit(frames, frames) for _ in range(2)]  # two in flight, as the stage does
    assert all(h().shape == (batch, 128, 128, 2) for h in handles)


@needs_ort
@pytest.mark.slow
def test_bench_neuflow_cpu_runs(cli):
    import json

    doc = json.loads(cli("bench", "neuflow-cpu", "--weights", WEIGHTS, "--size", "32x32", "--repeats", "1",
                         "--json").output)
    assert doc["max_abs_diff_px"] <= 1e-3 and doc["onnxruntime_speedup"] > 0
