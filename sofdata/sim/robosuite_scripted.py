"""Scripted operational-space plans for robosuite tasks, written once for every arm.

A plan is a generator of OSC_POSE delta actions that reads the simulator's poses at each step (object
bodies, sites, the end effector), so it closes the loop like a hand-written controller and never
depends on the arm: every target is a world position plus a yaw of the tool about the vertical, the
tool pointing down. The arms differ only in the frame of their grip site; ``Tool`` measures that
frame at reset (the axis the fingers close along), so a yaw of 0 means "fingers closing along world
y" on every arm.

``simulate_scripted`` runs a plan state-only from a seed and records the applied actions and the
flattened simulator state before each action and after the last one; a recorded episode is rendered
afterwards by setting those states (exact, no replay drift).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from sofdata.sim.robosuite_env import ACTION_SCALE, RobosuiteTask

Action = np.ndarray
Plan = Iterator[Action]
OPEN, CLOSE = -1.0, 1.0
# Gain from a position error (m) to an action: an error of 1/GAIN m asks for one full step (5 cm).
POS_GAIN = 1.0 / ACTION_SCALE[0]
ROT_GAIN = 1.0 / ACTION_SCALE[3]


def _rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec(mat: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(mat).as_rotvec()


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """``angle`` wrapped into [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


def yaw_of(mat: np.ndarray) -> float:
    """Yaw (rad) of a body's x axis in the horizontal plane."""
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


class Tool:
    """The arm's grip site pointing down, turned by a yaw about world z.

    At yaw 0 the fingers close along world y, whatever the arm: the down-pointing frame is built from the
    grip site's own axes at reset (its approach axis is its z; its fingers close along its x axis)."""

    def __init__(self, env: RobosuiteTask) -> None:
        self.env = env
        mat = env.eef_mat()
        fingers = env.finger_axis()
        # The grip-site axis the fingers close along (x on robosuite's grippers; measured, not assumed).
        k = int(np.argmax(np.abs(mat.T @ fingers)))
        # A down-pointing frame whose finger axis is world y: columns are the site's axes in world. Of the
        # two such frames (the fingers are symmetric) the one nearer the arm's start, so that yaw 0 needs
        # no half turn of the wrist (the Panda's last joint would reach its limit).
        target = np.zeros((3, 3))
        target[:, k] = (1.0 if mat[1, k] >= 0 else -1.0) * np.array([0.0, 1.0, 0.0])
        approach = int(np.argmax(np.abs(mat[2, :])))  # the site axis closest to vertical
        target[:, approach] = np.array([0.0, 0.0, np.sign(mat[2, approach])])
        last = 3 - k - approach
        target[:, last] = np.cross(target[:, (last + 1) % 3], target[:, (last + 2) % 3])
        self.base = target

    def mat(self, yaw: float) -> np.ndarray:
        return _rotz(yaw) @ self.base

    def action(self, target: np.ndarray, yaw: float, grip: float, speed: float = 1.0) -> Action:
        """The OSC_POSE delta action towards ``target`` (m, world) and ``yaw``, at most ``speed`` of a full
        step, with the gripper command ``grip`` (-1 open, +1 closed)."""
        env = self.env
        err = (np.asarray(target, dtype=np.float64) - env.eef_pos()) * POS_GAIN
        n = np.abs(err).max()
        if n > speed:
            err *= speed / n
        rot = _rotvec(self.mat(yaw) @ env.eef_mat().T) * ROT_GAIN
        rot = np.clip(rot, -1.0, 1.0)
        return np.concatenate([err, rot, [grip]]).astype(np.float32)

    def yaw_error(self, yaw: float) -> float:
        return float(np.linalg.norm(_rotvec(self.mat(yaw) @ self.env.eef_mat().T)))


def grasp_yaw(obj_yaw: float, symmetry: float = np.pi) -> float:
    """The tool yaw closing the fingers along the object's x axis (+ any multiple of ``symmetry``; the two
    fingers make every object symmetric under a half turn), nearest 0.

    Fingers close along world y at tool yaw 0, so along the object's x axis the tool yaw is obj_yaw - 90 deg."""
    return wrap(obj_yaw - np.pi / 2, min(symmetry, np.pi))


def move(tool: Tool, target: Callable[[], np.ndarray] | np.ndarray, yaw: float, grip: float, *, tol: float = 0.01,
         yaw_tol: float = 0.08, speed: float = 1.0, max_steps: int = 80, min_steps: int = 0,
         ztol: float | None = None) -> Plan:
    """Actions towards a (possibly moving) target until within ``tol`` (and ``yaw_tol``) or ``max_steps``.

    ``ztol``: the height is done within ``ztol`` and ``tol`` applies to the horizontal distance only (a
    carry far from the base, where an arm sags a few centimetres below its goal, ends when it is over it)."""
    get = target if callable(target) else (lambda: np.asarray(target))
    for i in range(max_steps):
        goal = get()
        err = goal - tool.env.eef_pos()
        near = (np.linalg.norm(err) < tol) if ztol is None else (np.linalg.norm(err[:2]) < tol and abs(err[2]) < ztol)
        if i >= min_steps and near and tool.yaw_error(yaw) < yaw_tol:
            return
        yield tool.action(goal, yaw, grip, speed)


def hold(tool: Tool, yaw: float, grip: float, steps: int, target: np.ndarray | None = None) -> Plan:
    """Stay (at ``target``, else where the tool is now) for ``steps`` with the gripper command ``grip``."""
    here = tool.env.eef_pos() if target is None else np.asarray(target)
    for _ in range(steps):
        yield tool.action(here, yaw, grip, speed=0.5)


# --- the plans -----------------------------------------------------------------------------------------------

class PlanFailed(Exception):
    """A plan gave up (e.g. no grasp after its retries): the episode is a failure."""


def _pick(tool: Tool, body: str, obj, *, yaw: float, grasp_dz: float = 0.0, lift: float = 0.12,
          hover: float = 0.1, tries: int = 2, state: dict) -> Plan:
    """Hover above the body, descend open, close, check the grasp, lift; retried ``tries`` times."""
    env = tool.env
    for attempt in range(tries):
        state["phase"] = f"reach{attempt}"
        yield from move(tool, lambda: env.body_pos(body) + [0, 0, hover], yaw, OPEN, tol=0.015, max_steps=100)
        state["phase"] = f"descend{attempt}"
        yield from move(tool, lambda: env.body_pos(body) + [0, 0, grasp_dz], yaw, OPEN, tol=0.006, speed=0.5,
                        max_steps=60)
        state["phase"] = f"close{attempt}"
        yield from hold(tool, yaw, CLOSE, 12)
        if env.grasping(obj):
            state["phase"] = "lift"
            top = env.eef_pos() + [0, 0, lift]
            yield from move(tool, top, yaw, CLOSE, tol=0.02, max_steps=60)
            if env.grasping(obj):
                return
        state["phase"] = f"reopen{attempt}"
        up = env.eef_pos() + [0, 0, 0.06]
        yield from move(tool, up, yaw, OPEN, tol=0.02, max_steps=30)
    raise PlanFailed(f"no grasp of {body} after {tries} tries")


def plan_lift(tool: Tool, state: dict) -> Plan:
    env = tool.env.env
    body = env.cube.root_body
    yaw = grasp_yaw(yaw_of(tool.env.body_mat(body)), np.pi / 2)
    yield from _pick(tool, body, env.cube, yaw=yaw, grasp_dz=-0.005, state=state)
    yield from hold(tool, yaw, CLOSE, 20)


def plan_stack(tool: Tool, state: dict) -> Plan:
    env = tool.env.env
    a, b = env.cubeA.root_body, env.cubeB.root_body
    yaw = grasp_yaw(yaw_of(tool.env.body_mat(a)), np.pi / 2)
    yield from _pick(tool, a, env.cubeA, yaw=yaw, grasp_dz=-0.005, lift=0.1, state=state)
    # The cube hangs from the grip site by a fixed offset; place its centre over B's centre.
    offset = tool.env.body_pos(a) - tool.env.eef_pos()
    half_a, half_b = float(env.cubeA.size[2]), float(env.cubeB.size[2])
    state["phase"] = "carry"
    above = lambda: tool.env.body_pos(b) - offset + [0, 0, half_b + half_a + 0.06]
    yield from move(tool, above, yaw, CLOSE, tol=0.01, max_steps=100)
    state["phase"] = "lower"
    place = lambda: tool.env.body_pos(b) - offset + [0, 0, half_b + half_a + 0.008]
    yield from move(tool, place, yaw, CLOSE, tol=0.005, speed=0.4, max_steps=60)
    state["phase"] = "release"
    yield from hold(tool, yaw, OPEN, 10)
    state["phase"] = "retreat"
    yield from move(tool, tool.env.eef_pos() + [0, 0, 0.08], yaw, OPEN, tol=0.02, max_steps=40)


def narrow_yaw(env: RobosuiteTask, obj) -> float:
    """The tool yaw closing the fingers across the object's narrowest horizontal extent, from its collision
    geoms' bounding boxes as placed now (36 directions over a half turn)."""
    m, d = env.sim.model, env.sim.data
    ids = [m.geom_name2id(g) for g in obj.contact_geoms]
    half = [np.asarray(m.geom_aabb[i][3:], dtype=np.float64) for i in ids]
    centre = np.mean([d.geom_xpos[i] for i in ids], axis=0)
    best, best_width = 0.0, np.inf
    for a in np.linspace(0.0, np.pi, 36, endpoint=False):
        u = np.array([np.cos(a), np.sin(a), 0.0])
        width = 0.0
        for i, h in zip(ids, half):
            mat = d.geom_xmat[i].reshape(3, 3)
            reach = float(np.abs(u @ mat) @ h)  # half extent of the geom's box along u
            off = float(u @ (d.geom_xpos[i] - centre))
            width = max(width, abs(off) + reach)
        if width < best_width:
            best, best_width = a, width
    return wrap(best - np.pi / 2, np.pi)


GRASP_BELOW_TOP = 0.04


def plan_pick_place(tool: Tool, state: dict) -> Plan:
    """PickPlace<Object>: grasp the object across its narrow side, carry it over its quadrant of the second
    bin high enough to clear the bins' walls, lower it, let go and rise (success needs the hand away)."""
    rs_env, env = tool.env.env, tool.env
    obj = rs_env.objects[rs_env.object_id]
    body = obj.root_body
    yaw = narrow_yaw(env, obj)
    # Tall objects (the cereal box) are taken near their top, the fingers' length below it, so that the
    # hand stays above the bin's walls: the centre, or the top less 4 cm where that is higher.
    m = env.sim.model
    top = max(float(env.sim.data.geom_xpos[m.geom_name2id(g)][2] + m.geom_aabb[m.geom_name2id(g)][5])
              for g in obj.contact_geoms)
    grasp_dz = max(0.0, top - GRASP_BELOW_TOP - env.body_pos(body)[2])
    yield from _pick(tool, body, obj, yaw=yaw, grasp_dz=grasp_dz, lift=0.15, hover=0.12 + grasp_dz, state=state)
    goal = np.asarray(rs_env.target_bin_placements[rs_env.object_id], dtype=np.float64).copy()
    # The quadrant's far corner is at the edge of the arms' reach (the Panda sags 4 cm there and stalls):
    # aim at the part of the quadrant nearest the arm's base, the object's radius and 1.5 cm inside its edges.
    half = np.asarray(rs_env.bin_size[:2], dtype=np.float64) / 4
    toward = np.sign(env.body_pos(env.arm.robot_model.root_body)[:2] - goal[:2])
    goal[:2] += toward * np.maximum(0.0, half - (float(obj.horizontal_radius) + 0.015))
    offset = env.body_pos(body) - env.eef_pos()
    cruise = max(env.eef_pos()[2], goal[2] + 0.2)
    state["phase"] = "carry"
    yield from move(tool, lambda: np.array([*(goal[:2] - offset[:2]), cruise]), yaw, CLOSE, tol=0.02, ztol=0.06,
                    max_steps=120)
    state["phase"] = "lower"
    bottom = -float(obj.bottom_offset[2])  # body centre above the object's bottom
    drop = np.array([*(goal[:2] - offset[:2]), goal[2] + bottom + 0.03 - offset[2]])
    yield from move(tool, drop, yaw, CLOSE, tol=0.01, speed=0.6, max_steps=60)
    state["phase"] = "release"
    yield from hold(tool, yaw, OPEN, 8)
    state["phase"] = "retreat"
    yield from move(tool, env.eef_pos() + [0, 0, 0.15], yaw, OPEN, tol=0.02, max_steps=40)


NUT_CRUISE = 0.25


def plan_nut(tool: Tool, state: dict) -> Plan:
    """NutAssembly<Round|Square>: take the nut by its handle (fingers across it), lift it, turn it square to
    the pegs, carry its centre over its peg, lower it round the peg, let go and rise."""
    rs_env, env = tool.env.env, tool.env
    nut = rs_env.nuts[rs_env.nut_id]
    body, handle = nut.root_body, nut.important_sites["handle"]
    peg = rs_env.sim.model.body_id2name([rs_env.peg1_body_id, rs_env.peg2_body_id][rs_env.nut_id])
    nut_yaw = yaw_of(env.body_mat(body))
    yaw = grasp_yaw(nut_yaw + np.pi / 2)  # fingers across the handle (which runs along the nut's x)
    for attempt in range(2):
        state["phase"] = f"reach{attempt}"
        yield from move(tool, lambda: env.site_pos(handle) + [0, 0, 0.1], yaw, OPEN, tol=0.012, max_steps=100)
        state["phase"] = f"descend{attempt}"
        yield from move(tool, lambda: env.site_pos(handle) + [0, 0, 0.0], yaw, OPEN, tol=0.006, speed=0.5,
                        max_steps=60)
        state["phase"] = f"close{attempt}"
        yield from hold(tool, yaw, CLOSE, 12)
        if env.grasping(nut):
            break
        yield from move(tool, env.eef_pos() + [0, 0, 0.06], yaw, OPEN, tol=0.02, max_steps=30)
    else:
        raise PlanFailed("no grasp of the nut's handle")
    state["phase"] = "lift"
    yield from move(tool, env.eef_pos() + [0, 0, 0.15], yaw, CLOSE, tol=0.02, max_steps=60)
    # Turn the nut square to the pegs (a multiple of 90 degrees from its yaw now) with its handle towards the
    # arm's base as far as a turn of at most 135 degrees allows: the hand then holds the nut over the peg
    # from the near side (from the far side the Panda's hand stalls 2-3 cm short of it, at its reach).
    now = yaw_of(env.body_mat(body))
    base = env.body_pos(env.arm.robot_model.root_body)[:2] - env.body_pos(peg)[:2]
    base /= max(np.linalg.norm(base), 1e-9)
    turns = [wrap(-now, np.pi / 2) + k * np.pi / 2 for k in range(-2, 3)]
    turns = [t for t in turns if abs(t) <= 0.75 * np.pi + 1e-9]
    turn = max(turns, key=lambda t: (round(float(np.array([np.cos(now + t), np.sin(now + t)]) @ base), 3), -abs(t)))
    state["phase"] = "turn"
    yaw2 = yaw + turn
    yield from move(tool, env.eef_pos(), yaw2, CLOSE, tol=0.02, yaw_tol=0.05, max_steps=60)
    offset = env.body_pos(body) - env.eef_pos()
    peg_pos = env.body_pos(peg)
    table_z = float(rs_env.table_offset[2])
    # Over the pegs (their tops are 0.15 m above the table) with the nut 0.25 m above the table.
    cruise = table_z + NUT_CRUISE - offset[2]
    state["phase"] = "rise"
    yield from move(tool, np.array([*env.eef_pos()[:2], cruise]), yaw2, CLOSE, tol=0.02, max_steps=40)
    state["phase"] = "carry"
    yield from move(tool, np.array([*(peg_pos[:2] - offset[:2]), cruise]), yaw2, CLOSE, tol=0.008, ztol=0.04,
                    max_steps=120)

    def over_peg(nut_z: float):  # the hand target putting the nut's centre (as it hangs now) at the peg, at nut_z
        return lambda: env.eef_pos() + np.array([*(peg_pos[:2] - env.body_pos(body)[:2]), nut_z - env.body_pos(body)[2]])

    state["phase"] = "align"  # just above the peg's top, centred on it closely (the ring clears it by 1 cm)
    yield from move(tool, over_peg(table_z + 0.18), yaw2, CLOSE, tol=0.004, speed=0.5, max_steps=60)
    state["phase"] = "lower"
    yield from move(tool, over_peg(table_z + 0.02), yaw2, CLOSE, tol=0.008, speed=0.3, max_steps=80)
    state["phase"] = "release"
    yield from hold(tool, yaw2, OPEN, 8)
    state["phase"] = "retreat"
    yield from move(tool, env.eef_pos() + [0, 0, 0.12], yaw2, OPEN, tol=0.02, max_steps=40)


PLANS: dict[str, Callable[[Tool, dict], Plan]] = {
    "Lift": plan_lift,
    "Stack": plan_stack,
    "PickPlaceCan": plan_pick_place,
    "PickPlaceMilk": plan_pick_place,
    "PickPlaceBread": plan_pick_place,
    "PickPlaceCereal": plan_pick_place,
    "NutAssemblyRound": plan_nut,
    "NutAssemblySquare": plan_nut,
}


# The tasks measured on 20 seeds of both the Panda and the Sawyer, each at >= 80% (docs/results/robosuite.md).
DEFAULT_TASKS = ("Lift", "Stack", "PickPlaceCan", "NutAssemblyRound", "NutAssemblySquare")


def scripted_tasks() -> list[str]:
    return list(PLANS)


@dataclass
class ScriptedEpisode:
    actions: np.ndarray  # (T,7) float32, as applied
    states: np.ndarray  # (T+1,S) float64 flattened simulator states (before each action, then the last)
    success: bool
    seed: int
    phase: str
    proprio: dict[str, np.ndarray]  # (T+1,k) per key: the arm's own state at each recorded state


def proprio(env: RobosuiteTask) -> dict[str, np.ndarray]:
    """The arm's state now: grip-site position and orientation (x, y, z, w), joint and gripper positions."""
    from scipy.spatial.transform import Rotation

    qpos = env.sim.data.qpos
    return {"eef_pos": env.eef_pos(), "eef_quat": Rotation.from_matrix(env.eef_mat()).as_quat(),
            "joint_pos": np.asarray(qpos[env.arm._ref_joint_pos_indexes], dtype=np.float64),
            "gripper_qpos": np.asarray(qpos[env.arm._ref_gripper_joint_pos_indexes], dtype=np.float64)}


def simulate_scripted(env: RobosuiteTask, seed: int, max_steps: int | None = None) -> ScriptedEpisode:
    """The task's plan from a fresh reset drawn from ``seed``, state-only, until success (then stop) or
    ``max_steps`` or the plan's end."""
    plan_fn = PLANS.get(env.task)
    if plan_fn is None:
        from sofdata.errors import ConfigError

        raise ConfigError(f"no scripted plan for robosuite task {env.task!r}; scripted: {', '.join(PLANS)}")
    env.reset(seed)
    limit = max_steps or env.max_steps
    tool = Tool(env)
    state = {"phase": "start"}
    actions, states, props, success = [], [env.get_state()], [proprio(env)], False
    try:
        for action in plan_fn(tool, state):
            success = env.step(action)
            actions.append(action)
            states.append(env.get_state())
            props.append(proprio(env))
            if success or len(actions) >= limit:
                break
    except PlanFailed:
        pass
    if not actions:
        actions.append(np.zeros(7, np.float32))
        success = env.step(actions[0])
        states.append(env.get_state())
        props.append(proprio(env))
    return ScriptedEpisode(np.stack(actions).astype(np.float32), np.stack(states), bool(success), seed,
                           state["phase"], {k: np.stack([p[k] for p in props]) for k in props[0]})
