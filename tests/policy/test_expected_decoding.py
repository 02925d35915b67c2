"""``expected`` decoding: the skill policy's token distribution becomes the plan of each token's expected code."""

import json

import numpy as np
import pytest
import torch

import sofdata
from sofdata.errors import ConfigError
from sofdata.policy.flow2action import Flow2Action, f2a_preset
from sofdata.policy.skill_gpt import SkillGPT, policy_preset
from sofdata.skills.model import SkillTokenizer
from sofdata.skills.model import preset as tok_preset


def _models(causal: bool = True):
    torch.manual_seed(0)
    tok = SkillTokenizer(tok_preset("tiny", horizon=16, downsample=2, resolution=8, image_size=16,
                                    causal_decode=causal)).eval()  # 8 tokens, 2 plan steps each
    pol = SkillGPT(policy_preset("tiny", vocab_size=tok.cfg.vocab_size, num_tokens=tok.cfg.num_tokens,
                                 image_size=16), ["a", "b"]).eval()
    return tok, pol


def test_expected_code_is_the_probability_weighted_mean_of_the_fsq_grid_points():
    tok, _ = _models()
    idx = torch.tensor([[3, 999, 0], [17, 17, 512]])
    one_hot = torch.nn.functional.one_hot(idx, tok.cfg.vocab_size).float()
    torch.testing.assert_close(tok.codes_from_probs(one_hot), tok.codes_from_indices(idx))  # a sure token: its code
    mix = 0.25 * one_hot[:1] + 0.75 * one_hot[1:]
    want = 0.25 * tok.codes_from_indices(idx[:1]) + 0.75 * tok.codes_from_indices(idx[1:])
    torch.testing.assert_close(tok.codes_from_probs(mix), want)


def test_expected_from_follows_the_greedy_sequence_and_gives_distributions():
    _, pol = _models()
    ctx = pol.context(torch.rand(3, 3, 16, 16) * 255, torch.tensor([0, 1, 0]))
    probs = pol.expected_from(ctx)
    assert probs.shape == (3, pol.cfg.num_tokens, pol.cfg.vocab_size)
    torch.testing.assert_close(probs.sum(-1), torch.ones(3, pol.cfg.num_tokens))
    greedy = pol.generate_from(ctx, mode="greedy")
    assert torch.equal(probs.argmax(-1), greedy)  # token j's distribution given the arg-max tokens before it
    sos = torch.full_like(greedy[:, :1], pol.sos)
    want = torch.softmax(pol.logits(ctx, torch.cat([sos, greedy[:, :-1]], 1)), -1)
    torch.testing.assert_close(probs, want)
    torch.testing.assert_close(pol.expected_from(ctx, count=2), probs[:, :2])


@pytest.mark.parametrize("causal", [True, False])
def test_expected_sof_policy_acts_on_the_plan_of_the_expected_codes(causal):
    from sofdata.eval.bench import Observation
    from sofdata.eval.closed_loop import SOFPolicy
    from sofdata.skills.tokenize import decode_plan
    from sofdata.store.frames import resize_frames

    tok, pol = _models(causal)
    f2a = Flow2Action(f2a_preset("tiny", horizon=16, resolution=8, plan_steps=5)).eval()
    sof = SOFPolicy(tok, pol, f2a, execute_steps=5, decoding="expected")
    greedy = SOFPolicy(tok, pol, f2a, execute_steps=5, decoding="greedy")
    assert sof.acting_tokens == (3 if causal else None)  # plan steps 0-4 read codes 0-2
    rng = np.random.default_rng(2)
    for _ in range(4):
        frame = rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)
        tokens, plans = sof.plans(frame, "b")
        small = resize_frames(frame[None], pol.cfg.image_size).transpose(0, 3, 1, 2).copy()
        with torch.no_grad():
            probs = pol.expected_from(pol.context(torch.from_numpy(small), torch.tensor([1])))
        assert np.array_equal(tokens, probs.argmax(-1).numpy())
        np.testing.assert_allclose(plans, decode_plan(tok, probs.numpy(), frame[None]), rtol=1e-5, atol=1e-6)
        _, hard = greedy.plans(frame, "b")
        assert not np.allclose(plans, hard, atol=1e-4)  # an untrained policy is unsure: the mean code is no grid point
        seen = torch.from_numpy(resize_frames(frame[None], f2a.image_size).transpose(0, 3, 1, 2).copy())
        with torch.no_grad():
            want = f2a(torch.from_numpy(plans), seen)[0, :5].numpy()
        got = sof(Observation(image=frame, state=np.zeros(39, np.float32), task="b", language="b", step=0))
        # only the codes the executed steps read were decoded (the rest are masked from them)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_flow2action_trains_on_the_expected_plans_through_the_cli(tmp_path, cli, monkeypatch):
    from sofdata.policy import recon_plans
    from sofdata.policy.recon_plans import policy_plan_batch
    from sofdata.policy.train import load_flow2action, load_policy
    from sofdata.skills.tokenize import decode_plan
    from sofdata.skills.train import load_tokenizer
    from sofdata.store.frames import resize_frames
    from tests.policy.test_offline_eval import tokenized_square_store

    store, runs = tokenized_square_store(tmp_path, cli, unlabeled=1)
    cli("train-policy", "--store", store, "--out", runs / "pol", "--preset", "tiny", "--steps", "2")
    seen = []
    real = recon_plans.policy_plan_batch
    monkeypatch.setattr(recon_plans, "policy_plan_batch",
                        lambda *a, **k: seen.append(a[5] if len(a) > 5 else k.get("decoding")) or real(*a, **k))
    cli("train-flow2action", "--store", store, "--out", runs / "f2a", "--tokenizer", runs / "tok", "--preset", "tiny",
        "--steps", "2", "--inputs", "policy", "--policy-run", runs / "pol", "--decoding", "expected",
        "--pseudo-label")
    assert seen and set(seen) == {"expected"}  # every training and validation plan
    # the labeler reads the store's flow, not plans: it is the same labeler a greedy run trains (and reuses)
    labeler = json.loads((runs / "f2a" / "labeler" / "config.json").read_text())["config"]
    assert labeler["inputs"] == "flow" and labeler["decoding"] == "greedy"
    f2a, _ = load_flow2action(runs / "f2a")
    assert f2a.cfg.decoding == "expected"
    assert json.loads((runs / "f2a" / "config.json").read_text())["config"]["decoding"] == "expected"
    tok, _ = load_tokenizer(runs / "tok")
    pol, _ = load_policy(runs / "pol")
    frames = sofdata.open_store(store).episode("ep0").frames()[:3]
    plans = policy_plan_batch(tok, pol, frames, frames, ["slide"] * 3, "expected")
    small = torch.from_numpy(resize_frames(frames, pol.cfg.image_size).transpose(0, 3, 1, 2).copy()).float()
    with torch.no_grad():
        probs = pol.expected_from(pol.context(small, pol.task.index(["slide"] * 3)))
    np.testing.assert_allclose(plans, decode_plan(tok, probs.numpy(), frames), rtol=1e-5, atol=1e-6)
    out = tmp_path / "offline"
    cli("evaluate", "--offline", "--store", store, "--tokenizer", runs / "tok", "--policy-run", runs / "pol",
        "--flow2action", runs / "f2a", "--every", "4", "--out", out, "--decoding", "expected")
    doc = json.loads((out / "offline.json").read_text())
    rows = {row["link"]: row for row in doc["rows"]}
    assert rows["(c) Flow2Action on policy tokens (expected)"]["exec_mse"] >= 0
    assert "(c) Flow2Action on policy tokens (greedy)" in rows
    acc = doc["notes"]["token_accuracy"]
    assert acc["expected"] == acc["greedy"]  # the same arg-max sequence; only the plan differs
    assert rows["(c) Flow2Action on policy tokens (expected)"]["exec_mse"] != \
        rows["(c) Flow2Action on policy tokens (greedy)"]["exec_mse"]
    bad = cli("train-flow2action", "--store", store, "--out", runs / "f2b", "--tokenizer", runs / "tok",
              "--inputs", "policy", "--policy-run", runs / "pol", "--decoding", "topk", ok=False)
    assert bad.exit_code != 0 and "decoding 'topk': allowed: greedy, expected" in bad.output
    assert "Traceback" not in bad.output
    with pytest.raises(ConfigError, match="allowed: greedy, expected"):
        Flow2Action(f2a_preset("tiny", decoding="mean"))


def test_plan_loss_trains_the_policy_toward_the_true_tokens_plan_through_the_frozen_tokenizer(tmp_path, cli):
    from sofdata.policy.train import PlanLoss, load_policy
    from sofdata.skills.train import load_tokenizer
    from tests.policy.test_offline_eval import tokenized_square_store

    store, runs = tokenized_square_store(tmp_path, cli)
    cli("train-policy", "--store", store, "--out", runs / "pol", "--preset", "tiny", "--steps", "3",
        "--plan-weight", "5", "--plan-steps", "4")
    report = json.loads((runs / "pol" / "report.json").read_text())
    assert report["val_plan_l1"] > 0 and "train_plan_l1" in (runs / "pol" / "metrics.csv").read_text()
    pol, ck = load_policy(runs / "pol")
    assert pol.cfg.plan_weight == 5 and pol.cfg.plan_steps == 4
    tok, _ = load_tokenizer(runs / "tok")
    plan = PlanLoss(ck["data"]["tokenizer"], pol.cfg, torch.device("cpu"))
    torch.manual_seed(0)
    images = torch.randint(0, 255, (3, 3, pol.cfg.image_size, pol.cfg.image_size), dtype=torch.uint8)
    tokens = torch.randint(0, pol.cfg.vocab_size, (3, pol.cfg.num_tokens))
    logits = pol(images, torch.zeros(3, dtype=torch.long), tokens)
    value = plan(logits, tokens, images)
    with torch.no_grad():
        img = torch.nn.functional.interpolate(images.float(), size=tok.cfg.image_size, mode="area")
        soft = tok.decode(tok.codes_from_probs(torch.softmax(logits, -1)), img, 4)
        want = (soft - tok.decode(tok.codes_from_indices(tokens), img, 4)).abs().mean()
    torch.testing.assert_close(value, want)
    sure = torch.nn.functional.one_hot(tokens, pol.cfg.vocab_size).float() * 1e4  # the true tokens, certain
    assert plan(sure, tokens, images).item() < 1e-5
    value.backward()  # the gradient reaches the policy, not the frozen tokenizer
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pol.parameters())
    assert all(p.grad is None for p in plan.model.parameters())
    for args, why in ((["--plan-weight", "1", "--plan-steps", "99"], "plan_steps 99 must be in 0..8"),):
        bad = cli("train-policy", "--store", store, "--out", runs / "bad", "--preset", "tiny", "--steps", "1", *args,
                  ok=False)
        assert bad.exit_code != 0 and why in bad.output and "Traceback" not in bad.output
    with pytest.raises(ConfigError, match="needs the tokenizer that made the skills"):
        PlanLoss(str(tmp_path / "gone"), pol.cfg, torch.device("cpu"))


def test_closed_loop_warns_when_it_decodes_otherwise_than_flow2action_was_trained(caplog):
    from sofdata.eval.closed_loop import SOFPolicy

    tok, pol = _models()
    f2a = Flow2Action(f2a_preset("tiny", horizon=16, resolution=8, plan_steps=5, inputs="policy",
                                 decoding="expected")).eval()
    with caplog.at_level("WARNING", logger="sofdata.eval.closed_loop"):
        SOFPolicy(tok, pol, f2a, decoding="expected")
        assert not caplog.records
        SOFPolicy(tok, pol, f2a, decoding="greedy")
    assert "trained on the skill policy's expected plans; this closed loop decodes greedy" in caplog.text
