import json
from pathlib import Path

import pytest
import yaml

from sofdata.errors import ConfigError, SofdataError
from sofdata.pipeline.spec import BUILTIN_DIR, apply_override, load_pipeline, validate


@pytest.mark.parametrize("path", sorted(BUILTIN_DIR.glob("*.yaml")), ids=lambda p: p.stem)
def test_shipped_pipelines_validate(path):
    spec = load_pipeline(path)
    assert spec["name"] == path.stem
    assert {"metaworld-mt9", "libero-goal", "bridge", "rosbag", "demo"} <= {p.stem for p in BUILTIN_DIR.glob("*.yaml")}


def test_invalid_pipeline_names_key_and_allowed_values(tmp_path):
    doc = yaml.safe_load((BUILTIN_DIR / "demo.yaml").read_text())
    doc["stages"]["flow"]["estimator"] = "raft"
    with pytest.raises(ConfigError, match=r"stages\.flow\.estimator.*allowed: dis, farneback, neuflow, auto"):
        validate(doc, "x.yaml")
    doc["stages"]["flow"] = {"estimatr": "dis"}
    with pytest.raises(ConfigError, match=r"stages\.flow.*allowed keys: .*estimator"):
        validate(doc, "x.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_pipeline(bad)


def test_training_stages_share_their_common_keys_and_reject_others():
    doc = yaml.safe_load((BUILTIN_DIR / "demo.yaml").read_text())
    # the shared keys (steps, seed, device, precision) and the frame models' shift come from one definition
    doc["stages"]["train-policy"] = {"steps": 5, "seed": 1, "device": "cpu", "precision": "fp32", "shift": 2,
                                     "lead_tokens": 2}
    doc["stages"]["train-bc"] = {"steps": 5, "shift": 2}
    doc["stages"]["train-flow2action"] = {"steps": 5, "shift": 1, "plan_steps": 8}
    validate(doc, "x.yaml")
    doc["stages"]["train-bc"] = {"steps": 5, "lead_tokens": 2}  # a skill-policy option, not BC's
    with pytest.raises(ConfigError, match=r"stages\.train-bc: .*'lead_tokens' was unexpected.*"
                                          r"allowed keys: device, dim, embodiment, precision, preset, pseudo_label, seed, shift, steps, vision_width$"):
        validate(doc, "x.yaml")
    doc["stages"]["train-bc"] = {"steps": 0}  # the shared definition's bounds still apply
    with pytest.raises(ConfigError, match=r"stages\.train-bc\.steps: 0 is less than the minimum"):
        validate(doc, "x.yaml")
    doc["stages"]["train-bc"] = {}
    doc["stages"]["train-tokenizer"] = {"shift": 1}  # the tokenizer reads flow: no frame augmentation
    with pytest.raises(ConfigError, match=r"train-tokenizer: .*allowed keys: .*resolution, seed, steps"):
        validate(doc, "x.yaml")


def test_overrides():
    doc = {"stages": {"flow": {"estimator": "neuflow"}}, "sources": [{"kind": "libero", "paths": ["a"]}]}
    apply_override(doc, "flow.estimator=dis")
    apply_override(doc, "sources.0.paths=[/x, /y]")
    apply_override(doc, "train-policy.steps=5")
    assert doc["stages"]["flow"]["estimator"] == "dis"
    assert doc["sources"][0]["paths"] == ["/x", "/y"]
    assert doc["stages"]["train-policy"]["steps"] == 5
    with pytest.raises(ConfigError, match="key.path=value"):
        apply_override(doc, "nonsense")


def _tiny_pipeline(tmp_path: Path) -> Path:
    from fixtures import write_libero

    data = tmp_path / "data"
    data.mkdir()
    write_libero(data / "open_the_drawer_demo.hdf5", {i: 12 for i in range(4)}, h=32, w=32)
    spec = {
        "name": "tiny", "store": str(tmp_path / "s.zarr"), "runs": str(tmp_path / "runs"),
        "sources": [{"kind": "libero", "paths": [str(data)]}],
        "stages": {"flow": {"estimator": "dis", "preset": "fast"},
                   "train-tokenizer": {"preset": "tiny", "steps": 4, "horizon": 8},
                   "tokenize": {"stride": 2}},
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def test_run_twice_then_change_one_option(tmp_path, cli):
    pipe = _tiny_pipeline(tmp_path)
    r = cli("status", pipe, "--json")
    assert {row["stage"]: row["state"] for row in json.loads(r.output)} == {
        "ingest": "missing", "flow": "missing", "train-tokenizer": "missing", "tokenize": "missing"}
    r = cli("run", pipe)
    assert r.output.count("running") == 4
    r = cli("run", pipe)
    assert r.output.count("up to date, skipped") == 4 and "running" not in r.output
    states = {row["stage"]: row["state"] for row in json.loads(cli("status", pipe, "--json").output)}
    assert set(states.values()) == {"done"}
    r = cli("run", pipe, "--set", "train-tokenizer.steps=6")
    assert "[ingest] up to date" in r.output and "[flow] up to date" in r.output
    assert "[train-tokenizer] running" in r.output and "[tokenize] running" in r.output
    states = {row["stage"]: row["state"] for row in json.loads(cli("status", pipe, "--json").output)}
    assert states["train-tokenizer"] == "stale"  # the file still says 4 steps
    r = cli("status", tmp_path / "s.zarr", "--json")
    rows = {row["stage"]: row for row in json.loads(r.output)}
    assert rows["ingest"]["summary"]["episodes"] == 4 and rows["flow:dis-fast"]["state"] == "done"


def test_new_source_file_adds_only_its_episodes(tmp_path, cli):
    from fixtures import write_libero

    pipe = _tiny_pipeline(tmp_path)
    cli("run", pipe, "--until", "flow")
    write_libero(tmp_path / "data" / "close_it_demo.hdf5", {0: 12}, h=32, w=32)
    r = cli("run", pipe, "--until", "flow")
    assert "[ingest] running" in r.output and "[flow] running" in r.output
    state = json.loads((tmp_path / "runs" / "pipeline-state.json").read_text())
    assert state["ingest"]["summary"] == {"written": 1, "already_present": 4}
    assert state["flow"]["summary"]["computed"] == 1 and state["flow"]["summary"]["skipped"] == 4


def test_failing_stage_is_named_and_resumed(tmp_path, cli):
    pipe = _tiny_pipeline(tmp_path)
    r = cli("run", pipe, "--set", "train-tokenizer.horizon=7", ok=False)
    assert r.exit_code == 1 and "stage 'train-tokenizer' failed" in r.output
    r = cli("run", pipe)
    assert "[flow] up to date" in r.output and "[train-tokenizer] running" in r.output


def test_demo_small_end_to_end_with_report(tmp_path, cli):
    pytest.importorskip("metaworld")
    sets = ["sources.0.options.tasks=[handle-press]", "sources.0.options.episodes=3", "sources.0.options.labeled=2",
            "train-tokenizer.steps=10", "train-policy.steps=10", "train-flow2action.steps=10", "train-bc.steps=10",
            "evaluate.episodes=1", "evaluate.max_steps=30", "evaluate.videos=0"]
    args = ["demo", "--out", tmp_path / "demo"]
    for s in sets:
        args += ["--set", s]
    r = cli(*args)
    assert "demo finished in" in r.output
    report = (tmp_path / "demo" / "REPORT.md").read_text()
    assert "| sof |" in report and "| bc |" in report and "handle-press" in report
    assert "(c) Flow2Action on policy tokens (topk)" in report and "| BC |" in report  # the offline decomposition
    for pic in ("flow.png", "curves-tokenizer.png", "curves-policy.png", "skills/gallery.png"):
        assert (tmp_path / "demo" / "report" / pic).stat().st_size > 1000
    r = cli(*args)
    assert r.output.count("up to date, skipped") == 8


def test_written_metadata_matches_schemas(tmp_path, cli):
    import jsonschema

    import sofdata
    from sofdata.store.schemas import load_schema

    pipe = _tiny_pipeline(tmp_path)
    cli("run", pipe)
    st = sofdata.open_store(tmp_path / "s.zarr")
    ep = st.episodes()[0]
    jsonschema.validate(ep.product_lineage("flow", "dis-fast"), load_schema("flow-lineage"))
    jsonschema.validate(ep.product_lineage("skills", st.resolve_product("skills", None)), load_schema("skills-lineage"))
    for rec in (tmp_path / "s.zarr" / "sources").glob("*.json"):
        jsonschema.validate(json.loads(rec.read_text()), load_schema("source-record"))


def test_seed_aggregate_mean_and_standard_error(tmp_path):
    from sofdata.eval.seeds import aggregate, to_markdown

    files = []
    for seed, (a, b) in enumerate([(0.6, 1.0), (0.8, 0.8), (1.0, 0.6)]):
        rows = [{"method": "sof", "overall": (a + b) / 2,
                 "tasks": {"door-open": {"success_rate": a}, "handle-press": {"success_rate": b}}}]
        files.append(tmp_path / f"r{seed}.json")
        files[-1].write_text(json.dumps(rows))
    (res,) = aggregate(files, [0, 1, 2])
    assert res.task("door-open") == pytest.approx((0.8, 0.2 / 3**0.5))  # sample std 0.2 over 3 seeds
    assert res.overall == pytest.approx((0.8, 0.0))
    md = to_markdown([res])
    assert "| sof (3 seeds) | 0.80 ± 0.12 | 0.80 ± 0.12 | **0.80 ± 0.00** |" in md
    assert "| sof (paper) | 0.98 ± 0.03 | 0.69 ± 0.06 | — (other tasks) |" in md
    assert "Paper rows:" in md
    other = tmp_path / "robosuite.json"  # tasks the paper does not report: no paper rows, no line about them
    other.write_text(json.dumps([{"method": "sof", "overall": 0.5, "tasks": {"Panda/Lift": {"success_rate": 0.5}}}]))
    md_other = to_markdown(aggregate([other], [0]))
    assert "(paper)" not in md_other and "Paper rows" not in md_other
    files[2].write_text(json.dumps([{"method": "sof", "overall": 1.0, "tasks": {"door-open": {"success_rate": 1}}}]))
    with pytest.raises(SofdataError, match="handle-press missing"):
        aggregate(files, [0, 1, 2])


@pytest.mark.slow
def test_pipeline_seeds_train_evaluate_and_add_a_seed_incrementally(tmp_path, cli):
    pytest.importorskip("metaworld")
    sets = ["sources.0.options.tasks=[handle-press]", "sources.0.options.episodes=3", "sources.0.options.labeled=2",
            "train-tokenizer.steps=5", "train-policy.steps=3", "train-flow2action.steps=3", "train-bc.steps=3",
            "evaluate.episodes=1", "evaluate.max_steps=10", "evaluate.videos=0", "evaluate.offline=false",
            f"store={tmp_path / 's.zarr'}", f"runs={tmp_path / 'runs'}"]

    def run(seeds: str):
        args = ["run", "demo", "--set", f"seeds={seeds}"]
        for s in sets:
            args += ["--set", s]
        return cli(*args)

    r = run("[0, 1]")
    runs = tmp_path / "runs"
    for stage in ("policy", "flow2action", "bc"):
        assert sorted(p.name for p in (runs / stage).iterdir()) == ["seed-0", "seed-1"]
    ckpt = runs / "policy" / "seed-0" / "checkpoint.pt"
    first = {s: json.loads((runs / "eval" / f"seed-{s}" / "results.json").read_text()) for s in (0, 1)}
    combined = json.loads((runs / "eval" / "results.json").read_text())
    sof = next(m for m in combined if m["method"] == "sof")
    assert sof["seeds"] == [0, 1]
    assert sof["per_seed_overall"] == [next(m for m in first[s] if m["method"] == "sof")["overall"] for s in (0, 1)]
    assert "| sof (2 seeds) |" in (runs / "eval" / "results.md").read_text() and "| bc (paper) |" in r.output
    mtime = ckpt.stat().st_mtime_ns
    r = run("[0, 1, 2]")  # a third seed: seeds 0 and 1 are kept, only seed 2 trains and evaluates
    for stage in ("train-policy", "train-flow2action", "train-bc", "evaluate"):
        assert f"[{stage}] seed 0: up to date, skipped" in r.output and f"[{stage}] seed 2\n" in r.output
    assert "[train-tokenizer] up to date" in r.output
    assert ckpt.stat().st_mtime_ns == mtime
    sof = next(m for m in json.loads((runs / "eval" / "results.json").read_text()) if m["method"] == "sof")
    assert sof["seeds"] == [0, 1, 2] and len(sof["tasks"]["handle-press"]["per_seed"]) == 3
    r = run("[0, 1, 2]")
    assert "running" not in r.output


def test_seeded_training_stages_resume_per_seed(tmp_path, cli):
    pipe = _tiny_pipeline(tmp_path)
    spec = yaml.safe_load(pipe.read_text())
    spec["seeds"] = [3, 5]
    spec["stages"]["train-policy"] = {"preset": "tiny", "steps": 2}
    spec["stages"]["train-bc"] = {"preset": "tiny", "steps": 2}
    pipe.write_text(yaml.safe_dump(spec))
    cli("run", pipe)
    runs = tmp_path / "runs"
    assert sorted(p.name for p in (runs / "bc").iterdir()) == ["seed-3", "seed-5"]
    state = json.loads((runs / "pipeline-state.json").read_text())
    assert sorted(state["train-policy"]["seeds_done"]) == ["3", "5"]
    assert set(state["train-bc"]["summary"]["seeds"]) == {"3", "5"}
    kept = (runs / "bc" / "seed-3" / "checkpoint.pt").stat().st_mtime_ns
    r = cli("run", pipe, "--set", "seeds=[3, 5, 7]")
    assert "[train-bc] seed 3: up to date, skipped" in r.output and "[train-bc] seed 7\n" in r.output
    assert "[tokenize] up to date" in r.output
    assert (runs / "bc" / "seed-3" / "checkpoint.pt").stat().st_mtime_ns == kept
    r = cli("run", pipe, "--set", "seeds=[3, 5, 7]", "--set", "train-bc.steps=3")  # a changed option: every seed
    assert "[train-bc] seed 3\n" in r.output and "[train-policy] up to date, skipped" in r.output
    with pytest.raises(ConfigError, match="seeds"):
        load_pipeline(pipe, ["seeds=[1, 1]"])


def test_a_crash_inside_a_seeded_stage_leaves_it_not_done(tmp_path, cli, monkeypatch):
    import sofdata.policy.train as policy_train
    from sofdata.pipeline.runner import PipelineRun

    pipe = _tiny_pipeline(tmp_path)
    spec = yaml.safe_load(pipe.read_text())
    spec["seeds"] = [3, 5]
    spec["stages"]["train-bc"] = {"preset": "tiny", "steps": 2}
    pipe.write_text(yaml.safe_dump(spec))
    cli("run", pipe)
    real = policy_train.train_bc

    def dies_on_seed_5(*args, **kwargs):
        if kwargs["seed"] == 5:
            raise RuntimeError("killed mid-run")  # not a SofdataError: the run dies as on a crash
        return real(*args, **kwargs)

    monkeypatch.setattr(policy_train, "train_bc", dies_on_seed_5)
    changed = load_pipeline(pipe, ["train-bc.steps=3"])
    with pytest.raises(RuntimeError):
        PipelineRun(changed).run()
    state = json.loads((tmp_path / "runs" / "pipeline-state.json").read_text())
    assert state["train-bc"]["status"] == "running" and list(state["train-bc"]["seeds_done"]) == ["3"]
    monkeypatch.setattr(policy_train, "train_bc", real)
    # Back to the options that were done: seed 5's folder was replaced by the crashed run, so it trains again.
    r = cli("run", pipe)
    assert "[train-bc] running" in r.output and "[train-bc] seed 5\n" in r.output
    assert json.loads((tmp_path / "runs" / "pipeline-state.json").read_text())["train-bc"]["status"] == "done"


def test_workers_change_how_not_what_so_no_stage_goes_stale(tmp_path, cli):
    from sofdata.errors import ConfigError
    from sofdata.pipeline.spec import load_pipeline

    pipe = _tiny_pipeline(tmp_path)
    cli("run", pipe)
    r = cli("status", pipe, "--json", "--set", "workers=2")
    assert {row["state"] for row in json.loads(r.output)} == {"done"}
    from sofdata.pipeline.runner import PipelineRun

    spec = load_pipeline(pipe, ["evaluate.workers=3", "evaluate.episodes=2"])
    run = PipelineRun(spec)
    assert run.options("evaluate") == {"episodes": 2} and run.workers == 1
    r = cli("status", pipe, "--json", "--set", "tokenize.stride=1")
    assert {row["stage"]: row["state"] for row in json.loads(r.output)}["tokenize"] == "stale"  # the control
    with pytest.raises(ConfigError, match="workers"):
        load_pipeline(pipe, ["workers=0"])


def test_schema_presets_are_exactly_the_models_presets():
    """A preset the schema accepts but the model lacks would fail only when its stage runs, after hours."""
    from sofdata.pipeline.spec import load_schema
    from sofdata.policy.bc import BC_PRESETS
    from sofdata.policy.flow2action import F2A_PRESETS
    from sofdata.policy.idm import IDM_PRESETS
    from sofdata.policy.skill2action import S2A_PRESETS
    from sofdata.policy.skill_gpt import POLICY_PRESETS
    from sofdata.skills.model import PRESETS

    stages = load_schema("pipeline")["properties"]["stages"]["properties"]
    code = {"train-tokenizer": PRESETS, "train-policy": POLICY_PRESETS, "train-flow2action": F2A_PRESETS,
            "train-bc": BC_PRESETS, "train-skill2action": S2A_PRESETS, "train-idm": IDM_PRESETS}
    for stage, presets in code.items():
        assert set(stages[stage]["properties"]["preset"]["enum"]) == set(presets), stage


def test_a_stage_goes_stale_only_when_what_it_reads_changed(tmp_path):
    """BC reads only the ingested episodes: a new Flow2Action or tokenizer option leaves its runs valid (it used to
    retrain, with its evaluation, whenever any stage before it in the file changed). What does read the change goes
    stale, evaluate included; a new source makes everything stale."""
    from sofdata.pipeline.runner import PipelineRun
    from sofdata.pipeline.spec import load_pipeline

    pipe = _tiny_pipeline(tmp_path)
    full = ["train-policy.preset=tiny", "train-flow2action.preset=tiny", "train-bc.preset=tiny",
            "train-skill2action.preset=tiny", "evaluate.episodes=1"]

    def prints(*more: str) -> dict[str, str]:
        return PipelineRun(load_pipeline(pipe, [*full, *more])).fingerprints()

    base = prints()
    changed = {s for s, v in prints("train-flow2action.steps=7").items() if v != base[s]}
    assert changed == {"train-flow2action", "evaluate"}
    changed = {s for s, v in prints("train-tokenizer.steps=7").items() if v != base[s]}
    assert changed == {"train-tokenizer", "tokenize", "train-policy", "train-flow2action", "train-skill2action",
                       "evaluate"}
    changed = {s for s, v in prints("train-bc.steps=7").items() if v != base[s]}
    assert changed == {"train-bc", "evaluate"}
    changed = {s for s, v in prints("train-skill2action.steps=7").items() if v != base[s]}
    assert changed == {"train-skill2action", "evaluate"}
    from fixtures import write_libero

    write_libero(tmp_path / "data" / "close_the_drawer_demo.hdf5", {0: 12}, h=32, w=32)
    assert all(v != base[s] for s, v in prints().items())
