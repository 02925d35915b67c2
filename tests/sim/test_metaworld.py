"""MetaWorld as a source and as the evaluation bench (2 tasks, 64x64, few episodes)."""

import json

import cv2
import numpy as np
import pytest

import sofdata

pytest.importorskip("metaworld")


@pytest.fixture(scope="module")
def mw_store(tmp_path_factory):
    from sofdata.ingest.stage import ingest

    store = tmp_path_factory.mktemp("mw") / "mw.zarr"
    report = ingest("metaworld", [], store, source_options={
        "tasks": ["handle-press", "door-open"], "episodes": 3, "size": 64, "labeled": 1})
    assert report.ok, report.errors
    return store


def test_episodes_upright_labeled_and_successful(mw_store):
    st = sofdata.open_store(mw_store)
    eps = st.episodes()
    assert len(eps) == 6
    for ep in eps:
        frames = ep.frames()
        assert frames.shape[1:] == (64, 64, 3)
        assert frames.std() > 10, "frames must not be blank"
        assert ep.meta["extra"]["success"] is True
        assert ep.meta["transform"] == "rot180"
        assert ep.language in ("press the handle down", "open the door")
        # Upright corner view: the plain grey backdrop fills the top-left corner, the red robot
        # pedestal the bottom-right one; a missing (or vertical-only) flip moves them.
        sat = cv2.cvtColor(frames[0], cv2.COLOR_RGB2HSV)[..., 1].astype(float)
        q = sat.shape[0] // 4
        assert sat[:q, :q].mean() < 15 and sat[-q:, -q:].mean() > sat[:q, :q].mean() + 10
        n_actions = ep.num_frames - 1
        if ep.meta["extra"]["labeled"]:
            assert ep.actions().shape == (n_actions, 4) and ep.heldout_actions() is None
        else:
            assert ep.actions() is None and ep.heldout_actions().shape == (n_actions, 4)
        assert ep.states()["obs"].shape == (ep.num_frames, 39)
    assert sum(ep.has_actions for ep in eps) == 2  # --labeled 1 per task


def test_regeneration_is_deterministic_and_incremental(mw_store, tmp_path, cli):
    st = sofdata.open_store(mw_store)
    ref = {e.id: e for e in st.episodes() if e.task == "handle-press"}
    other = tmp_path / "again.zarr"
    cli("ingest", "metaworld", "--store", other, "--tasks", "handle-press", "--episodes", "3", "--size", "64",
        "--labeled", "1")
    for ep in sofdata.open_store(other).episodes():
        np.testing.assert_array_equal(ep.frames(), ref[ep.id].frames())
    r = cli("ingest", "metaworld", "--store", other, "--tasks", "handle-press", "--episodes", "3", "--size", "64",
            "--labeled", "1")
    assert "0 episode(s) written" in r.output
    r = cli("ingest", "metaworld", "--store", other, "--tasks", "handle-press", "--episodes", "4", "--size", "64",
            "--labeled", "1")
    assert "1 episode(s) written" in r.output and "3 already present" in r.output


def test_unknown_task_is_a_clear_error(tmp_path, cli):
    r = cli("ingest", "metaworld", "--store", tmp_path / "x.zarr", "--tasks", "make-coffee", ok=False)
    assert r.exit_code == 1 and "unknown MetaWorld task 'make-coffee'" in r.output


def test_evaluate_scripted_and_random_through_cli(tmp_path, cli):
    r = cli("evaluate", "--policy", "scripted", "--policy", "random", "--tasks", "handle-press", "--episodes", "2",
            "--size", "64", "--max-steps", "120", "--out", tmp_path, "--videos", "1")
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc[0]["method"] == "scripted" and doc[0]["tasks"]["handle-press"]["success_rate"] == 1.0
    assert doc[1]["method"] == "random" and doc[1]["tasks"]["handle-press"]["success_rate"] == 0.0
    assert "random: 0 of 2 failed rollouts ended stuck" in r.output and "2 wandered" in r.output
    md = (tmp_path / "results.md").read_text()
    assert md.startswith("| method | handle-press | overall |") and "scripted" in md
    assert len(doc[0]["videos"]) == 1 and (tmp_path / "videos").is_dir()
    assert "overall" in r.output


def test_eval_seeds_disjoint_from_training():
    from sofdata.sim.metaworld_env import MetaWorldTask

    with MetaWorldTask("handle-press", size=32, split="train") as train, \
            MetaWorldTask("handle-press", size=32, split="test") as test:
        train_goals = {tuple(np.round(_vec(g), 6)) for g in train.goals}
        test_goals = {tuple(np.round(_vec(g), 6)) for g in test.goals}
    assert train_goals.isdisjoint(test_goals)


def _vec(task):
    import pickle

    return pickle.loads(task.data)["rand_vec"]


def test_evaluate_in_worker_processes_equals_one_process(tmp_path, cli):
    """--workers splits (policy, task) jobs over processes; the rollouts, results and order stay the same."""
    args = ["evaluate", "--policy", "random", "--policy", "scripted", "--tasks", "handle-press,door-open",
            "--episodes", "2", "--size", "64", "--max-steps", "30", "--videos", "0"]
    first = cli(*args, "--out", tmp_path / "one")
    r = cli(*args, "--workers", "2", "--out", tmp_path / "two")
    assert "random" in r.output
    one, two = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("one", "two"))
    # a progress line per finished (policy, task), with its figures, in either mode (also without a terminal)
    for out in (first.output, r.output):
        for m in one:
            for task, row in m["tasks"].items():
                k = sum(row["successes"])
                assert f"{m['method']} {task}: {k / 2:.2f} ({k}/2) in " in out, (m["method"], task, out)
    assert [m["method"] for m in two] == ["random", "scripted"]
    for a, b in zip(one, two):
        assert list(a["tasks"]) == list(b["tasks"]) == ["handle-press", "door-open"]
        for task in a["tasks"]:
            assert a["tasks"][task]["successes"] == b["tasks"][task]["successes"]
            assert a["tasks"][task]["steps"] == b["tasks"][task]["steps"]
    assert all(m["seconds"] > 0 and m["control_hz"] > 0 for m in two)


def test_a_sampling_policy_reseeds_per_task_so_task_order_does_not_matter():
    from sofdata.eval.bench import RandomPolicy

    a, b = RandomPolicy(), RandomPolicy()
    a.seed_task("door-open")
    b(None)  # a draw before: reseeding must not depend on it
    b.seed_task("door-open")
    np.testing.assert_array_equal(a(None), b(None))
    b.seed_task("handle-press")
    assert not np.array_equal(a(None), b(None))


def test_action_noise_episodes_drift_replay_exactly_and_leave_plain_ones_alone(mw_store, tmp_path, cli):
    """--action-noise: the applied (recorded) actions carry seeded noise, the rendered episode replays them
    (ingest checks the replay ends in the simulated state), the episodes get their own ids and
    fingerprints, and a plain ingest keeps the fingerprints it always had."""
    from sofdata.sources.metaworld import MetaWorldSource

    plain = MetaWorldSource(tasks=["handle-press"], size=64)
    noisy = MetaWorldSource(tasks=["handle-press"], size=64, action_noise=0.3)
    assert plain.episode_fingerprint("handle-press", True) == sofdata.open_store(mw_store).episode(
        "mw-handle-press-s0.000").meta["source_fingerprint"]
    assert noisy.episode_fingerprint("handle-press", True) != plain.episode_fingerprint("handle-press", True)
    with pytest.raises(sofdata.errors.ConfigError, match="action-noise"):
        MetaWorldSource(action_noise=-0.1)

    out = tmp_path / "noisy.zarr"
    args = ("ingest", "metaworld", "--store", out, "--tasks", "handle-press", "--episodes", "2", "--size", "64",
            "--labeled", "2", "--action-noise", "0.3")
    cli(*args)
    eps = sofdata.open_store(out).episodes()
    assert [e.id for e in eps] == ["mw-handle-press-s0-n0.3.000", "mw-handle-press-s0-n0.3.001"]
    ref = sofdata.open_store(mw_store).episode("mw-handle-press-s0.000")
    ep = eps[0]
    assert ep.meta["extra"]["action_noise"] == 0.3 and ep.meta["extra"]["success"] is True
    acts, ref_acts = ep.actions(), ref.actions()
    assert np.abs(acts).max() <= 1.0
    n = min(len(acts), len(ref_acts))
    assert np.abs(acts[:n] - ref_acts[:n]).mean() > 0.1  # the same init state, other actions
    again = tmp_path / "again.zarr"
    cli(*[again if a == out else a for a in args])
    np.testing.assert_array_equal(sofdata.open_store(again).episode(ep.id).actions(), acts)  # seeded


def test_temporal_ensemble_executes_the_weighted_mean_of_the_plans_covering_each_step():
    from sofdata.eval.bench import Observation
    from sofdata.eval.closed_loop import TemporalEnsemble

    class Planner:  # plan made at step t: 8 actions, action u of it = 100 * t + u (in every dimension)
        def __init__(self):
            self.calls = []

        def reset(self, task):
            self.calls.append("reset")

        def __call__(self, obs):
            self.calls.append(obs.step)
            return np.repeat((100.0 * obs.step + np.arange(obs.step, obs.step + 8))[:, None], 4, 1)

    inner = Planner()
    ens = TemporalEnsemble(inner, every=4, m=0.01)
    obs = lambda t: Observation(np.zeros((8, 8, 3), np.uint8), np.zeros(39, np.float32), "t", "t", t)
    first = ens(obs(0))
    np.testing.assert_allclose(first[:, 0], [0, 1, 2, 3])  # only the first plan covers steps 0-3
    second = ens(obs(4))
    w = np.exp(-0.01 * np.arange(2))  # the older plan (step 0) first
    expect = [(w[0] * u + w[1] * (400 + u)) / w.sum() for u in range(4, 8)]
    np.testing.assert_allclose(second[:, 0], expect, rtol=1e-6)
    assert second.shape == (4, 4)
    third = ens(obs(8))  # the step-0 plan ends at step 7: steps 8-11 mix the step-4 and step-8 plans
    np.testing.assert_allclose(third[:, 0], [(w[0] * (400 + u) + w[1] * (800 + u)) / w.sum() for u in range(8, 12)],
                               rtol=1e-6)
    ens.reset("t")
    np.testing.assert_allclose(ens(obs(0))[:, 0], [0, 1, 2, 3])  # a new episode: no plan carries over
    ens(obs(4))
    np.testing.assert_allclose(ens(obs(0))[:, 0], [0, 1, 2, 3])  # step 0 again without reset() too
    assert inner.calls[:3] == [0, 4, 8] and "reset" in inner.calls


def test_temporal_ensemble_through_the_cli_and_its_one_line_error(tmp_path, cli):
    out = tmp_path / "ev"
    cli("evaluate", "--policy", "scripted", "--tasks", "handle-press", "--episodes", "1", "--size", "64",
        "--max-steps", "30", "--videos", "0", "--out", out, "--temporal-ensemble", "--execute-steps", "2")
    doc = json.loads((out / "results.json").read_text())
    assert doc[0]["tasks"]["handle-press"]["episodes"] == 1
    r = cli("evaluate", "--policy", "scripted", "--tasks", "handle-press", "--episodes", "1", "--out", out,
            "--temporal-ensemble", ok=False)
    assert r.exit_code == 1 and "--temporal-ensemble needs --execute-steps" in r.output


def test_failed_rollouts_are_split_into_stuck_and_wandering(tmp_path):
    """Each MetaWorld rollout records how far its hand moved at the end: a policy that stops is stuck on
    every failure, a random one wanders; results.json/.md and the seeds' table carry the counts."""
    from sofdata.eval.bench import (
        STUCK_WINDOW,
        RandomPolicy,
        evaluate_policy,
        tail_span,
        write_results,
    )
    from sofdata.eval.seeds import write_aggregate

    assert tail_span(np.array([[0.0, 0, 0], [0.003, 0.004, 0]])) == pytest.approx(0.005)
    moves = np.zeros((STUCK_WINDOW + 5, 3))
    moves[:5, 0] = np.arange(5)  # the moves are older than the window: it ends still
    assert tail_span(moves) == 0.0 and tail_span(moves, window=STUCK_WINDOW + 5) == pytest.approx(4.0)

    def still(obs):
        return np.zeros((1, 4), np.float32)

    kw = {"episodes": 2, "size": 64, "max_steps": STUCK_WINDOW + 20}
    results = [evaluate_policy(still, ["handle-press"], method="still", **kw),
               evaluate_policy(RandomPolicy(), ["handle-press"], method="random", **kw)]
    still_task, random_task = (r.tasks[0] for r in results)
    assert still_task.failures == random_task.failures == 2
    assert max(still_task.tail_span_m) < 0.01 and min(random_task.tail_span_m) > 0.01
    assert results[0].stuck_failures == (2, 2) and results[1].stuck_failures == (0, 2)
    for seed in (0, 1):
        write_results(results, tmp_path / f"seed-{seed}")
    doc = json.loads((tmp_path / "seed-0" / "results.json").read_text())
    assert doc[0]["tasks"]["handle-press"]["stuck_failures"] == 2 and len(doc[1]["tasks"]["handle-press"]["tail_span_m"]) == 2
    assert "ended stuck" in (tmp_path / "seed-0" / "results.md").read_text() and "still: 2 / 2" in (
        tmp_path / "seed-0" / "results.md").read_text()
    seeded = write_aggregate([tmp_path / "seed-0", tmp_path / "seed-1"], tmp_path, [0, 1])
    assert [r.stuck_total for r in seeded] == [(4, 4), (0, 4)]
    assert "still 4 / 4, random 0 / 4" in (tmp_path / "results.md").read_text()
