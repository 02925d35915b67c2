"""Scripted LIBERO plans: every LIBERO-GOAL task and the paper's 4 LIBERO-10 tasks have one; each new plan
succeeds from an init state and its demo round-trips through a LIBERO-layout HDF5 file."""

import importlib.util

import h5py
import numpy as np
import pytest

from sofdata.sim.libero_scripted import facing, leaning, scripted_tasks

HAVE_LIBERO = all(importlib.util.find_spec(m) is not None for m in ("libero", "robosuite", "bddl"))
needs_libero = pytest.mark.skipif(not HAVE_LIBERO, reason="the sofdata[libero] extra (libero, robosuite, bddl) "
                                                          "is not installed; see scripts/setup.sh")
LIBERO_GOAL = [
    "open_the_middle_drawer_of_the_cabinet", "open_the_top_drawer_and_put_the_bowl_inside",
    "push_the_plate_to_the_front_of_the_stove", "put_the_bowl_on_the_plate", "put_the_bowl_on_the_stove",
    "put_the_bowl_on_top_of_the_cabinet", "put_the_cream_cheese_in_the_bowl", "put_the_wine_bottle_on_the_rack",
    "put_the_wine_bottle_on_top_of_the_cabinet", "turn_on_the_stove"]
LIBERO_10 = [
    "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
    "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
    "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
    "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate"]
# (suite, task, an init state its plan succeeds from)
NEW = [("libero_goal", "turn_on_the_stove", 0), ("libero_goal", "push_the_plate_to_the_front_of_the_stove", 0),
       ("libero_goal", "open_the_middle_drawer_of_the_cabinet", 1),
       ("libero_goal", "open_the_top_drawer_and_put_the_bowl_inside", 0),
       ("libero_10", LIBERO_10[0], 0), ("libero_10", LIBERO_10[1], 0), ("libero_10", LIBERO_10[2], 0),
       ("libero_10", LIBERO_10[3], 0)]


def test_every_libero_goal_task_and_the_papers_libero_10_tasks_have_a_plan():
    assert set(LIBERO_GOAL) | set(LIBERO_10) <= set(scripted_tasks())


def test_facing_is_a_rotation_with_the_tool_against_the_drawer():
    d = np.array([0.6, 0.8, 0.0])
    for tilt in (0.0, 0.4):
        r = facing(d, tilt)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(r), 1.0)
        assert r[:, 2] @ d < 0 and np.isclose(r[:, 2] @ np.cross([0, 0, 1], d), 0)  # tool points into the drawer
        assert np.isclose(r[:, 0] @ np.array([-0.8, 0.6, 0.0]), 0)  # fingers close in the vertical plane of d


def test_leaning_closes_along_the_wall_normal_with_the_hand_tipped_toward_lean():
    closing, lean = np.array([-1.0, 0.0, 0.0]), np.array([0.3, 1.0, 0.0])  # lean need not be across closing
    for tilt in (0.0, 0.5):
        r = leaning(closing, lean, tilt)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(r), 1.0)
        np.testing.assert_allclose(r[:, 0], closing, atol=1e-12)  # the fingers close along the given axis
        hand = -r[:, 2]  # from the grip site up the tool to the hand
        assert np.isclose(hand[2], np.cos(tilt)) and np.isclose(hand[1], np.sin(tilt)) and np.isclose(hand[0], 0)


@needs_libero
def test_libero_10_pipeline_and_its_bc30_run_validate():
    from sofdata.pipeline.spec import load_pipeline

    spec = load_pipeline("libero-10-cpu")
    src = spec["sources"][0]["options"]
    assert spec["stages"]["evaluate"]["suite"] == "libero_10" and set(src["tasks"]) == set(LIBERO_10)
    assert src["labeled"] == 10 and spec["stages"]["evaluate"]["policies"] == ["sof", "bc"]
    bc30 = load_pipeline("libero-10-cpu-bc30")
    assert list(bc30["stages"]) == ["train-bc", "evaluate"] and bc30["stages"]["evaluate"]["policies"] == ["bc"]
    assert bc30["store"] != spec["store"] and bc30["runs"] != spec["runs"]
    # the same generated files (hdf5_dir, episodes, seed, size, render), only the labels differ
    assert {**bc30["sources"][0]["options"], "labeled": 10} == src and bc30["sources"][0]["options"]["labeled"] == 30
    ev = {k: v for k, v in spec["stages"]["evaluate"].items() if k != "policies"}
    assert {k: v for k, v in bc30["stages"]["evaluate"].items() if k != "policies"} == ev  # paired rollouts
    assert bc30["stages"]["train-bc"] == spec["stages"]["train-bc"]


@needs_libero
@pytest.mark.slow
@pytest.mark.parametrize(("suite", "task", "init"), NEW, ids=[t[:40] for _, t, _ in NEW])
def test_new_plan_succeeds_from_an_init_state(suite, task, init):
    from sofdata.sim.libero_env import LiberoTask
    from sofdata.sim.libero_scripted import simulate_scripted

    with LiberoTask(suite, task, size=32, render=False) as env:
        ep = simulate_scripted(env, seed=0, init_index=init)
        assert ep.success, f"{task} from init state {init} reached phase {ep.phase}"
        assert len(ep.actions) < env.max_steps and np.abs(ep.actions).max() <= 1.0


@needs_libero
@pytest.mark.slow
@pytest.mark.parametrize(("suite", "task"), [
    ("libero_goal", "turn_on_the_stove"), ("libero_goal", "push_the_plate_to_the_front_of_the_stove"),
    ("libero_goal", "open_the_top_drawer_and_put_the_bowl_inside"), ("libero_10", LIBERO_10[1])],
    ids=lambda t: t[:40])
def test_new_plan_round_trips_through_libero_hdf5(tmp_path, suite, task):
    from sofdata.sim.libero_env import LiberoTask
    from sofdata.sources.base import EpisodeFailure
    from sofdata.sources.libero_sim import LiberoSimSource

    src = LiberoSimSource(hdf5_dir=tmp_path, suite=suite, tasks=[task], episodes=1, labeled=1, size=32,
                          render="lean")
    (unit,) = src.units([])
    (item,) = list(src.read(unit))
    assert not isinstance(item, EpisodeFailure)
    path = src.file_of(task)
    with h5py.File(path, "r") as f:
        demo = f["data/demo_0"]
        states, actions, raw = demo["states"][:], demo["actions"][:], demo["obs/agentview_rgb"][:]
    assert raw.shape == (len(actions), 32, 32, 3) and item.extra["success"] and not item.actions_heldout
    np.testing.assert_allclose(item.actions, actions, rtol=0, atol=1e-6)  # the store keeps float32
    with LiberoTask(suite, task, size=32, quality="lean") as env:
        env.reset(seed=item.extra["reset_seed"])
        for i in (0, len(states) - 1):
            env.set_state(states[i])
            np.testing.assert_array_equal(env.render_raw(), raw[i])  # the bench sees what was stored
        env.set_state(states[-1])
        assert env.step(actions[-1])[1], "the demo's last action completes the task"


@needs_libero
@pytest.mark.slow  # about 3 minutes at load 8 (2 scripted episodes of ~300 steps, 2 rollouts of 10 steps)
def test_libero_10_pipeline_runs_at_its_smallest_through_the_cli(tmp_path):
    import json

    from typer.testing import CliRunner

    from sofdata.cli.app import app

    sets = ["workers=1", f"store={tmp_path / 'l10.zarr'}", f"runs={tmp_path / 'runs'}",
            f"sources.0.options.hdf5_dir={tmp_path / 'hdf5'}", f"sources.0.options.tasks=[{LIBERO_10[1]}]",
            "sources.0.options.episodes=2", "sources.0.options.labeled=1", "sources.0.options.size=32",
            "train-tokenizer.steps=2", "train-policy.steps=2", "train-flow2action.steps=2", "train-bc.steps=2",
            "evaluate.init_states=1", "evaluate.max_steps=10", "evaluate.videos=0", "evaluate.size=32"]
    r = CliRunner().invoke(app, ["run", "libero-10-cpu", *[a for s in sets for a in ("--set", s)]])
    assert r.exit_code == 0, r.output
    table = {row["method"]: row for row in json.loads((tmp_path / "runs" / "eval" / "results.json").read_text())}
    assert sorted(table) == ["bc", "sof"]
    for row in table.values():
        (task,) = row["tasks"].values()
        assert task["episodes"] == 1 and 1 <= task["steps"][0] <= 10
    with h5py.File(tmp_path / "hdf5" / "libero_10" / f"{LIBERO_10[1]}_demo.hdf5", "r") as f:
        assert len(f["data"]) == 2 and f["data/demo_0/obs/agentview_rgb"].shape[1:] == (32, 32, 3)
