"""Options that raise the flow signal (issue 15): each is validated by the pipeline schema, recorded in the
lineage, and changes the fingerprint so stale products are recomputed."""

import csv
import json

import numpy as np
import pytest
import torch
import yaml

import sofdata
from sofdata.errors import ConfigError
from sofdata.flow.stage import FlowConfig, frame_pairs, is_done
from sofdata.pipeline.runner import PipelineRun
from sofdata.pipeline.spec import BUILTIN_DIR, validate
from sofdata.skills.model import preset
from sofdata.skills.train import masked_l1, pixel_weights, weighted_l1
from sofdata.store.lineage import config_hash


def test_frame_gap_pairs_and_identity():
    assert frame_pairs(7, 1, 3).tolist() == [[0, 3], [1, 4], [2, 5], [3, 6]]
    assert frame_pairs(7, 2).tolist() == [[0, 2], [2, 4], [4, 6]]  # gap defaults to the stride
    base, gap = FlowConfig("dis", {"preset": "fast"}), FlowConfig("dis", {"preset": "fast"}, gap=4)
    assert config_hash(base.identity()) == config_hash(FlowConfig("dis", {"preset": "fast"}, gap=1).identity())
    assert config_hash(base.identity()) != config_hash(gap.identity())
    assert gap.default_name({"params": {"preset": "fast"}}) == "dis-fast-g4"
    with pytest.raises(ConfigError, match="gap"):
        FlowConfig(gap=0)


def _store(root, episodes=3, t=20, size=32):
    rng = np.random.default_rng(0)
    store = sofdata.create_store(root)
    for e in range(episodes):
        import cv2

        base = cv2.resize(rng.integers(0, 255, (size // 4, size // 2, 3), dtype=np.uint8), (size * 2, size),
                          interpolation=cv2.INTER_CUBIC)
        frames = np.stack([np.roll(base, i, axis=1)[:, :size] for i in range(t)])  # content moves right 1 px/frame
        with store.episode_writer(f"ep{e}", {"task": "roll", "language": "roll", "fps": 20.0}) as wr:
            wr.append_frames(frames, np.arange(t) / 20)
            wr.set_actions(rng.uniform(-1, 1, (t - 1, 4)).astype(np.float32))
            wr.commit()
    return store


def test_gap_flow_through_cli_recorded_and_trainable(tmp_path, cli):
    from sofdata.policy.flow2action import f2a_preset
    from sofdata.policy.train import train_flow2action

    store = _store(tmp_path / "s.zarr")
    cli("flow", "--store", tmp_path / "s.zarr", "--estimator", "dis", "--preset", "fast", "--gap", "3")
    ep = store.episodes()[0]
    assert "dis-fast-g3" in ep.product_names("flow")
    assert np.all(np.diff(ep.flow_index("dis-fast-g3"), axis=1) == 3) and len(ep.flow_index("dis-fast-g3")) == 17
    lineage = ep.product_lineage("flow", "dis-fast-g3")
    assert lineage["gap"] == 3 and lineage["stride"] == 1
    assert is_done(ep, "dis-fast-g3", FlowConfig("dis", {"preset": "fast"}, gap=3))
    assert not is_done(ep, "dis-fast-g3", FlowConfig("dis", {"preset": "fast"}, gap=2))
    # the rolled texture moves 1 px per frame: 3 px over the gap
    assert np.median(ep.flow("dis-fast-g3")[..., 0]) == pytest.approx(3.0, abs=0.5)
    # the same gap as a time: 0.15 s at 20 fps = 3 frames, a version of its own
    cli("flow", "--store", tmp_path / "s.zarr", "--estimator", "dis", "--preset", "fast", "--gap-seconds", "0.15")
    assert np.all(np.diff(ep.flow_index("dis-fast-g0.15s"), axis=1) == 3)
    assert ep.product_lineage("flow", "dis-fast-g0.15s")["gap"] == 3
    with pytest.raises(ConfigError, match="not both"):
        FlowConfig(gap=2, gap_seconds=0.1)
    res = train_flow2action(tmp_path / "s.zarr", tmp_path / "f2a", f2a_preset("tiny", horizon=4, resolution=16),
                            flow="dis-fast-g3", steps=2, device="cpu")
    assert res.report["steps"] == 2
    cli("flow", "--store", tmp_path / "s.zarr", "--estimator", "dis", "--preset", "fast", "--stride", "2")
    with pytest.raises(ConfigError, match="stride > 1"):
        train_flow2action(tmp_path / "s.zarr", tmp_path / "f2b", f2a_preset("tiny", horizon=4, resolution=16),
                          flow="dis-fast-s2", steps=2, device="cpu")


def test_pipeline_schema_and_fingerprints_take_the_new_options(tmp_path):
    doc = yaml.safe_load((BUILTIN_DIR / "demo.yaml").read_text())
    doc["store"], doc["runs"] = str(tmp_path / "s.zarr"), str(tmp_path / "runs")
    doc["stages"]["train-flow2action"].pop("inputs", None)
    base = PipelineRun(validate(json.loads(json.dumps(doc)), "x")).fingerprints()
    for stage, key, value in (("flow", "gap", 5), ("flow", "gap_seconds", 0.3), ("train-tokenizer", "moving_weight", 3.5), ("train-tokenizer", "causal_decode", False), ("train-tokenizer", "downsample", 2),
                              ("train-flow2action", "inputs", "recon"), ("train-flow2action", "inputs", "policy"),
                              ("train-flow2action", "frame_size", 32), ("train-flow2action", "shift", 1), ("train-flow2action", "plan_steps", 16), ("train-flow2action", "pool", "spatial_softmax"),
                              ("train-policy", "shift", 2), ("train-policy", "lead_tokens", 2),
                              ("train-policy", "tail_weight", 0.25), ("train-bc", "shift", 2),
                              ("train-policy", "dim", 256), ("train-policy", "layers", 4),
                              ("train-policy", "vision_width", 32), ("train-bc", "dim", 256),
                              ("train-bc", "vision_width", 32), ("train-flow2action", "use_frame", False),
                              ("train-flow2action", "pseudo_label", True),
                              ("train-flow2action", "task_embedding", "learned"),
                              ("train-flow2action", "decoding", "expected"), ("evaluate", "decoding", "expected"),
                              ("train-policy", "plan_weight", 5.0), ("train-policy", "plan_steps", 8)):
        changed = json.loads(json.dumps(doc))
        changed["stages"][stage].pop("gap" if key == "gap_seconds" else "gap_seconds", None)
        changed["stages"][stage][key] = value
        prints = PipelineRun(validate(changed, "x")).fingerprints()
        assert prints[stage] != base[stage] and prints["evaluate"] != base["evaluate"]
        assert prints["ingest"] == base["ingest"]
        if stage.startswith("train-") and stage != "train-tokenizer":  # a policy-side option leaves the skills as they are
            assert prints["train-tokenizer"] == base["train-tokenizer"] and prints["tokenize"] == base["tokenize"]
        bad = json.loads(json.dumps(doc))
        bad["stages"][stage].pop("gap" if key == "gap_seconds" else "gap_seconds", None)
        bad["stages"][stage][key] = {"inputs": "pixels", "causal_decode": "yes", "pool": "max", "use_frame": "no",
                                          "pseudo_label": "yes", "task_embedding": "onehot"}.get(key, -1)
        with pytest.raises(ConfigError, match=key if key != "inputs" else "allowed: flow, recon"):
            validate(bad, "x")


def test_moving_weight_loss_and_lineage(tmp_path, cli):
    cfg = preset("tiny", moving_weight=4.0, flow_mean_abs=0.5, flow_scale=2.0)
    target = torch.zeros(1, 2, 2, 8, 8)
    target[:, :, 0, :2, :2] = 1.0  # 4 moving pixels, |flow| = 2 px
    w = pixel_weights(target, cfg)
    assert w[0, 0, 0, 0, 0].item() == pytest.approx(1 + 4.0 * 2.0 / 0.5) and w[0, 0, 0, 7, 7].item() == 1.0
    valid = torch.ones(1, 2)
    miss_moving = weighted_l1(torch.zeros_like(target), target, valid, cfg)
    assert miss_moving > masked_l1(torch.zeros_like(target), target, valid)  # the moving pixels weigh more
    assert pixel_weights(target, preset("tiny")) is None
    store = _store(tmp_path / "s.zarr")
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "fast")
    from sofdata.skills.train import train_tokenizer

    run = train_tokenizer(store.root, tmp_path / "tok", preset("tiny", horizon=8, moving_weight=2.0), steps=2,
                          device="cpu")
    saved = json.loads((tmp_path / "tok" / "config.json").read_text())["config"]
    assert saved["moving_weight"] == 2.0 and saved["flow_mean_abs"] > 0
    assert run.report["steps"] == 2


def test_tokenizer_downsample_sets_steps_per_token_through_cli_tokens_and_closed_loop(tmp_path, cli):
    store = _store(tmp_path / "s.zarr")
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "fast")
    runs = tmp_path / "runs"
    cli("train-tokenizer", "--store", store.root, "--out", runs / "tok", "--preset", "tiny", "--steps", "2",
        "--horizon", "8", "--downsample", "2", "--causal-decode")
    assert json.loads((runs / "tok" / "config.json").read_text())["config"]["downsample"] == 2
    cli("tokenize", "--store", store.root, "--tokenizer", runs / "tok")
    store = sofdata.open_store(store.root)
    version = store.resolve_product("skills", None)
    assert store.product_version("skills", version).record["num_tokens"] == 4  # 8 steps, 2 a token
    codes, _ = next(iter(store.episodes())).skills(version)
    assert codes.shape[1] == 4
    from sofdata.eval.closed_loop import acting_tokens
    from sofdata.skills.train import load_tokenizer

    tok, _ = load_tokenizer(runs / "tok", "cpu")
    assert acting_tokens(tok.cfg, 4, 4) == 2  # the first 4 plan steps read the first 2 of the 4 codes
    bad = cli("train-tokenizer", "--store", store.root, "--out", runs / "tok3", "--preset", "tiny", "--steps", "2",
              "--horizon", "12", "--downsample", "3", ok=False)
    assert bad.exit_code != 0 and "downsample must be a power of two" in bad.output and "Traceback" not in bad.output


def test_flow2action_trained_on_tokenizer_reconstructions(tmp_path, cli):
    from sofdata.policy.train import load_flow2action

    store = _store(tmp_path / "s.zarr")
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "fast")
    cli("train-tokenizer", "--store", store.root, "--out", tmp_path / "tok", "--preset", "tiny", "--steps", "2",
        "--horizon", "8")
    cli("train-flow2action", "--store", store.root, "--out", tmp_path / "f2a", "--tokenizer", tmp_path / "tok",
        "--preset", "tiny", "--steps", "2", "--inputs", "recon")
    model, ckpt = load_flow2action(tmp_path / "f2a")
    assert ckpt["config"]["inputs"] == "recon" and model.cfg.horizon == 8
    r = cli("train-flow2action", "--store", store.root, "--out", tmp_path / "f2b", "--preset", "tiny", "--steps", "2",
            "--inputs", "recon", ok=False)
    assert r.exit_code != 0 and "needs --tokenizer" in r.output


def test_flow2action_trained_on_policy_plans(tmp_path, cli):
    """inputs=policy: the plans are the skill policy's greedy tokens decoded by the tokenizer, as in closed loop."""
    from sofdata.policy.recon_plans import attach_policy_plans, policy_segments
    from sofdata.policy.train import labeled_episodes, load_flow2action, load_policy, split_actions
    from sofdata.skills.tokenize import decode_plan
    from sofdata.skills.train import load_tokenizer

    store = _store(tmp_path / "s.zarr")
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "fast")
    cli("train-tokenizer", "--store", store.root, "--out", tmp_path / "tok", "--preset", "tiny", "--steps", "2",
        "--horizon", "8")
    cli("tokenize", "--store", store.root, "--tokenizer", tmp_path / "tok")
    cli("train-policy", "--store", store.root, "--out", tmp_path / "pol", "--preset", "tiny", "--steps", "2")
    cli("train-flow2action", "--store", store.root, "--out", tmp_path / "f2a", "--tokenizer", tmp_path / "tok",
        "--policy-run", tmp_path / "pol", "--preset", "tiny", "--steps", "2", "--inputs", "policy")
    _, ckpt = load_flow2action(tmp_path / "f2a")
    assert ckpt["config"]["inputs"] == "policy" and ckpt["data"]["policy"] == str(tmp_path / "pol")
    # the plans are exactly the closed loop's: greedy tokens for the segment's first frame, decoded
    tok, _ = load_tokenizer(tmp_path / "tok", "cpu")
    pol, _ = load_policy(tmp_path / "pol", "cpu")
    ep = store.episodes()[0]
    frames = ep.frames()[:3]
    plans = policy_segments(tok, pol, frames, "roll")
    img = torch.from_numpy(np.ascontiguousarray(
        sofdata.store.frames.resize_frames(frames, pol.cfg.image_size).transpose(0, 3, 1, 2))).float()
    tokens = pol.generate(img, pol.task.index(["roll"] * 3), mode="greedy")
    assert plans.shape == (3, 8, tok.cfg.resolution, tok.cfg.resolution, 2)
    np.testing.assert_allclose(plans, decode_plan(tok, tokens.numpy(), frames).astype(np.float16), atol=1e-3)
    version = ckpt["data"]["flow"]
    eps = labeled_episodes(store, version)
    train, _, train_ids, _ = split_actions(eps, version, 16, 16, [], 0)
    attach_policy_plans(tmp_path / "tok", tmp_path / "pol", train, [e for i in train_ids for e in eps if e.id == i])
    assert [len(p) for p in train.plans] == [len(f) for f in train.flows]
    r = cli("train-flow2action", "--store", store.root, "--out", tmp_path / "f2b", "--tokenizer", tmp_path / "tok",
            "--preset", "tiny", "--steps", "2", "--inputs", "policy", ok=False)
    assert r.exit_code != 0 and "--policy-run" in r.output


def test_flow2action_frame_size(tmp_path, cli):
    """frame_size: the plan is upsampled to a larger frame; training, checkpoint and the model's input agree."""
    from sofdata.policy.flow2action import Flow2Action, f2a_preset
    from sofdata.policy.train import load_flow2action

    model = Flow2Action(f2a_preset("tiny", horizon=4, resolution=8, frame_size=32))
    assert model.image_size == 32 and Flow2Action(f2a_preset("tiny", horizon=4, resolution=8)).image_size == 8
    out = model(torch.zeros(2, 4, 8, 8, 2), torch.zeros(2, 3, 32, 32))
    assert out.shape == (2, 4, 4)
    store = _store(tmp_path / "s.zarr")
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "fast")
    cli("train-tokenizer", "--store", store.root, "--out", tmp_path / "tok", "--preset", "tiny", "--steps", "2",
        "--horizon", "8")
    cli("train-flow2action", "--store", store.root, "--out", tmp_path / "f2a", "--tokenizer", tmp_path / "tok",
        "--preset", "tiny", "--steps", "2", "--frame-size", "32")
    net, ckpt = load_flow2action(tmp_path / "f2a")
    assert ckpt["config"]["frame_size"] == 32 and net.image_size == 32 and net.cfg.resolution < 32


def test_lead_token_weights_loss_and_lineage(tmp_path, cli):
    """lead_tokens / tail_weight: the tokens after the first N weigh tail_weight in the NLL; recorded in the run."""
    from sofdata.policy.skill_gpt import policy_preset, token_nll, token_weights

    logits = torch.zeros(1, 4, 3)
    logits[0, 0, 1] = logits[0, 1, 2] = 5.0  # position 0 right, position 1 wrong, 2-3 uniform
    tokens = torch.tensor([[1, 0, 1, 1]])  # uniform logits pick 0: positions 1-3 wrong
    per = torch.nn.functional.cross_entropy(logits[0], tokens[0], reduction="none")
    w = token_weights(policy_preset("tiny", num_tokens=4, lead_tokens=1, tail_weight=0.5))
    assert w.tolist() == [1.0, 0.5, 0.5, 0.5]
    loss, acc = token_nll(logits, tokens, w)
    assert loss.item() == pytest.approx(((per * w).sum() / w.sum()).item())
    assert token_nll(logits, tokens)[0].item() == pytest.approx(per.mean().item()) and acc.item() == 0.25
    assert loss.item() < per.mean().item()  # the right lead token weighs more than the wrong tail
    assert token_weights(policy_preset("tiny", num_tokens=4)) is None
    assert token_weights(policy_preset("tiny", num_tokens=4, lead_tokens=2)) is None  # tail_weight 1: all equal
    with pytest.raises(ConfigError, match="lead_tokens"):
        token_weights(policy_preset("tiny", num_tokens=4, lead_tokens=5, tail_weight=0.5))
    store = _store(tmp_path / "s.zarr")
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "fast")
    cli("train-tokenizer", "--store", store.root, "--out", tmp_path / "tok", "--preset", "tiny", "--steps", "2",
        "--horizon", "8")
    cli("tokenize", "--store", store.root, "--tokenizer", tmp_path / "tok")
    r = cli("train-policy", "--store", store.root, "--out", tmp_path / "pol", "--preset", "tiny", "--steps", "2",
            "--lead-tokens", "1", "--tail-weight", "0.25")
    saved = json.loads((tmp_path / "pol" / "config.json").read_text())["config"]
    assert saved["lead_tokens"] == 1 and saved["tail_weight"] == 0.25
    report = json.loads((tmp_path / "pol" / "report.json").read_text())
    assert 0.0 <= report["val_lead_token_acc"] <= 1.0 and "policy trained" in r.output
    rows = list(csv.DictReader((tmp_path / "pol" / "metrics.csv").open()))
    logged = [row for row in rows if row.get("train_nll")]
    # the gradient's loss is the weighted NLL; the logged nll stays the plain mean, comparable across runs
    assert logged and all(float(row["train_loss"]) != float(row["train_nll"]) for row in logged)
    r = cli("train-policy", "--store", store.root, "--out", tmp_path / "pol2", "--preset", "tiny", "--steps", "2",
            "--lead-tokens", "9", "--tail-weight", "0.5", ok=False)
    assert r.exit_code != 0 and "lead_tokens 9" in r.output


def test_model_size_options_reach_the_saved_configs_and_a_bad_width_is_one_line(tmp_path, cli):
    """train-policy --dim/--layers/--vision-width and train-bc --dim/--vision-width override the preset; the
    checkpoint's config records them, and the models built from it have those sizes."""
    from sofdata.policy.train import load_bc, load_policy

    store = _store(tmp_path / "s.zarr")
    cli("flow", "--store", store.root, "--estimator", "dis", "--preset", "fast")
    cli("train-tokenizer", "--store", store.root, "--out", tmp_path / "tok", "--preset", "tiny", "--steps", "2",
        "--horizon", "8")
    cli("tokenize", "--store", store.root, "--tokenizer", tmp_path / "tok")
    cli("train-policy", "--store", store.root, "--out", tmp_path / "pol", "--preset", "tiny", "--steps", "2",
        "--dim", "64", "--layers", "3", "--vision-width", "8")
    pol, ckpt = load_policy(tmp_path / "pol", "cpu")
    assert (ckpt["config"]["dim"], ckpt["config"]["layers"], ckpt["config"]["vision_width"]) == (64, 3, 8)
    assert len(pol.blocks.layers) == 3 and pol.task.table.embedding_dim == 64
    small = sum(p.numel() for p in pol.parameters())
    cli("train-policy", "--store", store.root, "--out", tmp_path / "pol2", "--preset", "tiny", "--steps", "2")
    assert sum(p.numel() for p in load_policy(tmp_path / "pol2", "cpu")[0].parameters()) > small  # tiny: 128 x 2
    r = cli("train-policy", "--store", store.root, "--out", tmp_path / "pol3", "--preset", "tiny", "--steps", "2",
            "--dim", "30", ok=False)
    assert r.exit_code != 0 and "dim 30 is not a multiple of its 4 attention heads" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "pol3" / "checkpoint.pt").exists()
    cli("train-bc", "--store", store.root, "--out", tmp_path / "bc", "--preset", "tiny", "--steps", "2",
        "--dim", "64", "--vision-width", "8")
    bc, ckpt = load_bc(tmp_path / "bc", "cpu")
    assert (ckpt["config"]["dim"], ckpt["config"]["vision_width"]) == (64, 8) and bc.mlp[0].out_features == 64
