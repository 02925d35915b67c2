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


def test_only_the_plan_steps_flow2action_reads_are_made(tmp_path, cli, monkeypatch):
    """plan_steps K: the training plans (recon or policy, precomputed or per batch) are their first K steps only,
    equal to the whole plans' first K, and the cache budget counts K steps (a quarter of the memory for 8 of 32)."""
    from sofdata.policy.recon_plans import PolicyPlansOnTheFly, ReconOnTheFly, policy_segments
    from sofdata.policy.train import load_policy

    store, runs = tokenized_square_store(tmp_path, cli)
    cli("train-policy", "--store", store, "--out", runs / "pol", "--preset", "tiny", "--steps", "2")
    tok, ckpt = load_tokenizer(runs / "tok", "cpu")
    pol, _ = load_policy(runs / "pol", "cpu")
    cfg, k = tok.cfg, 3
    assert cfg.horizon > k
    st = open_store(store)
    eps = [e for e in st.episodes() if e.has_actions]
    flow = ckpt["data"]["flow"]
    data = stream_actions(eps, flow, cfg.resolution, 16, [], cache=ChunkCache(1 << 16))
    ep, seg = eps[0], np.asarray(data.flows[0])
    starts = np.arange(5)
    firsts = ep.frames()[ep.flow_index(flow)[starts, 0]]
    whole = reconstruct_segments(tok, seg, firsts, starts).astype(np.float32)
    head = reconstruct_segments(tok, seg, firsts, starts, steps=k)
    assert head.shape == (5, k, cfg.resolution, cfg.resolution, 2)
    np.testing.assert_allclose(head.astype(np.float32), whole[:, :k], rtol=1e-2, atol=2e-3)
    whole = policy_segments(tok, pol, firsts, ep.task or ep.language).astype(np.float32)
    head = policy_segments(tok, pol, firsts, ep.task or ep.language, steps=k)
    assert head.shape == (5, k, cfg.resolution, cfg.resolution, 2)
    np.testing.assert_allclose(head.astype(np.float32), whole[:, :k], rtol=1e-2, atol=2e-3)

    rows = np.array([0, 4, 9])
    for planner in (ReconOnTheFly(tok, data, eps, steps=k), PolicyPlansOnTheFly(tok, pol, data, eps, steps=k)):
        assert planner.plans(data, rows).shape == (3, k, cfg.resolution, cfg.resolution, 2)

    n = len(data.samples)  # every labeled segment: train + val
    full, part = plan_bytes(ckpt["config"], n), plan_bytes(ckpt["config"], n, k)
    assert part * cfg.horizon == full * k
    monkeypatch.setenv("SOFDATA_LOADER", "stream")
    monkeypatch.setenv("SOFDATA_CACHE_MB", str((full + part) / 2 / 2**20))  # holds K steps, not the whole plans
    for inputs in ("recon", "policy"):
        for steps, mode in ((k, "precomputed"), (0, "per_batch")):
            out = runs / f"{inputs}-{steps}"
            cli("train-flow2action", "--store", store, "--out", out, "--tokenizer", runs / "tok", "--preset", "tiny",
                "--steps", "2", "--inputs", inputs, "--policy-run", runs / "pol", "--plan-steps", steps,
                "--device", "cpu")
            report = json.loads((out / "report.json").read_text())
            assert report["plans"] == mode and report["steps"] == 2
