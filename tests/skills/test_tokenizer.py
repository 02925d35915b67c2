import json

import numpy as np
import pytest
import torch
from synthetic import pattern_store

import sofdata
from sofdata.skills.model import SkillTokenizer, preset
from sofdata.skills.report import code_embeddings, kmeans, purity
from sofdata.skills.segments import load_segments, split_episodes
from sofdata.skills.tokenize import decode_plan
from sofdata.skills.train import load_tokenizer, train_tokenizer

TINY = {"horizon": 16, "batch": 32}


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    pattern_store(root / "s.zarr")
    return root


@pytest.mark.parametrize("horizon, downsample", [(32, 4), (16, 4), (16, 2), (8, 8)])
def test_shapes_and_fsq_roundtrip(horizon, downsample):
    cfg = preset("tiny", horizon=horizon, downsample=downsample)
    model = SkillTokenizer(cfg).eval()
    flow = torch.randn(3, horizon, 2, cfg.resolution, cfg.resolution)
    image = torch.rand(3, 3, cfg.image_size, cfg.image_size) * 255
    recon, idx = model(flow, image)
    assert recon.shape == flow.shape
    assert idx.shape == (3, horizon // downsample) and idx.min() >= 0 and idx.max() < cfg.vocab_size == 1000
    codes, idx2 = model.encode(flow)
    torch.testing.assert_close(model.codes_from_indices(idx2), codes)
    torch.testing.assert_close(model.decode_indices(idx2, image), recon)
    # the decoder uses the first frame: another image changes the reconstruction
    assert not torch.equal(model.decode(codes, torch.zeros_like(image)), recon)


def _tiny_decoder(causal: bool, batch: int):
    """A seeded 16-step tiny tokenizer (4 codes), random first frames and codes for ``batch`` plans."""
    torch.manual_seed(0)
    cfg = preset("tiny", horizon=16, downsample=4, causal_decode=causal)
    model = SkillTokenizer(cfg).eval()
    image = torch.rand(batch, 3, cfg.image_size, cfg.image_size) * 255
    return cfg, model, image, torch.randint(0, cfg.vocab_size, (batch, 4))


@pytest.mark.parametrize("causal", [True, False])
def test_causal_decode_keeps_a_plans_start_from_its_last_codes(causal):
    cfg, model, image, idx = _tiny_decoder(causal, 2)
    later = idx.clone()
    later[:, 2:] = (idx[:, 2:] + 17) % cfg.vocab_size  # other codes for steps 8..15
    with torch.no_grad():
        a, b = model.decode_indices(idx, image), model.decode_indices(later, image)
    start_same = torch.allclose(a[:, :8], b[:, :8], atol=1e-6)
    assert start_same == causal  # causal: steps 0..7 read codes 0 and 1 only; full: every code
    assert not torch.allclose(a[:, 8:], b[:, 8:])


@pytest.mark.parametrize("causal", [True, False])
def test_decoding_a_plans_first_steps_alone_gives_them_as_in_the_whole_plan(causal):
    cfg, model, image, idx = _tiny_decoder(causal, 3)
    with torch.no_grad():
        whole = model.decode_indices(idx, image)
        for steps in (1, 5, 8, 16):
            head = model.decode_indices(idx, image, steps)
            assert head.shape == (3, steps, 2, cfg.resolution, cfg.resolution)
            torch.testing.assert_close(head, whole[:, :steps], rtol=1e-5, atol=1e-6)
    plan = decode_plan(model, idx.numpy(), np.zeros((3, 20, 20, 3), np.uint8), steps=6)
    assert plan.shape == (3, 6, cfg.resolution, cfg.resolution, 2)
    for bad in (0, 17):
        with pytest.raises(ValueError, match="1..16"):
            model.decode_indices(idx, image, bad)


def test_segments_pad_and_mark_episode_end(syn):
    data = load_segments(sofdata.open_store(syn / "s.zarr"), "synthetic", 16, 32)
    last = np.flatnonzero(data.samples[:, 0] == 0)[-1]  # final start of the first episode
    flow, valid, images = data.batch(np.array([last]), 16)
    assert valid[0, 0] and not valid[0, 1:].any()
    np.testing.assert_array_equal(flow[0, 1], flow[0, 0])  # padded by repeating the last field
    assert images.shape == (1, 3, 32, 32)


def test_split_is_seeded_and_keeps_both_sides(syn):
    eps = sofdata.open_store(syn / "s.zarr").episodes()
    train, val = split_episodes(eps, 0.1, seed=3)
    assert split_episodes(eps, 0.1, seed=3) == (train, val)
    assert set(train).isdisjoint(val) and len(train) + len(val) == len(eps)
    assert {e.split("-")[0] for e in val} == {"right", "left", "down", "up"}  # one per task
    assert split_episodes(eps[:2], 0.1, 0)[1] or split_episodes(eps[:2], 0.1, 0)[0]


def test_split_does_not_depend_on_the_folder_of_the_files(tmp_path, cli):
    """File sources put a hash of the absolute path in episode ids; the split ignores it, so the same
    videos copied to another folder give the same training and validation episodes, in the same order."""
    from fixtures import gradient_frames, write_video

    from sofdata.sources.base import portable_id

    for folder in ("here", "elsewhere/deeper"):
        (tmp_path / folder).mkdir(parents=True)
        for k in range(12):
            write_video(tmp_path / folder / f"clip{k:02d}.mkv", gradient_frames(3, seed=k), fps=10)
        cli("ingest", "video", tmp_path / folder, "--store", tmp_path / f"{folder.replace('/', '_')}.zarr",
            "--language", "wave")
    splits, ids = [], []
    for name in ("here", "elsewhere_deeper"):
        eps = sofdata.open_store(tmp_path / f"{name}.zarr").episodes()
        ids.append({e.id for e in eps})
        split = split_episodes(eps, 0.25, seed=1)
        by_id = {e.id: e for e in eps}
        splits.append(tuple([portable_id(i, by_id[i].meta["source"]) for i in side] for side in split))
    assert ids[0].isdisjoint(ids[1])  # the ids themselves differ (the path hash keeps files apart)...
    assert splits[0] == splits[1]  # ...the split does not
    train, val = splits[0]
    assert len(val) == 3 and sorted(train + val) == [f"clip{k:02d}" for k in range(12)]
    assert train == sorted(train) and val == sorted(val)


def test_splits_of_a_subset_are_nested():
    """Models trained with one seed on all episodes (10% held out) and on the labeled third (20%) hold out nested
    sets, so some labeled episodes are held out from both (what the offline decomposition scores)."""

    class Ep:
        def __init__(self, i: str, task: str) -> None:
            self.id, self.task, self.language, self.meta = i, task, "", {}

    full = [Ep(f"{t}-{k:03d}", t) for t in ("a", "b", "c") for k in range(30)]
    labeled = [e for e in full if int(e.id[-3:]) % 3 == 0]
    lab_ids = {e.id for e in labeled}
    both = 0
    for seed in range(8):
        pol_val = set(split_episodes(full, 0.1, seed)[1]) & lab_ids
        f2a_val = set(split_episodes(labeled, 0.2, seed)[1])
        assert pol_val <= f2a_val or f2a_val <= pol_val
        both += len(pol_val & f2a_val)
        # a key per episode: adding another task's episodes changes nothing
        assert split_episodes(full[:30], 0.1, seed) == tuple(
            [i for i in side if i.startswith("a")] for side in split_episodes(full, 0.1, seed))
    assert both >= 8


def test_training_decreases_loss_and_separates_patterns(syn, cli):
    run = syn / "tok"
    cli("train-tokenizer", "--store", syn / "s.zarr", "--out", run, "--preset", "tiny", "--horizon", "16",
        "--steps", "200", "--seed", "0")
    rows = list(__import__("csv").DictReader(open(run / "metrics.csv")))
    assert float(rows[-1]["train_l1_px"]) < 0.75 * float(rows[0]["train_l1_px"])
    report = json.loads((run / "report.json").read_text())
    assert report["val_l1_px"] < report["val_zero_l1_px"]
    assert (run / "curves.png").stat().st_size > 5000
    cli("tokenize", "--store", syn / "s.zarr", "--tokenizer", run)
    st = sofdata.open_store(syn / "s.zarr")
    codes, truth = [], []
    for ep in st.episodes():
        c, starts = ep.skills()
        assert c.dtype == np.int16 and c.shape == (len(starts), 4) and c.min() >= 0 and c.max() < 1000
        assert len(starts) == ep.num_frames - 1
        codes.append(c)
        truth += [ep.task] * len(c)
    model, _ = load_tokenizer(run)
    emb = code_embeddings(model, np.concatenate(codes))
    assert purity(kmeans(emb, 4), np.array(truth)) >= 0.7
    r = cli("tokenize", "--store", syn / "s.zarr", "--tokenizer", run)
    assert "0 episode(s) encoded" in r.output
    lineage = st.episodes()[0].product_lineage("skills", st.resolve_product("skills", None))
    assert lineage["flow"] == "synthetic" and len(lineage["tokenizer_sha256"]) == 64
    out = syn / "report"
    cli("skills", "report", "--store", syn / "s.zarr", "--out", out, "--groups", "4")
    assert (out / "gallery.png").stat().st_size > 1000 and (out / "codebook_usage.png").exists()
    ep = st.episodes()[0]
    plan = decode_plan(model, ep.skills()[0][:2], ep.frames(0, 2))
    assert plan.shape == (2, 16, 16, 16, 2) and np.isfinite(plan).all()


def test_codebook_option_sets_the_fsq_levels_through_tokens_and_policy(tmp_path, cli):
    from sofdata.errors import ConfigError
    from sofdata.skills.model import TokenizerConfig, codebook_levels

    assert codebook_levels(1024) == TokenizerConfig().fsq_levels == (8, 5, 5, 5)  # the paper's, the default
    with pytest.raises(ConfigError, match="codebook 100"):
        codebook_levels(100)
    store, run = tmp_path / "s.zarr", tmp_path / "tok"
    pattern_store(store, episodes_per_pattern=1, t=24)
    cli("train-tokenizer", "--store", store, "--out", run, "--preset", "tiny", "--horizon", "8", "--steps", "3",
        "--codebook", "16")
    assert json.loads((run / "config.json").read_text())["config"]["fsq_levels"] == [5, 3]
    assert json.loads((run / "report.json").read_text())["vocab_size"] == 15
    cli("tokenize", "--store", store, "--tokenizer", run)
    st = sofdata.open_store(store)
    codes = np.concatenate([ep.skills()[0] for ep in st.episodes()])
    assert codes.max() < 15 and len(np.unique(codes)) > 1
    assert st.product_version("skills", st.resolve_product("skills", None)).record["vocab_size"] == 15
    cli("train-policy", "--store", store, "--out", tmp_path / "pol", "--preset", "tiny", "--steps", "2")
    assert json.loads((tmp_path / "pol" / "config.json").read_text())["config"]["vocab_size"] == 15
    r = cli("train-tokenizer", "--store", store, "--out", tmp_path / "bad", "--preset", "tiny", "--steps", "1",
            "--codebook", "100", ok=False)
    assert r.exit_code != 0 and "codebook 100" in r.output


def test_resume_equals_uninterrupted(syn):
    cfg = preset("tiny", **TINY)
    full = train_tokenizer(syn / "s.zarr", syn / "full", cfg, steps=30, seed=1)
    train_tokenizer(syn / "s.zarr", syn / "part", cfg, steps=30, seed=1, stop_after=15)
    resumed = train_tokenizer(syn / "s.zarr", syn / "part", cfg, steps=30, seed=1, resume=True)
    assert resumed.report["resumed_from"] == 15 and full.step == resumed.step == 30
    a = torch.load(syn / "full" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(syn / "part" / "checkpoint.pt", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    with pytest.raises(sofdata.SofdataError, match="--resume"):
        train_tokenizer(syn / "s.zarr", syn / "full", cfg, steps=30)


def test_a_collapsed_codebook_is_said_in_the_report_and_the_cli(tmp_path, cli):
    """Flow that is zero everywhere: every segment looks alike, one code is used, reconstructions are zero flow.
    The run still finishes (it is a result), and says so instead of handing on silent garbage."""
    from sofdata.train.trainer import codebook_warnings, perplexity

    # two tokens per segment, each position its own constant code: code perplexity 2, yet one skill for all
    same = perplexity(np.tile([[3, 7]], (50, 1)), 16)
    assert same["perplexity"] == pytest.approx(2.0) and same["skill_perplexity"] == pytest.approx(1.0)
    assert same["code_usage"] == pytest.approx(2 / 16)
    assert perplexity(np.array([[0, 1], [1, 0], [0, 0], [1, 1]]), 2)["skill_perplexity"] == pytest.approx(4.0)
    assert codebook_warnings({"val_skill_perplexity": 240.0, "val_l1_px": 0.005, "val_zero_l1_px": 0.008}, "l1_px",
                             "zero_l1_px", "zero flow", "px") == []
    store = sofdata.create_store(tmp_path / "z.zarr")
    store.register_product("flow", "still", {"estimator": {"name": "synthetic"}, "config_hash": "x"})
    rng = np.random.default_rng(0)
    for k in range(3):
        with store.episode_writer(f"still-{k}", {"task": "still", "source": "synthetic"}) as w:
            w.append_frames(rng.integers(0, 255, (20, 16, 16, 3), dtype=np.uint8), np.arange(20) / 10.0)
            w.commit()
        with store.product_writer(f"still-{k}", "flow", "still") as pw:
            pw.append("flow", np.zeros((19, 16, 16, 2), np.float16))
            pw.write("index", np.stack([np.arange(19), np.arange(1, 20)], 1).astype(np.int32))
            pw.commit({"kind": "flow", "version": "still"})
    r = cli("train-tokenizer", "--store", store.root, "--out", tmp_path / "tok", "--preset", "tiny", "--horizon", "8",
            "--steps", "3")
    report = json.loads((tmp_path / "tok" / "report.json").read_text())
    assert report["val_skill_perplexity"] < 2 and any("collapsed" in w for w in report["warnings"])
    assert any("no better than zero flow" in w for w in report["warnings"])
    assert "WARNING" in r.output and "collapsed" in r.output
