"""The lean LIBERO renderer and the fast control step: same scene, same state, one render path."""

import importlib.util

import numpy as np
import pytest

from sofdata.sim.libero_render import box_downsample, cluster_faces

HAVE_LIBERO = all(importlib.util.find_spec(m) is not None for m in ("libero", "robosuite", "bddl"))
needs_libero = pytest.mark.skipif(not HAVE_LIBERO, reason="the sofdata[libero] extra (libero, robosuite, bddl) "
                                                          "is not installed; see scripts/setup.sh")
TASK = "put_the_bowl_on_the_stove"


def test_cluster_faces_merges_close_vertices_and_drops_collapsed_triangles():
    # A unit square split in two triangles, plus a sliver triangle whose corners all fall in one cell.
    vert = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.001, 0.001, 0], [0.002, 0, 0]], float)
    face = np.array([[0, 1, 2], [0, 2, 3], [0, 4, 5], [4, 1, 2]])
    keep, new = cluster_faces(vert, face, cell=0.1)
    # vertex 4 and 5 fall in vertex 0's cell: the sliver collapses, face 3 becomes a repeat of face 0
    assert keep.tolist() == [0, 1] and new.tolist() == [[0, 1, 2], [0, 2, 3]]
    keep, new = cluster_faces(vert, face, cell=1e-4)
    assert keep.tolist() == [0, 1, 2, 3] and np.array_equal(new, face)


def test_box_downsample_is_the_rounded_block_mean():
    img = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3) * 5
    out = box_downsample(img, 2)
    want = np.floor(img.astype(float).reshape(2, 2, 2, 2, 3).mean((1, 3)) + 0.5).astype(np.uint8)
    assert out.shape == (2, 2, 3) and np.array_equal(out, want)
    assert box_downsample(img, 1) is img


@pytest.fixture(scope="module")
def lean_env():
    from sofdata.sim.libero_env import LiberoTask

    with LiberoTask("libero_goal", TASK, size=32, quality="lean") as env:
        yield env


@needs_libero
def test_lean_render_is_reproducible_and_the_same_scene(lean_env):
    from sofdata.sim.libero_render import RenderOptions

    env = lean_env
    env.reset(init_index=0)
    lean = env.render()
    settings = env._render_settings
    assert lean.shape == (32, 32, 3) and lean.std() > 10
    assert settings.faces < settings.faces0 / 2  # the visual meshes were simplified
    # The official renderer on the same state: the same scene (small mean difference), other pixels.
    env.render_options = RenderOptions.of("official", 32)
    official = env.render().astype(np.int16)
    assert settings.faces == settings.faces0
    env.render_options = RenderOptions.of("lean", 32)
    again = env.render()
    np.testing.assert_array_equal(again, lean)  # rebuilt from the kept meshes: the same bytes
    diff = np.abs(official - lean.astype(np.int16))
    assert 0 < diff.mean() < 10
    # What the generator stores (raw rows) is what the bench hands a policy, flipped.
    np.testing.assert_array_equal(env.render_raw()[::-1], lean)


@needs_libero
def test_fast_step_matches_robosuite_step_and_resets_are_reproducible(lean_env):
    env = lean_env
    acts = np.random.default_rng(0).uniform(-1, 1, (8, 7))
    runs = {}
    for name in ("robosuite_step", "step", "step"):
        env.reset(init_index=1)
        states = []
        for a in acts:
            getattr(env, name)(a)
            states.append(env.get_state())
        runs.setdefault(name, []).append(np.stack(states))
    # The same episode from the same init state whatever ran before it (the gripper command is reset).
    np.testing.assert_array_equal(runs["step"][0], runs["step"][1])
    # robosuite's loop forwards once more before each physics step: only the solver's warm start differs.
    np.testing.assert_allclose(runs["step"][0], runs["robosuite_step"][0], rtol=0, atol=1e-8)
    assert np.abs(runs["step"][0][-1] - runs["step"][0][0]).max() > 1e-3  # the arm moved


@needs_libero
def test_controller_forward_computes_what_the_controller_reads_bit_for_bit(lean_env):
    import copy

    import mujoco

    from sofdata.sim.libero_env import _ControllerSim

    env = lean_env
    env.reset(init_index=0)
    env.step(np.array([0.5, -0.3, 0.2, 0.1, 0.0, 0.0, 1.0]))
    m = env.raw.sim.model._model
    mujoco.mj_step(m, env.raw.sim.data._data)  # a state just integrated: its derived quantities are stale
    full, lean = copy.copy(env.raw.sim.data._data), copy.copy(env.raw.sim.data._data)
    mujoco.mj_forward(m, full)
    sim = _ControllerSim(env.raw.sim)
    sim._d = lean
    sim.forward()
    for field in ("site_xpos", "site_xmat", "xpos", "xmat", "subtree_com", "cdof", "cvel", "qM", "qfrc_bias"):
        np.testing.assert_array_equal(getattr(lean, field), getattr(full, field), err_msg=field)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper0_grip_site")
    jac = [np.zeros((3, m.nv)), np.zeros((3, m.nv))]
    mujoco.mj_jacSite(m, full, jac[0], None, site)
    mujoco.mj_jacSite(m, lean, jac[1], None, site)
    np.testing.assert_array_equal(jac[0], jac[1])


@needs_libero
def test_lean_forward_step_differs_from_the_full_forward_only_by_the_solvers_warm_start(lean_env):
    env = lean_env
    acts = np.random.default_rng(1).uniform(-1, 1, (8, 7))
    runs = {}
    for lean in (False, True):
        env.lean_forward = lean
        env.reset(init_index=2)
        runs[lean] = np.stack([(env.step(a), env.get_state())[1] for a in acts])
    env.lean_forward = True
    np.testing.assert_allclose(runs[True], runs[False], rtol=0, atol=1e-8)
    assert env.raw.robots[0].controller.sim is env.raw.sim  # the controller's simulator is put back


@needs_libero
def test_substep_control_is_robosuites_pre_action_bit_for_bit(lean_env, monkeypatch):
    env = lean_env
    acts = np.random.default_rng(2).uniform(-1, 1, (6, 7))
    runs = []
    for plain in (True, False):  # False: robosuite's _pre_action at every substep
        monkeypatch.setattr(env, "_plain_arms", lambda plain=plain: plain)
        env.reset(init_index=0)
        runs.append(np.stack([(env.step(a), env.get_state())[1] for a in acts]))
    np.testing.assert_array_equal(runs[0], runs[1])


@needs_libero
def test_show_state_renders_what_set_state_renders(lean_env):
    env = lean_env
    env.reset(init_index=0)
    for _ in range(3):
        env.step(np.array([0.3, 0.3, -0.2, 0.0, 0.0, 0.2, 1.0]))
    env.raw.sim.data.qpos[env.raw.sim.model.get_joint_qpos_addr("flat_stove_1_button")] = 1.0  # the stove on
    state = env.get_state()
    env.reset(init_index=1)  # stove off
    env.set_state(state)
    want = env.render_raw()
    env.reset(init_index=1)
    off = env.render_raw()
    env.show_state(state)
    np.testing.assert_array_equal(env.render_raw(), want)
    assert not np.array_equal(off, want)


@needs_libero
def test_osc_update_is_robosuites_update_bit_for_bit(lean_env, monkeypatch):
    env = lean_env
    acts = np.random.default_rng(3).uniform(-1, 1, (6, 7))
    runs = []
    for fast in (True, False):  # False: robosuite's Controller.update at every substep
        monkeypatch.setattr(env, "fast_update", fast)
        env.reset(init_index=0)
        runs.append(np.stack([(env.step(a), env.get_state())[1] for a in acts]))
        assert "update" not in vars(env.raw.robots[0].controller)  # robosuite's own method is put back
    np.testing.assert_array_equal(runs[0], runs[1])
    # and the arrays it fills are the ones robosuite fills
    from sofdata.sim.libero_env import _osc_update

    ctl = env.raw.robots[0].controller
    ctl.update(force=True)
    want = {k: np.array(getattr(ctl, k)) for k in ("ee_pos", "ee_ori_mat", "ee_pos_vel", "ee_ori_vel", "joint_pos",
                                                    "joint_vel", "J_pos", "J_ori", "J_full", "mass_matrix")}
    _osc_update(ctl, force=True)
    for k, v in want.items():
        got = getattr(ctl, k)
        np.testing.assert_array_equal(got, v, err_msg=k)
        assert got.flags.c_contiguous == v.flags.c_contiguous, k


@needs_libero
def test_view_culling_leaves_every_stored_frame_bit_identical(lean_env):
    from dataclasses import replace

    from sofdata.sim.libero_scripted import simulate_scripted

    env = lean_env
    ep = simulate_scripted(env, seed=0, max_steps=60)
    culled, plain = env.render_options, replace(env.render_options, cull=False)
    assert culled.cull
    left_out = []
    try:
        for s in ep.states[::3]:
            env.show_state(s)
            env.render_options = culled
            a = env.render_raw()
            left_out.append(env.culled)
            env.render_options = plain
            np.testing.assert_array_equal(a, env.render_raw())
    finally:
        env.render_options = culled
    assert min(left_out) > 0  # it did leave geoms out: the Panda's links above the image, its hidden base
    assert len(env._cull[1].static_hidden) > 0
    # another placement moves the fixtures (the model's body poses): what they hide is found again
    before = env._cull[1]
    env.reset(seed=1)
    a = env.render_raw()
    assert env._cull[1] is not before
    env.render_options = plain
    try:
        np.testing.assert_array_equal(a, env.render_raw())
    finally:
        env.render_options = culled


CHILD = """
import sys, numpy as np
from sofdata.sim.libero_env import LiberoTask
with LiberoTask("libero_goal", "put_the_bowl_on_the_stove", size=32, quality="lean") as env:
    env.reset(init_index=0)
    np.save(sys.argv[1], env.render_raw())
"""


@needs_libero
@pytest.mark.slow
def test_llvmpipe_thread_count_changes_no_pixel(tmp_path):
    import os
    import subprocess
    import sys

    images = []
    for threads in ("0", "2"):
        out = tmp_path / f"t{threads}.npy"
        subprocess.run([sys.executable, "-c", CHILD, str(out)], check=True, capture_output=True,
                       env={**os.environ, "LP_NUM_THREADS": threads})
        images.append(np.load(out))
    np.testing.assert_array_equal(images[0], images[1])


@needs_libero
def test_closing_a_task_frees_its_render_context_so_exit_prints_no_traceback():
    import subprocess
    import sys

    child = ("from sofdata.sim.libero_env import LiberoTask\n"
             f"with LiberoTask('libero_goal', {TASK!r}, size=32, quality='lean') as env:\n"
             "    env.reset(init_index=0)\n"
             "    image = env.render()\n"
             "    ctx = env.raw.sim._render_context_offscreen\n"
             "print(image.shape, ctx.gl_ctx._context is None)\n")
    r = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, check=True)
    assert r.stdout.split()[-1] == "True"  # freed at close, not left to robosuite's __del__ at interpreter exit
    assert "Exception ignored" not in r.stderr and "TypeError" not in r.stderr, r.stderr
