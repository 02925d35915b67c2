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
    assert _train(cli, store, runs, "fits")["recon_plans"] == "precomputed"
    monkeypatch.setenv("SOFDATA_CACHE_MB", "0.05")  # the 4 x 23 plans take 0.7 MB
    assert _train(cli, store, runs, "streams")["recon_plans"] == "per_batch"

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
    made = data.recon.plans(data, rows)
    for j, (e, s) in enumerate(data.samples[rows]):
        ep = eps[e]
        index = ep.flow_index(flow)
        want = reconstruct_segments(model, np.asarray(data.flows[e]), ep.frames()[index[s : s + 1, 0]], np.array([s]))[0]
        np.testing.assert_allclose(made[j], want.astype(np.float32), rtol=1e-2, atol=2e-3)  # float16 plans
