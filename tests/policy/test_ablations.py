"""The paper's ablations (issue 15, deliverable 3): pixel skills + inverse dynamics, Skill2Action, and the
ablation table of a pipeline (each variant a row, stages with an unchanged fingerprint shared)."""

import json

import numpy as np
import pytest
import torch
import yaml

import sofdata
from sofdata.errors import ConfigError
from sofdata.pipeline.runner import PipelineRun
from sofdata.pipeline.spec import BUILTIN_DIR, load_pipeline, validate
from sofdata.policy.idm import IDMConfig, InverseDynamics, idm_preset, train_idm
from sofdata.policy.skill2action import Skill2Action, s2a_preset
from sofdata.skills.model import preset
from sofdata.skills.pixels import (
    PixelSkillTokenizer,
    decode_frames,
    load_pixel_tokenizer,
    reconstruct_frames,
)


def _square_store(root, episodes=6, t=24, size=32, seed=0):
    """A bright square moving by its action (dx, dy) px per frame on a noisy background; labeled."""
    rng = np.random.default_rng(seed)
    store = sofdata.create_store(root)
    for e in range(episodes):
        act = rng.uniform(-1, 1, (t - 1, 4)).astype(np.float32)
        act[:, 2:] = 0
        pos = np.array([size / 2, size / 2], np.float32)
        frames = []
        for i in range(t):
            img = rng.integers(0, 40, (size, size, 3), dtype=np.uint8)
            x, y = np.clip(pos, 4, size - 10).astype(int)
            img[y : y + 6, x : x + 6] = 255
            frames.append(img)
            if i < t - 1:
                pos = pos + 2 * act[i, :2]
        with store.episode_writer(f"ep{e}", {"task": "move", "language": "move the square", "fps": 20.0}) as wr:
            wr.append_frames(np.stack(frames), np.arange(t) / 20)
            wr.set_actions(act)
            wr.commit()
    return store


# --- models -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("encoder_input", ["frames", "delta"])
def test_pixel_tokenizer_shapes_and_first_frame_conditioning(encoder_input):
    torch.manual_seed(0)
    cfg = preset("tiny", horizon=8)
    model = PixelSkillTokenizer(cfg, encoder_input).eval()
    frames = torch.rand(2, 8, 3, cfg.resolution, cfg.resolution) * 2 - 1
    image = torch.rand(2, 3, cfg.image_size, cfg.image_size) * 255
    recon, idx = model(frames, image)
    assert recon.shape == frames.shape and idx.shape == (2, cfg.num_tokens) and int(idx.max()) < cfg.vocab_size
    other = model.decode_indices(idx, torch.zeros_like(image))
    assert not torch.allclose(other, recon)  # the decoder reads the first frame
    plan = decode_frames(model, idx.numpy(), np.zeros((2, 48, 48, 3), np.uint8))
    assert plan.shape == (2, 8, cfg.resolution, cfg.resolution, 3) and plan.dtype == np.uint8
    # what the encoder reads: the frames themselves, or their change from the first frame
    still = image.new_full(image.shape, 127.5)  # mid-grey first frame: 0 in [-1, 1]
    torch.testing.assert_close(model.encoder_in(frames, still), frames)
    same = torch.nn.functional.interpolate(image / 127.5 - 1, size=(16, 16), mode="area")[:, None].expand_as(frames)
    zero = model.encoder_in(same.contiguous(), image).abs().max().item()
    assert (zero < 1e-6) == (encoder_input == "delta")
    with pytest.raises(ConfigError, match="pixel encoder input"):
        PixelSkillTokenizer(cfg, "flow")


def test_idm_reads_consecutive_pairs_of_the_plan():
    torch.manual_seed(0)
    idm = InverseDynamics(idm_preset("tiny", resolution=16)).eval()
    frame = torch.randint(0, 255, (1, 3, 16, 16))
    plan = torch.randint(0, 255, (1, 5, 3, 16, 16))
    out = idm.plan_actions(frame, plan)
    assert out.shape == (1, 5, 4)
    torch.testing.assert_close(out[0, 0], idm(frame, plan[:, 0])[0])
    torch.testing.assert_close(out[0, 3], idm(plan[:, 2], plan[:, 3])[0])
    with pytest.raises(ConfigError, match="IDM inputs"):
        IDMConfig(inputs="flow")


@pytest.mark.parametrize("head", ["fc", "transformer"])
def test_skill2action_heads(head):
    torch.manual_seed(0)
    net = Skill2Action(s2a_preset("tiny", head=head, vocab_size=20, num_tokens=2, horizon=8)).eval()
    tokens = torch.tensor([[1, 2], [3, 4]])
    frame = torch.rand(2, 3, 32, 32) * 255
    out = net(tokens, frame)
    assert out.shape == (2, 8, 4) and out.abs().max() <= 1
    assert not torch.allclose(net(torch.tensor([[5, 6], [3, 4]]), frame)[0], out[0])  # the tokens matter
    changed = net(tokens, torch.zeros_like(frame))
    assert torch.allclose(changed, out) == (head == "fc")  # only the transformer head reads the frame
    with pytest.raises(ConfigError, match="head"):
        s2a_preset("tiny", head="mlp")


@pytest.mark.slow
def test_idm_learns_the_motion_of_the_square(tmp_path):
    """Trained on consecutive frames, the IDM recovers the square's motion (the action) well below the zero guess."""
    store = _square_store(tmp_path / "sq.zarr", episodes=10)
    from sofdata.skills.pixels import train_pixel_tokenizer

    train_pixel_tokenizer(store.root, tmp_path / "ptok", preset("tiny", horizon=8, resolution=32), steps=2, device="cpu")
    run = train_idm(store.root, tmp_path / "idm", idm_preset("tiny", inputs="frames"), tokenizer=tmp_path / "ptok",
                    steps=300, device="cpu")
    r = run.report
    assert r["val_mse"] < 0.5 * r["val_zero_mse"], r


# --- CLI: pixel skills end to end, Skill2Action ----------------------------------------------------------


@pytest.fixture(scope="module")
def mw(tmp_path_factory):
    """A tiny MetaWorld store with flow, a flow tokenizer, its tokens and a skill policy (library calls)."""
    pytest.importorskip("metaworld")
    from sofdata.flow.stage import FlowConfig, run_flow
    from sofdata.ingest.stage import ingest
    from sofdata.policy.skill_gpt import policy_preset
    from sofdata.policy.train import train_policy
    from sofdata.skills.tokenize import run_tokenize
    from sofdata.skills.train import train_tokenizer

    root = tmp_path_factory.mktemp("abl")
    store = root / "mw.zarr"
    assert ingest("metaworld", [], store, source_options={"tasks": ["handle-press"], "episodes": 3, "size": 64,
                                                          "labeled": 2}).ok
    run_flow(store, FlowConfig.from_options("dis", preset="fast"))
    train_tokenizer(store, root / "tok", preset("tiny", horizon=8), steps=3, device="cpu")
    skills = run_tokenize(store, root / "tok", device="cpu").version
    train_policy(store, root / "pol", policy_preset("tiny"), skills=skills, steps=3, device="cpu")
    return {"store": store, "root": root, "skills": skills}


def _evaluate(cli, out, *args):
    cli("evaluate", *args, "--tasks", "handle-press", "--episodes", "1", "--size", "64", "--max-steps", "12",
        "--videos", "0", "--device", "cpu", "--out", out)
    return json.loads((out / "results.json").read_text())


def test_pixel_skills_idm_and_pixels_policy_through_the_cli(mw, cli, tmp_path):
    store, root = mw["store"], tmp_path
    r = cli("train-pixel-tokenizer", "--store", store, "--out", root / "ptok", "--preset", "tiny", "--steps", "3",
            "--horizon", "8", "--device", "cpu", "--pixel-input", "delta")
    assert "copy-first-frame" in r.output
    report = json.loads((root / "ptok" / "report.json").read_text())
    assert report["target"] == "pixels" and report["val_l1"] > 0 and report["val_copy_l1"] > 0
    assert report["encoder_input"] == "delta" and load_pixel_tokenizer(root / "ptok")[0].encoder_input == "delta"
    r = cli("tokenize", "--store", store, "--tokenizer", root / "ptok", "--device", "cpu")
    st = sofdata.open_store(store)
    version = next(v.name for v in st.product_versions("skills") if v.name.startswith("px-"))
    record = st.product_version("skills", version).record
    assert record["target"] == "pixels" and record["flow"] is None and record["horizon"] == 8
    tok, _ = load_pixel_tokenizer(root / "ptok")
    for ep in st.episodes():
        codes, starts = ep.skills(version)
        assert starts.tolist() == list(range(ep.num_frames - 1))  # one segment per frame with a successor
        assert codes.shape == (ep.num_frames - 1, tok.cfg.num_tokens) and codes.max() < tok.cfg.vocab_size
    assert "0 episode(s) encoded" in cli("tokenize", "--store", store, "--tokenizer", root / "ptok").output
    # the reconstruction of a segment is conditioned on its first frame: decoding its own tokens gives it back
    ep = st.episodes()[0]
    codes, _ = ep.skills(version)
    recon = reconstruct_frames(tok, ep.frames(), np.array([0, 5]))
    np.testing.assert_array_equal(recon, decode_frames(tok, codes[[0, 5]], ep.frames()[[0, 5]]))
    cli("train-policy", "--store", store, "--out", root / "ppol", "--skills", version, "--preset", "tiny",
        "--steps", "3", "--device", "cpu")
    assert json.loads((root / "ppol" / "config.json").read_text())["data"]["skills"] == version
    for inputs in ("recon", "frames"):
        cli("train-idm", "--store", store, "--out", root / f"idm-{inputs}", "--tokenizer", root / "ptok",
            "--inputs", inputs, "--preset", "tiny", "--steps", "3", "--device", "cpu")
        cfg = json.loads((root / f"idm-{inputs}" / "config.json").read_text())["config"]
        assert cfg["inputs"] == inputs and cfg["resolution"] == tok.cfg.resolution
    doc = _evaluate(cli, root / "eval", "--policy", "pixels", "--tokenizer", root / "ptok", "--policy-run",
                    root / "ppol", "--idm", root / "idm-recon", "--decoding", "topk", "--samples", "3")
    assert [d["method"] for d in doc] == ["pixels"] and doc[0]["tasks"]["handle-press"]["episodes"] == 1
    assert doc[0]["tasks"]["handle-press"]["steps"][0] > 0
    r = cli("evaluate", "--policy", "pixels", "--policy-run", root / "ppol", "--out", root / "e2", ok=False)
    assert r.exit_code != 0 and "--idm" in r.output
    r = cli("train-flow2action", "--store", store, "--out", root / "f2a", "--tokenizer", root / "ptok",
            "--preset", "tiny", "--steps", "2", ok=False)  # Flow2Action cannot read a pixel tokenizer
    assert r.exit_code != 0 and "pixel-tokenizer" in r.output


def test_skill2action_heads_and_s2a_policy_through_the_cli(mw, cli, tmp_path):
    store, root = mw["store"], mw["root"]
    for head in ("fc", "transformer"):
        r = cli("train-skill2action", "--store", store, "--out", tmp_path / head, "--head", head, "--preset", "tiny",
                "--steps", "3", "--device", "cpu", "--skills", mw["skills"])
        assert "skill2action" in r.output
        saved = json.loads((tmp_path / head / "config.json").read_text())
        assert saved["config"]["head"] == head and saved["config"]["horizon"] == 8
        assert len(saved["data"]["train_episodes"]) + len(saved["data"]["val_episodes"]) == 2  # the labeled ones
        doc = _evaluate(cli, tmp_path / f"eval-{head}", "--policy", "s2a", "--policy-run", root / "pol",
                        "--skill2action", tmp_path / head, *(("--decoding", "topk", "--samples", "3") * (head == "fc")))
        assert doc[0]["method"] == "s2a" and doc[0]["control_hz"] > 0
    cli("train-skill2action", "--store", store, "--out", tmp_path / "pol-in", "--inputs", "policy", "--policy-run",
        root / "pol", "--preset", "tiny", "--steps", "2", "--device", "cpu", "--skills", mw["skills"])
    assert json.loads((tmp_path / "pol-in" / "config.json").read_text())["data"]["policy"] == str(root / "pol")
    r = cli("train-skill2action", "--store", store, "--out", tmp_path / "x", "--inputs", "policy", "--preset", "tiny",
            "--steps", "2", "--skills", mw["skills"], ok=False)
    assert r.exit_code != 0 and "--policy-run" in r.output


# --- the pipeline: options, validation, the table ------------------------------------------------------


def _demo_doc(tmp_path):
    doc = yaml.safe_load((BUILTIN_DIR / "demo.yaml").read_text())
    doc["store"], doc["runs"] = str(tmp_path / "s.zarr"), str(tmp_path / "runs")
    return doc


def test_new_stage_options_change_the_fingerprint_and_bad_values_are_rejected(tmp_path):
    doc = _demo_doc(tmp_path)
    doc["stages"]["train-skill2action"] = {"preset": "tiny", "steps": 5}
    doc["stages"]["train-idm"] = {"preset": "tiny", "steps": 5}
    base = PipelineRun(validate(json.loads(json.dumps(doc)), "x")).fingerprints()
    for stage, key, value, bad in (("train-tokenizer", "target", "pixels", "depth"),
                                   ("train-tokenizer", "pixel_input", "delta", "diff"),
                                   ("train-tokenizer", "codebook", 256, 100),
                                   ("train-skill2action", "head", "fc", "mlp"),
                                   ("train-skill2action", "inputs", "policy", "flow"),
                                   ("train-skill2action", "steps", 6, 0),
                                   ("train-idm", "inputs", "frames", "flow"),
                                   ("train-idm", "steps", 6, -1),
                                   ("evaluate", "samples", 4, 0),
                                   ("evaluate", "visited", 4, -1),
                                   ("evaluate", "temporal_ensemble", True, "yes")):
        changed = json.loads(json.dumps(doc))
        changed["stages"][stage][key] = value
        prints = PipelineRun(validate(changed, "x")).fingerprints()
        assert prints[stage] != base[stage] and prints["evaluate"] != base["evaluate"]
        assert prints["ingest"] == base["ingest"]
        changed["stages"][stage][key] = bad
        with pytest.raises(ConfigError, match=key):
            validate(changed, "x")
    for policy in ("s2a", "pixels"):
        ok = json.loads(json.dumps(doc))
        ok["stages"]["evaluate"]["policies"] = [policy]
        validate(ok, "x")
    abl = json.loads(json.dumps(doc))
    abl["ablations"] = "paper"
    assert PipelineRun(validate(abl, "x")).fingerprints() == base  # the variants are no stage of the pipeline


def _write(tmp_path, doc):
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("ablation, message", [
    ({"name": "x", "policy": "s2a", "set": ["store=other.zarr"]}, "shares the pipeline's store"),
    ({"name": "x", "policy": "s2a", "set": ["sources.0.options.episodes=3"]}, "shares the pipeline's sources"),
    ({"name": "x", "policy": "s2a"}, "needs the stage.*train-skill2action"),
    ({"name": "x", "policy": "pixels", "set": ["train-idm.steps=3"]}, "needs train-tokenizer.target=pixels"),
    ({"name": "x", "policy": "sof", "set": ["train-tokenizer.target=pixels"]}, "reads flow skills"),
    ({"name": "x", "policy": "sof", "set": ["flow.preset=slow"]}, r"ablation 'x'.*stages\.flow\.preset.*allowed"),
    ({"name": "x", "policy": "dagger"}, r"ablations"),
    ({"name": "x y", "policy": "sof"}, r"ablations"),
    ({"name": "x", "policy": "sof", "set": ["flow.preset"]}, r"ablations"),
])
def test_bad_ablations_are_rejected_when_the_file_is_loaded(tmp_path, ablation, message):
    doc = _demo_doc(tmp_path)
    doc["ablations"] = [ablation]
    with pytest.raises(ConfigError, match=message):
        load_pipeline(_write(tmp_path, doc))


def test_paper_ablations_expand_for_the_pipeline(tmp_path):
    from sofdata.pipeline.ablations import variant_specs

    doc = _demo_doc(tmp_path)
    doc["ablations"] = "paper"
    spec = load_pipeline(_write(tmp_path, doc))
    variants = {a["name"]: (a, v) for a, v in variant_specs(spec)}
    assert list(variants) == ["pixels", "pixels-delta", "s2a-fc", "s2a-transformer", "flow-dis-ultrafast",
                              "flow-farneback"]
    assert "pixel_input" not in variants["pixels"][1]["stages"]["train-tokenizer"]  # the paper's: future frames
    assert variants["pixels-delta"][1]["stages"]["train-tokenizer"]["pixel_input"] == "delta"
    f2a = doc["stages"]["train-flow2action"]
    idm = variants["pixels"][1]["stages"]["train-idm"]
    assert idm["steps"] == f2a["steps"] and idm["preset"] == f2a["preset"]  # Flow2Action's training budget
    assert variants["s2a-fc"][1]["stages"]["train-skill2action"]["head"] == "fc"
    assert variants["flow-farneback"][1]["stages"]["flow"]["estimator"] == "farneback"
    for a, v in variants.values():
        assert v["stages"]["evaluate"]["policies"] == [a["policy"]] and v["store"] == spec["store"]
        assert v["runs"] == str(tmp_path / "runs" / "ablations" / a["name"])
        assert v["stages"]["train-bc"] == doc["stages"]["train-bc"]  # BC is untouched
    from sofdata.pipeline.ablations import ablation_status

    status = {s.stage: s.state for s in ablation_status(PipelineRun(spec))}
    assert set(status.values()) == {"missing"} and "pixels/train-idm" in status and "pixels/flow" not in status
    assert [k for k in status if k.startswith("s2a-fc/")] == [
        f"s2a-fc/{s}" for s in ("ingest", "flow", "train-tokenizer", "tokenize", "train-policy", "train-skill2action",
                                "evaluate")]
    doc["ablations"] = [{"name": "a", "policy": "sof"}, {"name": "a", "policy": "bc"}]
    with pytest.raises(ConfigError, match="used twice: a"):
        load_pipeline(_write(tmp_path, doc))


def _tiny_metaworld_doc(tmp_path):
    """The demo pipeline at the smallest size that runs: one task, 3 episodes (2 labeled), 2 steps a stage."""
    pytest.importorskip("metaworld")
    doc = _demo_doc(tmp_path)
    doc["sources"][0]["options"].update({"tasks": ["handle-press"], "episodes": 3, "labeled": 2})
    for stage in ("train-tokenizer", "train-policy", "train-flow2action", "train-bc"):
        doc["stages"][stage]["steps"] = 2
    doc["stages"]["train-tokenizer"]["horizon"] = 8
    doc["stages"]["flow"]["preset"] = "fast"
    doc["stages"]["evaluate"].update({"episodes": 1, "max_steps": 8, "videos": 0, "offline": False})
    return doc


@pytest.mark.slow
def test_ablation_table_through_the_pipeline(tmp_path, cli):
    """One `sofdata run` writes the table with every row; a rerun runs nothing; shared stages are not rerun."""
    doc = _tiny_metaworld_doc(tmp_path)
    doc["ablations"] = "paper"
    pipe = _write(tmp_path, doc)
    r = cli("run", pipe)
    table = json.loads((tmp_path / "runs" / "ablations.json").read_text())
    rows = {(row["variant"], row["policy"]): row for row in table["rows"]}
    assert list(rows) == [("pipeline", "sof"), ("pipeline", "bc"), ("pixels", "pixels"), ("pixels-delta", "pixels"),
                          ("s2a-fc", "s2a"),
                          ("s2a-transformer", "s2a"), ("flow-dis-medium", "sof"), ("flow-dis-ultrafast", "sof"),
                          ("flow-farneback", "sof")]
    for row in rows.values():
        assert row["error"] is None and 0 <= row["overall"] <= 1 and list(row["tasks"]) == ["handle-press"]
    # Skill2Action reads the pipeline's tokenizer, tokens and skill policy: only its own stage and evaluate ran
    s2a = rows[("s2a-fc", "s2a")]
    assert s2a["shared"] == ["ingest", "flow", "train-tokenizer", "tokenize", "train-policy"]
    assert s2a["trained"] == ["train-skill2action", "evaluate"]
    assert not (tmp_path / "runs" / "ablations" / "s2a-fc" / "policy").exists()
    # the pixel variant needs no flow; a flow variant shares only the store's episodes
    assert rows[("pixels", "pixels")]["trained"] == ["train-tokenizer", "tokenize", "train-policy", "train-idm",
                                                     "evaluate"]
    assert rows[("flow-farneback", "sof")]["shared"] == ["ingest"]
    flows = {v.name for v in sofdata.open_store(tmp_path / "s.zarr").product_versions("flow")}
    assert len(flows) == 4  # dis-fast (the pipeline's), dis-medium, dis-ultrafast, farneback
    md = (tmp_path / "runs" / "ablations.md").read_text()
    assert "| s2a-fc | s2a |" in md and "0.15 (Flow2Action 0.49)" in md and "ablation table:" in r.output
    status = {row["stage"]: row for row in json.loads(cli("status", pipe, "--json").output)}
    assert status["s2a-fc/train-policy"]["summary"] == {"shared": "with the pipeline"}
    assert {row["state"] for row in status.values()} == {"done"} and "pixels/train-idm" in status
    r = cli("run", pipe)
    assert "running" not in r.output and r.output.count("up to date, skipped") >= 8


def test_bc_pseudo_label_reads_flow2actions_labeler_and_is_validated(tmp_path):
    """train-bc pseudo_label (VPT's recipe) needs Flow2Action's pseudo_label; it then goes stale with Flow2Action
    (whose labeler it reads), and a variant with it runs Flow2Action's chain (shared with the pipeline)."""
    from sofdata.pipeline.ablations import ablation_status

    doc = _demo_doc(tmp_path)
    doc["stages"]["train-bc"]["pseudo_label"] = True
    with pytest.raises(ConfigError, match="train-bc.pseudo_label reads the labeler of train-flow2action; set "
                                          "stages.train-flow2action.pseudo_label: true"):
        validate(json.loads(json.dumps(doc)), "x")
    doc["stages"]["train-bc"]["pseudo_label"] = "yes"
    with pytest.raises(ConfigError, match="pseudo_label"):
        validate(json.loads(json.dumps(doc)), "x")
    doc["stages"]["train-bc"].pop("pseudo_label")
    doc["stages"]["train-flow2action"]["pseudo_label"] = True

    def prints(bc_pl: bool, f2a_steps: int) -> dict[str, str]:
        d = json.loads(json.dumps(doc))
        d["stages"]["train-bc"]["pseudo_label"] = bc_pl
        d["stages"]["train-flow2action"]["steps"] = f2a_steps
        return PipelineRun(validate(d, "x")).fingerprints()

    plain, pl = prints(False, 5), prints(True, 5)
    assert pl["train-bc"] != plain["train-bc"] and pl["evaluate"] != plain["evaluate"]
    assert prints(False, 6)["train-bc"] == plain["train-bc"]  # the paper's BC does not read Flow2Action
    assert prints(True, 6)["train-bc"] != pl["train-bc"]  # BC with pseudo-labels reads its labeler
    doc["ablations"] = [{"name": "bc-pl", "policy": "bc", "set": ["train-bc.pseudo_label=true"]},
                        {"name": "bc-wide", "policy": "bc", "set": ["train-bc.dim=64"]}]
    status = [s.stage for s in ablation_status(PipelineRun(load_pipeline(_write(tmp_path, doc))))]
    assert [s for s in status if s.startswith("bc-pl/")] == [
        f"bc-pl/{s}" for s in ("ingest", "flow", "train-tokenizer", "tokenize", "train-policy", "train-flow2action",
                               "train-bc", "evaluate")]
    assert [s for s in status if s.startswith("bc-wide/")] == ["bc-wide/ingest", "bc-wide/train-bc", "bc-wide/evaluate"]


def test_bc_pseudo_label_variant_through_the_pipeline(tmp_path, cli):
    """The VPT row: a variant whose BC also learns from the action-free videos, labeled by the pipeline's own
    Flow2Action labeler; only BC and its evaluation run, the paper's BC row stays as it was."""
    doc = _tiny_metaworld_doc(tmp_path)
    doc["stages"]["train-flow2action"]["pseudo_label"] = True
    doc["ablations"] = [{"name": "bc-pl", "policy": "bc", "set": ["train-bc.pseudo_label=true"]}]
    cli("run", _write(tmp_path, doc))
    rows = {(r["variant"], r["policy"]): r for r in json.loads((tmp_path / "runs" / "ablations.json").read_text())["rows"]}
    assert list(rows) == [("pipeline", "sof"), ("pipeline", "bc"), ("bc-pl", "bc")]
    row = rows[("bc-pl", "bc")]
    assert row["error"] is None and 0 <= row["overall"] <= 1 and row["trained"] == ["train-bc", "evaluate"]
    assert row["shared"] == ["ingest", "flow", "train-tokenizer", "tokenize", "train-policy", "train-flow2action"]
    vpt = json.loads((tmp_path / "runs" / "ablations" / "bc-pl" / "bc" / "report.json").read_text())
    lineage = json.loads((tmp_path / "runs" / "ablations" / "bc-pl" / "bc" / "config.json").read_text())["data"]
    assert vpt["pseudo_labeled_episodes"] == 1 and lineage["pseudo_labeler"] == str(tmp_path / "runs" / "flow2action"
                                                                                    / "labeler")
    base = json.loads((tmp_path / "runs" / "bc" / "report.json").read_text())
    assert "pseudo_labeled_episodes" not in base and vpt["train_samples"] > base["train_samples"]
