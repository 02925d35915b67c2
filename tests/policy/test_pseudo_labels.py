"""Flow2Action's pseudo-labels: an inverse-dynamics labeler gives the action-free episodes actions."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

import sofdata
from sofdata.policy.pseudo_labels import label_episode, label_episodes
from sofdata.policy.train import load_flow2action

W = np.array([[0.5, 0.0, 0.2, 0.0], [0.0, -0.5, 0.0, 0.3]], np.float32)  # action = tanh(mean flow @ W)


class _StartLabeler(nn.Module):
    """Predicts, for the plan starting at frame t, action k = (t + k, t, 0, 0): known overlaps."""

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps, self.image_size = steps, 4
        self.cfg = SimpleNamespace(action_dim=4, resolution=2)
        self.anchor = nn.Parameter(torch.zeros(1))

    def task_ids(self, names, device="cpu"):
        return None  # reads no task, as a pseudo-labeler

    def forward(self, flow, frame, task_ids=None):
        assert task_ids is None
        t = flow[:, 0, 0, 0, 0]  # the test's flow carries its start frame in pixel (0, 0)
        k = torch.arange(self.steps, dtype=torch.float32)
        out = torch.zeros(len(t), self.steps, 4)
        out[..., 0] = t[:, None] + k
        out[..., 1] = t[:, None]
        return out


def test_label_episode_averages_the_predictions_that_cover_each_frame():
    t_flow, k, frames = 10, 4, 12  # flow starts at frames 0..9 (gap 2), 11 actions
    flow = np.zeros((t_flow, 2, 2, 2), np.float32)
    flow[:, 0, 0, 0] = np.arange(t_flow)
    index = np.stack([np.arange(t_flow), np.arange(t_flow) + 2], 1)
    acts = label_episode(_StartLabeler(k), flow, index, np.zeros((frames, 4, 4, 3), np.uint8), frames, batch=3)
    assert acts.shape == (frames - 1, 4)
    # a plan's step k counts where its flow exists (start t + k < 10, not the padding past the end); every
    # prediction covering frame f says action 0 = f: the mean is f. Frame 10, past the flow, copies frame 9.
    np.testing.assert_allclose(acts[:, 0], [*range(t_flow), t_flow - 1])
    # action 1 is the start t of each covering plan (t in f-3..f)
    for f in range(t_flow):
        assert acts[f, 1] == pytest.approx(np.mean(range(max(0, f - k + 1), f + 1))), f
    np.testing.assert_array_equal(acts[t_flow], acts[t_flow - 1])
    assert not np.isnan(acts).any()


def _store_with_unlabeled(root, labeled=10, unlabeled=6, t=30, r=8):
    """Episodes whose action is a fixed linear map of that step's flow; the last ``unlabeled`` have no actions
    (their true actions are returned)."""
    rng = np.random.default_rng(0)
    store = sofdata.create_store(root)
    store.register_product("flow", "syn", {"estimator": {"name": "synthetic"}, "config_hash": "x"})
    truth = {}
    for e in range(labeled + unlabeled):
        vel = np.cumsum(rng.normal(0, 0.3, (t - 1, 2)), 0).clip(-1.5, 1.5).astype(np.float32)
        flow = np.broadcast_to(vel[:, None, None, :], (t - 1, r, r, 2)).copy()
        actions = np.tanh(vel @ W)
        with store.episode_writer(f"ep{e:02d}", {"task": "syn", "language": "syn"}) as wr:
            wr.append_frames(rng.integers(0, 255, (t, r, r, 3), dtype=np.uint8), np.arange(t) / 10)
            if e < labeled:
                wr.set_actions(actions)
            else:
                truth[f"ep{e:02d}"] = actions
            wr.commit()
        with store.product_writer(f"ep{e:02d}", "flow", "syn") as pw:
            pw.append("flow", flow.astype(np.float16))
            pw.write("index", np.stack([np.arange(t - 1), np.arange(1, t)], 1).astype(np.int32))
            pw.commit({"kind": "flow"})
    return store, truth


def _args(root, steps):
    return ("train-flow2action", "--store", root / "s.zarr", "--preset", "tiny", "--steps", str(steps),
            "--plan-steps", "4", "--no-use-frame")


def test_pseudo_label_trains_on_the_action_free_episodes(tmp_path, cli):
    store, truth = _store_with_unlabeled(tmp_path / "s.zarr")
    args = _args(tmp_path, 300)
    out = cli(*args, "--out", tmp_path / "pl", "--pseudo-label").output
    assert "6 pseudo-labeled" in out
    rep = json.loads((tmp_path / "pl" / "report.json").read_text())
    # the 6 action-free episodes (29 flow starts each) join the 8 labeled training episodes
    assert rep["pseudo_labeled_episodes"] == 6 and rep["labeled_episodes"] == 10
    assert rep["train_samples"] == (8 + 6) * 29
    cfg = json.loads((tmp_path / "pl" / "config.json").read_text())
    lab = json.loads((tmp_path / "pl" / "labeler" / "config.json").read_text())
    assert cfg["config"]["pseudo_label"] is True and lab["config"]["inputs"] == "flow"
    assert lab["config"]["pseudo_label"] is False
    # validation is on held-out labeled episodes only, the same for the labeler
    assert lab["data"]["val_episodes"] == cfg["data"]["val_episodes"]
    assert not set(cfg["data"]["val_episodes"]) & set(truth)
    assert sorted(cfg["data"]["pseudo_labeled_episodes"]) == sorted(truth)  # the lineage names them
    assert rep["labeler_val_mse"] == pytest.approx(json.loads((tmp_path / "pl" / "labeler" / "report.json")
                                                              .read_text())["val_mse"])
    # the labeler's actions for the action-free episodes are close to their true ones
    labeler, _ = load_flow2action(tmp_path / "pl" / "labeler")
    eps = [sofdata.open_store(tmp_path / "s.zarr").episode(i) for i in truth]
    labels = label_episodes(labeler, eps, "syn")
    err = np.mean([np.mean((labels[i] - truth[i]) ** 2) for i in truth])
    zero = np.mean([np.mean(truth[i] ** 2) for i in truth])
    assert err < 0.2 * zero, (err, zero)
    # BC with the same labeler: the action-free episodes' 29 actions each join its 8 labeled training episodes
    out = cli("train-bc", "--store", tmp_path / "s.zarr", "--out", tmp_path / "bc", "--preset", "tiny", "--steps",
              "3", "--pseudo-labeler", tmp_path / "pl" / "labeler").output
    assert "with 6 pseudo-labeled episodes" in out
    bc = json.loads((tmp_path / "bc" / "report.json").read_text())
    assert bc["pseudo_labeled_episodes"] == 6 and bc["train_samples"] == (8 + 6) * 29
    assert json.loads((tmp_path / "bc" / "config.json").read_text())["data"]["val_episodes"] == cfg["data"]["val_episodes"]
    # a finished labeler is reused by a resumed run (same weights, not retrained)
    before = (tmp_path / "pl" / "labeler" / "checkpoint.pt").stat().st_mtime_ns
    cli(*args, "--out", tmp_path / "pl", "--pseudo-label", "--resume")
    assert (tmp_path / "pl" / "labeler" / "checkpoint.pt").stat().st_mtime_ns == before
    # one left by a run of other settings is not: a one-line error, nothing trained
    (tmp_path / "pl" / "checkpoint.pt").unlink()
    r = cli(*_args(tmp_path, 299), "--out", tmp_path / "pl", "--pseudo-label", ok=False)
    assert r.exit_code == 1 and "a pseudo-labeler trained with other steps; delete it to retrain" in r.output
    r = cli(*args, "--out", tmp_path / "pl", "--pseudo-label", "--seed", "1", ok=False)
    assert "trained with other split (seed)" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "pl" / "checkpoint.pt").exists()


def test_pseudo_label_with_the_in_memory_loader(tmp_path, cli, monkeypatch):
    monkeypatch.setenv("SOFDATA_LOADER", "memory")
    _store_with_unlabeled(tmp_path / "s.zarr", unlabeled=3)
    cli(*_args(tmp_path, 4), "--out", tmp_path / "pl", "--pseudo-label")
    rep = json.loads((tmp_path / "pl" / "report.json").read_text())
    assert rep["pseudo_labeled_episodes"] == 3 and rep["train_samples"] == (8 + 3) * 29
    plain = cli(*_args(tmp_path, 4), "--out", tmp_path / "plain").output
    assert "pseudo-labeled" not in plain
    assert "pseudo_labeled_episodes" not in json.loads((tmp_path / "plain" / "report.json").read_text())


@pytest.mark.parametrize("inputs,plans", [("policy", "precomputed"), ("recon", "precomputed"),
                                          ("policy", "per_batch")])
def test_pseudo_labeled_episodes_get_plans_like_the_labeled_ones(tmp_path, cli, monkeypatch, inputs, plans):
    """With plans from the tokenizer (recon) or the skill policy, the action-free episodes get theirs too
    (precomputed, or made per batch when the cache could not hold them), and the chain runs closed loop."""
    if plans == "per_batch":
        monkeypatch.setenv("SOFDATA_CACHE_MB", "0.01")
    from sofdata.eval.bench import Observation
    from sofdata.eval.closed_loop import SOFPolicy
    from tests.policy.test_offline_eval import tokenized_square_store

    store, runs = tokenized_square_store(tmp_path, cli, episodes=5, unlabeled=2)
    cli("train-policy", "--store", store, "--out", runs / "pol", "--preset", "tiny", "--steps", "2")
    cli("train-flow2action", "--store", store, "--out", runs / "f2a", "--tokenizer", runs / "tok", "--preset",
        "tiny", "--steps", "3", "--plan-steps", "3", "--inputs", inputs, "--policy-run", runs / "pol",
        "--pseudo-label")
    rep = json.loads((runs / "f2a" / "report.json").read_text())
    index_len = len(sofdata.open_store(store).episode("ep4").flow_index(
        json.loads((runs / "f2a" / "config.json").read_text())["data"]["flow"]))
    assert rep["pseudo_labeled_episodes"] == 2 and rep["labeled_episodes"] == 3 and rep["plans"] == plans
    assert rep["train_samples"] == (2 + 2) * index_len  # 2 labeled training episodes (one held out) + 2
    assert json.loads((runs / "f2a" / "labeler" / "config.json").read_text())["config"]["inputs"] == "flow"
    pol = SOFPolicy.from_runs(runs / "tok", runs / "pol", runs / "f2a", execute_steps=8)
    frame = sofdata.open_store(store).episode("ep0").frames()[0]
    obs = Observation(image=frame, state=np.zeros(39, np.float32), task="slide", language="slide the square", step=0)
    assert pol(obs).shape == (3, 4)
    if plans == "precomputed":  # BC takes only a labeler trained on flow, with a one-line error
        r = cli("train-bc", "--store", store, "--out", runs / "bc", "--preset", "tiny", "--steps", "2",
                "--pseudo-labeler", runs / "f2a", ok=False)
        assert r.exit_code == 1 and f"a Flow2Action trained on the store's flow (inputs flow), not '{inputs}'" in r.output
        assert "Traceback" not in r.output
