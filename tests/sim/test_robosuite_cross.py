"""Cross-embodiment (issue 44) on a Panda + Sawyer store: the mixed-arm tokenizer and skill policy, --embodiment
selection, the one-line error for a mix of arms, a Flow2Action for one arm refusing the other, the seeded
robosuite bench, and (slow) the smallest setting-(a) pipeline through the CLI."""

import json
import shutil

import numpy as np
import pytest

import sofdata

pytest.importorskip("robosuite")

ONE_LINE = 1


def lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.strip()]


def data_of(run) -> dict:
    return json.loads((run / "config.json").read_text())["data"]


@pytest.fixture(scope="module")
def chain(arms_store, tmp_path_factory):
    """A copy of the two-arm store (one labeled Lift episode per arm) with flow, a tokenizer (2 steps), skills, a
    skill policy of both arms (1 step) and a Flow2Action of the Panda (1 step), all through the CLI."""
    from typer.testing import CliRunner

    from sofdata.cli.app import app

    root = tmp_path_factory.mktemp("ce")
    store = root / "rs.zarr"
    shutil.copytree(arms_store, store)
    for args in (["flow", "--store", store, "--estimator", "dis"],
                 ["train-tokenizer", "--store", store, "--out", root / "tok", "--preset", "tiny", "--steps", "2",
                  "--horizon", "8"],
                 ["tokenize", "--store", store, "--tokenizer", root / "tok"],
                 ["train-policy", "--store", store, "--out", root / "pol", "--preset", "tiny", "--steps", "1"],
                 ["train-flow2action", "--store", store, "--tokenizer", root / "tok", "--out", root / "f2a-panda",
                  "--preset", "tiny", "--steps", "1", "--embodiment", "Panda"]):
        r = CliRunner().invoke(app, [str(a) for a in args])
        assert r.exit_code == 0, r.output
    return root


def test_the_tokenizer_and_the_skill_policy_train_on_both_arms(chain):
    store = sofdata.open_store(chain / "rs.zarr")
    tok = data_of(chain / "tok")
    assert {e.split("-")[1] for e in tok["train_episodes"] + tok["val_episodes"]} == {"panda", "sawyer"}
    assert tok["embodiment"]["robots"] == ["Panda", "Sawyer"]
    report = json.loads((chain / "tok" / "report.json").read_text())
    assert report["steps"] == 2 and np.isfinite(report["val_l1_px"])
    version = store.resolve_product("skills", None)
    eps = store.episodes()
    assert len(eps) == 2 and all(ep.has_product("skills", version) for ep in eps)
    policy = data_of(chain / "pol")  # the skill policy reads no actions: every arm's episodes, no choice needed
    assert policy["embodiment"]["robots"] == ["Panda", "Sawyer"]
    assert len(policy["train_episodes"] + policy["val_episodes"]) == 2


def test_training_on_a_mix_of_arms_without_choosing_is_one_line_naming_them(chain, cli):
    store = chain / "rs.zarr"
    for cmd in (["train-flow2action", "--tokenizer", chain / "tok"], ["train-bc"]):
        r = cli(*cmd, "--store", store, "--out", chain / "mixed", "--preset", "tiny", "--steps", "1", ok=False)
        assert r.exit_code == 1 and len(lines(r.output)) == ONE_LINE, r.output
        assert "several embodiments: Panda (1 episode), Sawyer (1 episode)" in r.output
        assert "--embodiment" in r.output
        assert not (chain / "mixed" / "checkpoint.pt").exists()
    r = cli("train-bc", "--store", store, "--out", chain / "x", "--embodiment", "UR5e", ok=False)
    assert r.exit_code == 1 and len(lines(r.output)) == ONE_LINE
    assert "--embodiment UR5e: no such episodes; found Panda (1 episode), Sawyer (1 episode)" in r.output


def test_embodiment_selects_the_arms_episodes(chain, cli):
    f2a = data_of(chain / "f2a-panda")
    assert f2a["embodiment"] == {"robots": ["Panda"], "action_space": "osc_pose_delta", "action_dim": 7,
                                 "control_hz": 20.0, "unnamed_episodes": 0}
    assert f2a["train_episodes"] == ["rs-panda-lift-s0.000"]
    out = chain / "bc-sawyer"
    cli("train-bc", "--store", chain / "rs.zarr", "--out", out, "--preset", "tiny", "--steps", "1",
        "--embodiment", "Sawyer")
    assert data_of(out)["embodiment"]["robots"] == ["Sawyer"] and data_of(out)["train_episodes"] == [
        "rs-sawyer-lift-s0.000"]
    both = chain / "bc-both"  # the mix, chosen explicitly (names match case-insensitively)
    cli("train-bc", "--store", chain / "rs.zarr", "--out", both, "--preset", "tiny", "--steps", "1",
        "--embodiment", "panda,Sawyer")
    assert data_of(both)["embodiment"]["robots"] == ["Panda", "Sawyer"]
    assert len(set(data_of(both)["train_episodes"] + data_of(both)["val_episodes"])) == 2


def test_the_tokenizer_of_one_arm_reads_only_its_episodes(chain, cli):
    out = chain / "tok-sawyer"
    cli("train-tokenizer", "--store", chain / "rs.zarr", "--out", out, "--preset", "tiny", "--steps", "1",
        "--horizon", "8", "--embodiment", "Sawyer")
    data = data_of(out)
    assert data["embodiment"]["robots"] == ["Sawyer"]
    assert set(data["train_episodes"] + data["val_episodes"]) == {"rs-sawyer-lift-s0.000"}


def test_a_flow2action_for_one_arm_refuses_the_others_action_space(chain, cli):
    runs = ("--tokenizer", chain / "tok", "--policy-run", chain / "pol", "--flow2action", chain / "f2a-panda")
    r = cli("evaluate", "--env", "robosuite", "--robot", "Sawyer", "--tasks", "Lift", "--policy", "sof", *runs,
            "--episodes", "1", "--out", chain / "refused", ok=False)
    assert r.exit_code == 1 and len(lines(r.output)) == ONE_LINE, r.output
    assert "trained on Panda's osc_pose_delta actions (7-D) and does not drive Sawyer" in r.output
    assert "--embodiment Sawyer" in r.output
    assert not (chain / "refused" / "results.json").exists()
    # on its own arm the same chain runs (three control steps)
    cli("evaluate", "--env", "robosuite", "--robot", "Panda", "--tasks", "Lift", "--policy", "sof", *runs,
        "--episodes", "1", "--max-steps", "3", "--videos", "0", "--size", "32", "--out", chain / "own")
    (row,) = json.loads((chain / "own" / "results.json").read_text())
    assert row["method"] == "sof" and row["tasks"]["Panda/Lift"]["steps"] == [3]


def test_the_robosuite_bench_is_seeded_and_scripted_rollouts_succeed_on_both_arms(tmp_path, cli):
    """Episode 0 of the bench is reset seed EVAL_SEED_BASE on every arm: the scripted plan takes exactly the
    steps it takes state-only from that seed, and succeeds."""
    from sofdata.sim.robosuite_env import EVAL_SEED_BASE, RobosuiteTask
    from sofdata.sim.robosuite_scripted import simulate_scripted

    cli("evaluate", "--env", "robosuite", "--robot", "Panda,Sawyer", "--tasks", "Lift", "--policy", "scripted",
        "--episodes", "1", "--videos", "0", "--out", tmp_path)
    (row,) = json.loads((tmp_path / "results.json").read_text())
    for robot in ("Panda", "Sawyer"):
        res = row["tasks"][f"{robot}/Lift"]
        assert res["successes"] == [True]
        with RobosuiteTask("Lift", robot, render=False) as env:
            assert res["steps"] == [len(simulate_scripted(env, EVAL_SEED_BASE).actions)]


@pytest.fixture(scope="module")
def setting_a(tmp_path_factory):
    """pipelines/cross-embodiment-a.yaml at its smallest: Lift, 2 labeled episodes per arm at 32x32, 2 steps per
    training stage, one rollout of 10 steps per (arm, task), one seed."""
    from typer.testing import CliRunner

    from sofdata.cli.app import app

    root = tmp_path_factory.mktemp("ce-a")
    sets = ["seeds=[0]", "workers=1", f"store={root / 'rs.zarr'}", f"runs={root / 'runs'}",
            "sources.0.options.tasks=[Lift]", "sources.0.options.episodes=2", "sources.0.options.labeled=2",
            "sources.0.options.size=32", "train-tokenizer.steps=2", "train-policy.steps=2",
            "train-flow2action.steps=2", "train-bc.steps=2", "evaluate.episodes=1", "evaluate.max_steps=10",
            "evaluate.videos=0"]
    r = CliRunner().invoke(app, ["run", "cross-embodiment-a", *[a for s in sets for a in ("--set", s)]])
    assert r.exit_code == 0, r.output
    return root


@pytest.mark.slow  # 40 s on a quiet machine, 72 s at load 2.5
def test_setting_a_pipeline_evaluates_every_arm_with_its_own_flow2action(setting_a):
    runs = setting_a / "runs"
    table = {r["method"]: r for r in json.loads((runs / "eval" / "seed-0" / "results.json").read_text())}
    assert sorted(table) == ["bc", "sof"]
    for row in table.values():
        assert sorted(row["tasks"]) == ["Panda/Lift", "Sawyer/Lift"]
        assert all(t["episodes"] == 1 and len(t["steps"]) == 1 and 1 <= t["steps"][0] <= 10
                   for t in row["tasks"].values())
    # the skill policy learned from the Panda's episodes only; the topline's from both arms'
    own, top = data_of(runs / "policy" / "seed-0"), data_of(runs / "ablations" / "topline" / "policy" / "seed-0")
    assert own["embodiment"]["robots"] == ["Panda"]
    assert all(e.startswith("rs-panda-") for e in own["train_episodes"] + own["val_episodes"])
    assert top["embodiment"]["robots"] == ["Panda", "Sawyer"]
    assert {e.split("-")[1] for e in top["train_episodes"] + top["val_episodes"]} == {"panda", "sawyer"}
    # one Flow2Action per arm, each on its arm's labeled episodes; BC on the Panda's
    for arm in ("panda", "sawyer"):
        f2a = data_of(runs / "flow2action" / "seed-0" / arm)
        assert f2a["embodiment"]["robots"] == [arm.capitalize()] and f2a["embodiment"]["action_dim"] == 7
        assert all(e.startswith(f"rs-{arm}-") for e in f2a["train_episodes"] + f2a["val_episodes"])
    assert data_of(runs / "bc" / "seed-0")["embodiment"]["robots"] == ["Panda"]
    # the topline shares the tokenizer and the Flow2Actions (they read no skill policy) and has its own row
    abl = json.loads((runs / "ablations.json").read_text())
    rows = {(r["variant"], r["policy"]): r for r in abl["rows"]}
    assert sorted(rows) == [("pipeline", "bc"), ("pipeline", "sof"), ("topline", "sof")]
    assert "train-flow2action" in rows["topline", "sof"]["shared"] and rows["topline", "sof"]["trained"] == [
        "train-policy", "evaluate"]
    assert sorted(rows["topline", "sof"]["tasks"]) == ["Panda/Lift", "Sawyer/Lift"]
    assert rows["pipeline", "sof"]["paper"] == ""  # the paper's MetaWorld figures are not robosuite's
