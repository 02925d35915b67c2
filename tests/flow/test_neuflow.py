"""NeuFlow v2 against the official implementation's outputs (shared/reference/neuflow)."""

import numpy as np
import pytest
import torch
from conftest import SHARED

from sofdata.errors import ConfigError
from sofdata.flow import load_estimator
from sofdata.flow.neuflow.checkpoint import load_model, load_state_dict
from sofdata.flow.neuflow.model import NeuFlowV2

REF = SHARED / "reference" / "neuflow"
pytestmark = pytest.mark.skipif(
    not (REF / "neuflow_v2_vectors.npz").exists(),
    reason=f"NeuFlow reference vectors not found at {REF} (they ship beside the checkout in ../shared)",
)
CASES = ["128", "96x160", "batch2"]


def _run(model, frames):
    a = torch.from_numpy(frames[:, 0]).permute(0, 3, 1, 2).float()
    b = torch.from_numpy(frames[:, 1]).permute(0, 3, 1, 2).float()
    with torch.no_grad():
        return model(a, b).numpy()


@pytest.fixture(scope="module")
def vectors():
    return np.load(REF / "neuflow_v2_vectors.npz")


@pytest.fixture(scope="module")
def model():
    return load_model(REF / "neuflow_v2_random_fp16.pth")


@pytest.mark.parametrize("case", CASES)
def test_matches_official_outputs(model, vectors, case):
    err = np.abs(_run(model, vectors[f"frames_{case}"]) - vectors[f"flow_{case}"]).max()
    assert err <= 1e-3, f"max |flow - reference| = {err}"


def test_matches_official_stress_outputs(vectors):
    sd = load_state_dict(REF / "neuflow_v2_random_fp16.pth")
    overlay = torch.load(REF / "neuflow_v2_stress_overlay_fp16.pth", weights_only=True)["model"]
    assert len(overlay) == 46
    sd.update({k: v.float() for k, v in overlay.items()})
    model = NeuFlowV2().eval()
    model.load_state_dict(sd, strict=True)
    stress = np.load(REF / "neuflow_v2_vectors_stress.npz")
    for case in CASES:
        err = np.abs(_run(model, vectors[f"frames_{case}"]) - stress[f"flow_{case}"]).max()
        assert err <= 1e-3, f"{case}: max |flow - reference| = {err}"


def test_state_dict_keys_and_shapes_equal_official():
    official = torch.load(REF / "neuflow_v2_random_fp16.pth", weights_only=True)["model"]
    ours = NeuFlowV2().state_dict()
    assert list(ours) == list(official)
    assert {k: tuple(v.shape) for k, v in ours.items()} == {k: tuple(v.shape) for k, v in official.items()}
    assert sum(p.numel() for p in NeuFlowV2().parameters()) == 9_029_536


def test_ptlflow_format_and_estimator_api(tmp_path, vectors):
    sd = torch.load(REF / "neuflow_v2_random_fp16.pth", weights_only=True)["model"]
    torch.save({"state_dict": sd, "hyper_parameters": {}}, tmp_path / "ptl.ckpt")
    est = load_estimator("neuflow", weights=tmp_path / "ptl.ckpt", device="cpu")
    frames = vectors["frames_128"]
    flow = est(frames[:, 0], frames[:, 1])
    assert flow.shape == (1, 128, 128, 2) and flow.dtype == np.float32
    ref = vectors["flow_128"].transpose(0, 2, 3, 1)
    assert np.abs(flow - ref).max() <= 1e-3
    assert est.record()["weights_sha256"] and est.record()["name"] == "neuflow"


def test_non_multiple_of_16_is_padded_and_cropped(vectors):
    est = load_estimator("neuflow", weights=REF / "neuflow_v2_random_fp16.pth", device="cpu")
    frames = vectors["frames_96x160"][:, :, :90, :150]
    flow = est(frames[:, 0], frames[:, 1])
    assert flow.shape == (1, 90, 150, 2) and np.isfinite(flow).all()
    with pytest.raises(ValueError, match="multiples of 16"):
        NeuFlowV2()(torch.zeros(1, 3, 90, 150), torch.zeros(1, 3, 90, 150))


def test_missing_or_bad_weights_explain_what_to_do(tmp_path):
    with pytest.raises(ConfigError, match="neuflow_mixed.pth"):
        load_estimator("neuflow", weights=tmp_path / "nope.pth", device="cpu")
    (tmp_path / "junk.pth").write_bytes(b"junk")
    with pytest.raises(ConfigError, match="not a loadable PyTorch checkpoint"):
        load_estimator("neuflow", weights=tmp_path / "junk.pth", device="cpu")
    torch.save({"model": {"x": torch.zeros(1)}}, tmp_path / "other.pth")
    with pytest.raises(ConfigError, match="not a NeuFlow v2 checkpoint"):
        load_estimator("neuflow", weights=tmp_path / "other.pth", device="cpu")


def test_batch_probe_on_cpu_is_the_default():
    est = load_estimator("neuflow", weights=REF / "neuflow_v2_random_fp16.pth", device="cpu")
    assert est.probe_batch(64, 64) == est.default_batch
