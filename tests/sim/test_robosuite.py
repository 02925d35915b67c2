"""robosuite on several arms: the Sawyer's load-time fix, scripted episodes per arm through the CLI with
their embodiment stored, determinism and incremental reruns, one-line errors."""

import numpy as np
import pytest

import sofdata

pytest.importorskip("robosuite")


@pytest.fixture(scope="module")
def sawyer():
    from sofdata.sim.robosuite_env import RobosuiteTask

    env = RobosuiteTask("Lift", "Sawyer", render=False)
    yield env
    env.close()


def test_sawyer_compiles_with_its_head_meshes_as_shells_and_keeps_its_inertia(sawyer):
    """MuJoCo 3.3 refuses the Sawyer's open head meshes as volumes; as shells they compile, and being
    visual-only (inertiagrouprange 0 0, the head's own <inertial>), the head's mass and inertia are the file's."""
    import importlib.resources
    import xml.etree.ElementTree as ET

    from sofdata.sim.robosuite_env import fix_model_xml

    m = sawyer.sim.model
    head = m.body_name2id("robot0_head")
    robot_xml = importlib.resources.files("robosuite") / "models/assets/robots/sawyer/robot.xml"
    inertial = next(b for b in ET.parse(robot_xml).getroot().iter("body") if b.get("name") == "head").find("inertial")
    assert m.body_mass[head] == pytest.approx(float(inertial.get("mass")))
    np.testing.assert_allclose(m.body_inertia[head], [float(v) for v in inertial.get("diaginertia").split()])

    xml = '<mujoco><asset><mesh name="robot0_head_1" file="a.obj"/><mesh name="gripper0_x" file="b.obj"/></asset>' \
          '<worldbody><body name="robot0_base"><body name="robot0_l0"><body name="gripper0_hand"/></body></body>' \
          '</worldbody></mujoco>'
    fixed = ET.fromstring(fix_model_xml(xml))
    assert {m.get("name"): m.get("inertia") for m in fixed.iter("mesh")} == {"robot0_head_1": "shell", "gripper0_x": None}
    assert [(e.get("body1"), e.get("body2")) for e in fixed.find("contact")] == [("robot0_base", "robot0_l0")]


def test_sawyer_reaches_an_osc_goal_and_its_first_link_does_not_rub_its_base(sawyer):
    """Without the parent-child exclusion the Sawyer's first link touches its world-welded base and the
    friction stalls the hand about 4 cm short of a goal 10 cm away."""
    from sofdata.sim.robosuite_scripted import Tool

    sawyer.reset(0)
    m, d = sawyer.sim.model, sawyer.sim.data
    pairs = {frozenset((m.body_id2name(m.geom_bodyid[d.contact[k].geom1]),
                        m.body_id2name(m.geom_bodyid[d.contact[k].geom2]))) for k in range(d.ncon)}
    assert frozenset(("robot0_right_l0", "robot0_right_arm_base_link")) not in pairs
    tool = Tool(sawyer)
    goal = sawyer.eef_pos() + [0.12, -0.15, -0.05]
    for _ in range(60):
        sawyer.step(tool.action(goal, 0.0, -1.0))
    assert np.linalg.norm(sawyer.eef_pos() - goal) < 0.01


def test_an_episode_depends_on_its_seed_only(sawyer):
    from sofdata.sim.robosuite_scripted import simulate_scripted

    first = simulate_scripted(sawyer, 3)
    simulate_scripted(sawyer, 0)
    again = simulate_scripted(sawyer, 3)
    assert first.success and again.success
    np.testing.assert_array_equal(first.actions, again.actions)
    np.testing.assert_array_equal(first.states, again.states)


def test_a_scripted_episode_per_arm_succeeds_and_stores_its_embodiment(arms_store):
    eps = {e.meta["extra"]["robot"]: e for e in sofdata.open_store(arms_store).episodes()}
    assert sorted(eps) == ["Panda", "Sawyer"]
    grippers = {"Panda": "PandaGripper", "Sawyer": "RethinkGripper"}
    for robot, ep in eps.items():
        extra = ep.meta["extra"]
        assert extra["success"] is True and extra["labeled"] is True and extra["robosuite_task"] == "Lift"
        emb = extra["embodiment"]
        assert emb == {"robot": robot, "gripper": grippers[robot], "controller": "OSC_POSE",
                       "action_space": "osc_pose_delta", "action_dim": 7, "action_scale": [0.05] * 3 + [0.5] * 3,
                       "control_hz": 20.0, "simulator": "robosuite"}
        assert ep.fps == 20.0 and ep.language == "lift the cube" and ep.task == "Lift"
        frames = ep.frames()
        assert frames.shape[1:] == (32, 32, 3) and frames.std() > 5
        assert ep.actions().shape == (ep.num_frames - 1, 7) and np.abs(ep.actions()).max() <= 1.0
        states = ep.states()
        assert states["eef_pos"].shape == (ep.num_frames, 3) and states["joint_pos"].shape == (ep.num_frames, 7)
        # the cube was lifted: the hand ends higher than where it closed on the cube
        assert states["eef_pos"][-1, 2] > states["eef_pos"][:, 2].min() + 0.02
        # the frames show the arm moving (first and last frames differ)
        assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1.0
    assert eps["Panda"].id.startswith("rs-panda-lift-s0.") and eps["Sawyer"].id.startswith("rs-sawyer-lift-s0.")


@pytest.mark.slow
def test_rerun_is_incremental_and_deterministic(arms_store, tmp_path, cli):
    ref = {e.id: e for e in sofdata.open_store(arms_store).episodes() if e.meta["extra"]["robot"] == "Sawyer"}
    store = tmp_path / "again.zarr"
    args = ("ingest", "robosuite-sim", "--store", store, "--robot", "Sawyer", "--tasks", "Lift", "--size", "32",
            "--labeled", "1")
    cli(*args, "--episodes", "1")
    for ep in sofdata.open_store(store).episodes():
        np.testing.assert_array_equal(ep.frames(), ref[ep.id].frames())
        np.testing.assert_array_equal(ep.actions(), ref[ep.id].actions())
    assert "0 episode(s) written" in cli(*args, "--episodes", "1").output
    r = cli(*args, "--episodes", "2")
    assert "1 episode(s) written" in r.output and "1 already present" in r.output
    second = [e for e in sofdata.open_store(store).episodes() if e.id not in ref]
    assert len(second) == 1 and second[0].heldout_actions() is not None and second[0].actions() is None


@pytest.mark.parametrize("args, message", [
    (["--robot", "Baxter"], "unknown robosuite robot 'Baxter'; expected one of Panda, Sawyer"),
    (["--tasks", "Wipe"], "unknown robosuite task 'Wipe'; known: Lift, Stack"),
    (["--tasks", "Door"], "no scripted plan for robosuite task Door; scripted: Lift, Stack"),
    (["--camera", "robot0_eye_in_hand"], "unknown robosuite camera 'robot0_eye_in_hand'"),
    (["--episodes", "2", "--labeled", "3"], "--labeled must be in 0..2"),
])
def test_bad_options_are_one_line_errors(tmp_path, cli, args, message):
    r = cli("ingest", "robosuite-sim", "--store", tmp_path / "x.zarr", *args, ok=False)
    assert r.exit_code == 1 and message in r.output
    assert len([line for line in r.output.splitlines() if line.strip()]) == 1, r.output


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["Panda", "Sawyer"])
@pytest.mark.parametrize("task", ["Stack", "PickPlaceCan", "NutAssemblyRound", "NutAssemblySquare"])
def test_the_default_plans_succeed_on_both_arms(robot, task):
    """Seed 1 of each default task (Lift is covered through the CLI above) succeeds on each arm, within
    the task's step limit; docs/results/robosuite.md has the rates over 20 seeds."""
    from sofdata.sim.robosuite_env import RobosuiteTask
    from sofdata.sim.robosuite_scripted import DEFAULT_TASKS, simulate_scripted

    assert task in DEFAULT_TASKS
    with RobosuiteTask(task, robot, render=False) as env:
        ep = simulate_scripted(env, 1)
        assert ep.success, (robot, task, ep.phase)
        assert len(ep.actions) < env.max_steps and ep.states.shape[0] == len(ep.actions) + 1


def test_inspect_and_the_lerobot_export_name_each_episodes_arm(arms_store, cli, runner):
    import json

    import jsonschema

    from sofdata.export.lerobot import robot_type
    from sofdata.store.schemas import load_schema

    doc = json.loads(cli("inspect", arms_store, "--json").output)
    jsonschema.validate(doc, load_schema("inspect"))
    assert sorted(e["embodiment"]["robot"] for e in doc["episodes"]) == ["Panda", "Sawyer"]
    assert all(e["embodiment"]["action_dim"] == 7 and e["embodiment"]["control_hz"] == 20.0 for e in doc["episodes"])
    from sofdata.cli.app import app

    table = runner.invoke(app, ["inspect", str(arms_store)], env={"COLUMNS": "200"}).output
    header = next(line for line in table.splitlines() if "episode" in line)
    assert "│ robot " in header.replace("┃", "│") and "│ Panda " in table and "│ Sawyer " in table
    eps = sofdata.open_store(arms_store).episodes()
    assert sorted(robot_type([e]) for e in eps) == ["panda", "sawyer"]
    assert robot_type(eps) == "panda+sawyer"  # LeRobot keeps one robot_type per dataset
