"""Flow2Action ``inputs: recon`` on a store whose plans would not fit the loader's cache: made per batch."""

import json

import numpy as np

from sofdata.policy.recon_plans import attach_recon_on_the_fly, plan_bytes, reconstruct_segments
from sofdata.policy.streaming import stream_actions
from sofdata.skills.sampler import ChunkCache
from sofdata.skills.train import load_tokenizer
from sofdata.store import open_store
from tests.policy.test_offline_eval import tokenized_square_store


def _train(cli, store, runs, name):
    cli("train-flow2action", "--store", store, "--out", runs / name, "--tokenizer", runs / "tok", "--preset", "tiny",
        "--steps", "3", "--inputs", "recon", "--device", "cpu")
    return json.loads((runs / name / "report.json").read_text())


def test_recon_plans_are_precomputed_when_they_fit_and_made_per_batch_when_not(tmp_path, cli, monkeypatch):
    store, runs = tokenized_square_store(tmp_path, cli)
    monkeypatch.setenv("SOFDATA_LOADER", "stream")
    monkeypatch.setenv("SOFDATA_CACHE_MB", "512")
    assert _train(cli, store, runs, "fits")["plans"] == "precomputed"
    monkeypatch.setenv("SOFDATA_CACHE_MB", "0.05")  # the 4 x 23 plans take 0.7 MB
    assert _train(cli, store, runs, "streams")["plans"] == "per_batch"

    model, ckpt = load_tokenizer(runs / "tok", "cpu")
    cfg = model.cfg
    assert plan_bytes(ckpt["config"], 92) == 92 * cfg.horizon * cfg.resolution**2 * 4 > 0.05 * 2**20
    st = open_store(store)
    eps = [e for e in st.episodes() if e.has_actions]
    flow = ckpt["data"]["flow"]
    data = stream_actions(eps, flow, cfg.resolution, 16, [], cache=ChunkCache(1 << 16))
    attach_recon_on_the_fly(runs / "tok", data, eps)
    assert data.plans is None
    rows = np.array([0, 5, len(data.samples) - 1, 7, 30])
    made = data.planner.plans(data, rows)
    for j, (e, s) in enumerate(data.samples[rows]):
        ep = eps[e]
        index = ep.flow_index(flow)
        want = reconstruct_segments(model, np.asarray(data.flows[e]), ep.frames()[index[s : s + 1, 0]], np.array([s]))[0]
        np.testing.assert_allclose(made[j], want.astype(np.float32), rtol=1e-2, atol=2e-3)  # float16 plans


def test_policy_plans_are_made_per_batch_too_and_equal_the_precomputed_ones(tmp_path, cli, monkeypatch):
    """inputs=policy (the ablation) on a store whose plans would not fit the cache: the policy's greedy tokens
    for each batch's first frames, decoded, as the precomputed plans are."""
    from sofdata.policy.recon_plans import attach_policy_plans, policy_segments
    from sofdata.policy.train import load_policy

    store, runs = tokenized_square_store(tmp_path, cli)
    cli("train-policy", "--store", store, "--out", runs / "pol", "--preset", "tiny", "--steps", "2")
    monkeypatch.setenv("SOFDATA_LOADER", "stream")
    for budget, mode in (("512", "precomputed"), ("0.05", "per_batch")):
        monkeypatch.setenv("SOFDATA_CACHE_MB", budget)
        cli("train-flow2action", "--store", store, "--out", runs / mode, "--tokenizer", runs / "tok", "--preset",
            "tiny", "--steps", "3", "--inputs", "policy", "--policy-run", runs / "pol", "--device", "cpu")
        assert json.loads((runs / mode / "report.json").read_text())["plans"] == mode

    tok, ckpt = load_tokenizer(runs / "tok", "cpu")
    pol, _ = load_policy(runs / "pol", "cpu")
    st = open_store(store)
    eps = [e for e in st.episodes() if e.has_actions]
    flow = ckpt["data"]["flow"]
    data = stream_actions(eps, flow, tok.cfg.resolution, 16, [], cache=ChunkCache(1 << 16))
    attach_policy_plans(runs / "tok", runs / "pol", data, eps, per_batch=True)
    assert data.plans is None
    rows = np.array([3, 0, len(data.samples) - 1, 11])
    made = data.planner.plans(data, rows)
    for j, (e, s) in enumerate(data.samples[rows]):
        first = eps[e].frames()[eps[e].flow_index(flow)[s : s + 1, 0]]
        want = policy_segments(tok, pol, first, eps[e].task or eps[e].language)[0]
        np.testing.assert_allclose(made[j], want.astype(np.float32), rtol=1e-2, atol=2e-3)  # float16 plans
