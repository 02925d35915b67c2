"""Scripted LIBERO-GOAL policies written from object and fixture poses in the simulator.

Each task is a short plan of primitives -- approach, grasp, lift, carry, place, push, pull, turn --
executed by a proportional controller on the end-effector (OSC_POSE deltas: 5 cm and 0.5 rad per unit
action) while the gripper points down. Targets are read from the simulator when a phase starts
(objects move), so one plan serves every placement of the scene.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sofdata.errors import ConfigError

POS_GAIN = 20.0  # action per metre of position error (saturates at 5 cm)
ROT_GAIN = 2.0  # action per radian of orientation error
OPEN, CLOSE = -1.0, 1.0


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _mat_to_rotvec(m: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(m).as_rotvec()


def _yaw_mat(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Phase:
    """Move the gripper to ``target(env)`` (evaluated at the phase's first step) with the gripper at
    ``grip``; done within ``tol`` metres or after ``steps`` steps (``hold`` phases wait ``steps``)."""

    name: str
    target: Callable[[Ctx], np.ndarray] | None
    grip: float
    steps: int = 60
    tol: float = 0.01
    hold: bool = False
    yaw: Callable[[Ctx], float] | None = None
    speed: float = 1.0
    # Gripper orientation (world 3x3: columns = the gripper's x, y (finger closing), z (tool) axes),
    # evaluated at the phase's first step and kept by later phases until one sets it or a yaw again.
    ori: Callable[[Ctx], np.ndarray] | None = None


@dataclass
class Ctx:
    """What a plan reads: the environment and values remembered between phases."""

    env: object
    memo: dict = field(default_factory=dict)

    def obj(self, name: str) -> np.ndarray:
        return self.env.body_pos(name)

    def site(self, name: str) -> np.ndarray:
        return self.env.site_pos(name)

    def eef(self) -> np.ndarray:
        return self.env.eef_pos()

    def model(self):
        return self.env.raw.sim.model._model

    def data(self):
        return self.env.raw.sim.data._data

    def body_xmat(self, body: str) -> np.ndarray:
        return np.asarray(self.data().body(body).xmat).reshape(3, 3).copy()

    def geom(self, name: str) -> np.ndarray:
        return np.asarray(self.data().geom(name).xpos, dtype=np.float64).copy()

    def joint_qpos(self, joint: str) -> float:
        return float(self.data().joint(joint).qpos[0])

    def joint_axis(self, joint: str) -> np.ndarray:
        """The joint's axis in world coordinates."""
        return np.asarray(self.data().joint(joint).xaxis, dtype=np.float64).copy()


class ScriptedLibero:
    """Runs a plan phase by phase; ``__call__(env) -> action (7,)``, ``done`` once the plan is over."""

    def __init__(self, env, plan: list[Phase]) -> None:
        self.env, self.plan = env, plan
        self.ctx = Ctx(env)
        self.i, self.t, self._target, self._yaw, self._ori = 0, 0, None, 0.0, None
        self.base_ori = np.asarray(env.raw.sim.data.get_site_xmat("gripper0_grip_site")).reshape(3, 3).copy()
        self.base_ori = self._downward(self.base_ori)
        # the fingers close along the grip site's x axis: its heading at yaw 0, for plans that aim it
        self.ctx.memo["closing0"] = float(np.arctan2(self.base_ori[1, 0], self.base_ori[0, 0]))

    @staticmethod
    def _downward(m: np.ndarray) -> np.ndarray:
        """The start orientation with its tool axis exactly vertical (keeps its yaw)."""
        yaw = np.arctan2(m[1, 0], m[0, 0])
        down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
        return _yaw_mat(yaw) @ down

    @property
    def done(self) -> bool:
        return self.i >= len(self.plan)

    def __call__(self) -> np.ndarray:
        if self.done:
            return np.array([0, 0, 0, 0, 0, 0, self.plan[-1].grip if self.plan else OPEN], dtype=np.float64)
        ph = self.plan[self.i]
        if self.t == 0:
            self._target = ph.target(self.ctx) if ph.target is not None else self.ctx.eef()
            if ph.yaw is not None:
                self._yaw, self._ori = float(ph.yaw(self.ctx)), None
            if ph.ori is not None:
                self._ori = np.asarray(ph.ori(self.ctx), dtype=np.float64)
        self.t += 1
        eef = self.ctx.eef()
        err = self._target - eef
        action = np.zeros(7)
        action[:3] = np.clip(err * POS_GAIN * ph.speed, -ph.speed, ph.speed)
        cur = np.asarray(self.env.raw.sim.data.get_site_xmat("gripper0_grip_site")).reshape(3, 3)
        want = self._ori if self._ori is not None else _yaw_mat(self._yaw) @ self.base_ori
        action[3:6] = np.clip(_mat_to_rotvec(want @ cur.T) * ROT_GAIN, -1, 1)
        action[6] = ph.grip
        if (not ph.hold and np.linalg.norm(err) < ph.tol) or self.t >= ph.steps:
            self.i, self.t = self.i + 1, 0
        return action


# --- plans -----------------------------------------------------------------------------------------

def _at(fn: Callable[[Ctx], np.ndarray], dx=0.0, dy=0.0, dz=0.0) -> Callable[[Ctx], np.ndarray]:
    return lambda c: fn(c) + np.array([dx, dy, dz])


def _remember_offset(key: str, obj: str) -> Callable[[Ctx], np.ndarray]:
    """A hold target that also records the gripper-to-object offset at grasp time."""

    def target(c: Ctx) -> np.ndarray:
        c.memo[key] = c.eef() - c.obj(obj)
        return c.eef()

    return target


def _held(obj: str, target: Callable[[Ctx], np.ndarray]) -> Callable[[Ctx], np.ndarray]:
    """``target`` with the gripper-to-object offset (memo "grasp") read again first: where the held
    object hangs in the fingers now."""

    def at(c: Ctx) -> np.ndarray:
        c.memo["grasp"] = c.eef() - c.obj(obj)
        return target(c)

    return at


def _carry(key: str, place: Callable[[Ctx], np.ndarray], dz: float) -> Callable[[Ctx], np.ndarray]:
    """Gripper target that brings the held object's origin to ``place`` + dz."""
    return lambda c: place(c) + c.memo[key] + np.array([0.0, 0.0, dz])


def pick_place(obj: str, place: Callable[[Ctx], np.ndarray], *,
               grasp: tuple[float, float, float] | Callable[[Ctx], np.ndarray],
               lift: float = 0.15, release_dz: float = 0.03, carry_z: float | None = None,
               yaw: Callable[[Ctx], float] | None = None, carry_speed: float = 0.5,
               measure_held: bool = False) -> list[Phase]:
    """Approach above ``obj`` (+grasp offset, a vector or read from the simulator when the approach
    starts), descend, close, lift, carry above ``place``, lower, open, lift.

    The carry and the lower phases bring the object where the gripper-to-object offset says it is:
    the offset at grasp time, or, with ``measure_held``, the offset read again when each of them
    starts (an object held by its wall, like a mug, swings 2-3 cm in the fingers as it leaves the
    table, which the grasp-time offset does not know)."""
    if callable(grasp):
        def pre(c: Ctx) -> np.ndarray:
            c.memo[f"grasp-at-{obj}"] = np.asarray(grasp(c), dtype=np.float64)
            return c.obj(obj) + c.memo[f"grasp-at-{obj}"] + np.array([0, 0, 0.10])

        def at(c: Ctx) -> np.ndarray:
            return c.obj(obj) + c.memo[f"grasp-at-{obj}"]
    else:
        gx, gy, gz = grasp
        pre = _at(lambda c: c.obj(obj), gx, gy, gz + 0.10)
        at = _at(lambda c: c.obj(obj), gx, gy, gz)

    def up(c: Ctx) -> np.ndarray:
        e = c.eef()
        z = carry_z if carry_z is not None else e[2] + lift
        return np.array([e[0], e[1], z])

    def above_place(c: Ctx) -> np.ndarray:
        t = _carry("grasp", place, 0.0)(c)
        z = max(t[2] + 0.08, carry_z or 0.0, c.eef()[2])
        return np.array([t[0], t[1], z])

    lower = _carry("grasp", place, release_dz)
    if measure_held:
        above_place, lower = _held(obj, above_place), _held(obj, lower)
    return [
        Phase("pre-grasp", pre, OPEN, steps=80, tol=0.01, yaw=yaw),
        Phase("descend", at, OPEN, steps=50, tol=0.006, speed=0.5),
        Phase("close", _remember_offset("grasp", obj), CLOSE, steps=12, hold=True),
        Phase("lift", up, CLOSE, steps=80, tol=0.02, speed=carry_speed),
        Phase("carry", above_place, CLOSE, steps=120, tol=0.012, speed=carry_speed),
        Phase("lower", lower, CLOSE, steps=60, tol=0.008, speed=0.4),
        Phase("release", None, OPEN, steps=10, hold=True),
        Phase("retreat", lambda c: c.eef() + np.array([0.0, 0.0, 0.08]), OPEN, steps=30, tol=0.02),
    ]


def _box_yaw(obj: str) -> Callable[[Ctx], float]:
    """Gripper yaw that closes the fingers across the short horizontal side of a box-like object."""

    def yaw(c: Ctx) -> float:
        m = np.asarray(c.env.raw.sim.data.body_xmat[c.env.raw.obj_body_id[obj]]).reshape(3, 3)
        long_axis = m[:, 0]  # the cream cheese box is longest along its own x
        a = np.arctan2(long_axis[1], long_axis[0])
        # the fingers close along the gripper's y, world y at yaw 0: across a long axis along world x
        return float((a + np.pi / 2) % np.pi - np.pi / 2)

    return yaw


def _flat(v: np.ndarray) -> np.ndarray:
    """The horizontal part of ``v``, unit length."""
    v = np.array([v[0], v[1], 0.0])
    return v / max(np.linalg.norm(v), 1e-9)


def _body_collision_geoms(c: Ctx, body: str) -> list[int]:
    m = c.model()
    b = m.body(body).id
    adr, num = int(m.body_geomadr[b]), int(m.body_geomnum[b])
    return [g for g in range(adr, adr + num) if m.geom_contype[g] or m.geom_conaffinity[g]]


def drawer_direction(c: Ctx, joint: str) -> np.ndarray:
    """Horizontal unit vector a LIBERO cabinet drawer slides out along (it opens at negative qpos)."""
    return _flat(-c.joint_axis(joint))


def drawer_handle(c: Ctx, body: str, joint: str) -> np.ndarray:
    """Centre of the drawer's handle bar: its collision geom that stands out farthest along the opening."""
    d = drawer_direction(c, joint)
    geoms = _body_collision_geoms(c, body)
    xpos = c.data().geom_xpos
    return np.asarray(xpos[max(geoms, key=lambda g: float(xpos[g] @ d))], dtype=np.float64).copy()


def facing(d: np.ndarray, tilt: float = 0.0) -> np.ndarray:
    """Gripper orientation (grip-site frame) with the tool axis pointing along ``-d`` (horizontal), tipped
    ``tilt`` radians down, and the fingers closing in the vertical plane through ``d``: the pose that
    takes a horizontal bar (a drawer handle) from the side ``d`` points to."""
    d, up = _flat(d), np.array([0.0, 0.0, 1.0])
    z = -np.cos(tilt) * d - np.sin(tilt) * up
    # The Panda's fingers close along the grip site's x axis; this sign of the (symmetric) fingers
    # keeps its last joint inside its range.
    x = np.sin(tilt) * d - np.cos(tilt) * up
    return np.column_stack([x, np.cross(z, x), z])


def open_drawer(level: str, cabinet: str = "wooden_cabinet_1", pull: float = 0.17, tilt: float = 0.0,
                pull_speed: float = 0.35, reach_speed: float = 0.4, back_off: float = 0.08) -> list[Phase]:
    """Take the drawer's handle bar from the front with the tool horizontal (fingers closing vertically
    across the bar), pull it ``pull`` metres out along the drawer's rail, let go and back off.

    From above there is no way in: the cabinet's top board overhangs the top handle and the top
    handle stands over the middle one. Rail and handle are read from the simulator, so any cabinet
    placement works; what stands on the table in front of the drawer can still block the hand."""
    body, joint = f"{cabinet}_cabinet_{level}", f"{cabinet}_{level}_level"

    def d(c: Ctx) -> np.ndarray:
        return drawer_direction(c, joint)

    def handle(c: Ctx) -> np.ndarray:
        return drawer_handle(c, body, joint)

    def remember(c: Ctx) -> np.ndarray:
        c.memo["handle"], c.memo["rail"] = handle(c), d(c)
        return c.eef()

    return [
        Phase("rise", lambda c: np.array([*c.eef()[:2], max(c.eef()[2], handle(c)[2] + 0.05)]), OPEN, steps=40,
              tol=0.03),
        Phase("face-handle", lambda c: handle(c) + 0.12 * (np.cos(tilt) * d(c) + np.array([0, 0, np.sin(tilt)])),
              OPEN, steps=90, tol=0.015, ori=lambda c: facing(d(c), tilt)),
        # the bar 1 cm deep between the pads (they reach past the grip site)
        Phase("reach", lambda c: handle(c) - 0.01 * (np.cos(tilt) * d(c) + np.array([0, 0, np.sin(tilt)])), OPEN,
              steps=50, tol=0.006, speed=reach_speed),
        Phase("grip", remember, CLOSE, steps=12, hold=True),
        Phase("pull", lambda c: c.memo["handle"] + pull * c.memo["rail"], CLOSE, steps=90, tol=0.01,
              speed=pull_speed),
        Phase("release", None, OPEN, steps=8, hold=True),
        Phase("back-off", lambda c: c.eef() + back_off * c.memo["rail"], OPEN, steps=30, tol=0.02),
    ]


def leaning(closing: np.ndarray, lean: np.ndarray, tilt: float) -> np.ndarray:
    """Gripper orientation (grip-site frame) with the fingers closing along the horizontal ``closing``
    and the tool tipped ``tilt`` radians off vertical so that the hand leans toward ``lean`` (horizontal,
    across ``closing``): the tool points down and away from ``lean``."""
    x, up = _flat(closing), np.array([0.0, 0.0, 1.0])
    side = _flat(lean - (lean @ x) * x)
    z = -np.cos(tilt) * up - np.sin(tilt) * side
    return np.column_stack([x, np.cross(z, x), z])


def pick_leaning(obj: str, place: Callable[[Ctx], np.ndarray], *, wall: Callable[[Ctx], np.ndarray],
                 lean: Callable[[Ctx], np.ndarray], tilt: float, radius: float, height: float,
                 approach: float = 0.08, slide: float = 0.03, hover: float = 0.06, carry_z: float = 1.2,
                 release_dz: float = 0.02) -> list[Phase]:
    """Pick a dish by its wall from under an overhang and put it at ``place``: the fingers close
    across the wall on side ``wall(c)`` (a horizontal unit vector from the dish's axis), ``radius``
    out and ``height`` above its origin, with the tool tipped ``tilt`` so the hand leans toward
    ``lean(c)`` -- out from under what overhangs the dish. The hand comes to ``hover`` metres above
    a point ``approach`` metres back along the tool, down to it, in along the tool, closes, goes back
    out the same way and ``slide`` metres further toward ``lean`` (the dish's far side clears the
    overhang), rises to ``carry_z``, carries, lowers the dish to ``place`` + ``release_dz``, lets go."""

    def setup(c: Ctx) -> np.ndarray:
        w = _flat(wall(c))
        r = leaning(w, lean(c), tilt)
        c.memo["lean-ori"], c.memo["lean-out"], c.memo["lean-dir"] = r, -r[:, 2], _flat(lean(c))
        c.memo["lean-at"] = c.obj(obj) + radius * w + np.array([0.0, 0.0, height])
        return pre(c) + np.array([0.0, 0.0, hover])

    def pre(c: Ctx) -> np.ndarray:
        return c.memo["lean-at"] + approach * c.memo["lean-out"]

    def grip(c: Ctx) -> np.ndarray:
        c.memo["lean-grasp"] = c.eef() - c.obj(obj)
        return c.eef()

    def above(c: Ctx) -> np.ndarray:
        t = place(c) + c.memo["lean-grasp"]
        return np.array([t[0], t[1], max(carry_z, t[2] + 0.05)])

    return [
        Phase("over-dish", setup, OPEN, steps=80, tol=0.015, ori=lambda c: c.memo["lean-ori"]),
        Phase("down-to-dish", pre, OPEN, steps=40, tol=0.01, speed=0.6),
        Phase("in-along-tool", lambda c: c.memo["lean-at"], OPEN, steps=40, tol=0.006, speed=0.5),
        Phase("close", grip, CLOSE, steps=10, hold=True),
        Phase("out-from-under", lambda c: pre(c) + slide * c.memo["lean-dir"], CLOSE, steps=40, tol=0.012,
              speed=0.6),
        Phase("up", lambda c: np.array([*c.eef()[:2], carry_z]), CLOSE, steps=40, tol=0.02, speed=0.8),
        Phase("carry", above, CLOSE, steps=80, tol=0.012, speed=0.7),
        Phase("lower", lambda c: place(c) + c.memo["lean-grasp"] + np.array([0.0, 0.0, release_dz]), CLOSE,
              steps=40, tol=0.008, speed=0.5),
        Phase("release", None, OPEN, steps=10, hold=True),
        Phase("retreat", lambda c: c.eef() + 0.06 * c.memo["lean-out"] + np.array([0.0, 0.0, 0.04]), OPEN,
              steps=30, tol=0.02),
    ]


KNOB_DZ = 0.012  # grip site over the lever's centre (measured: 0.004 stalls the knob, so does 0.018)


def turn_knob(knob: str = "flat_stove_1_button", lever: str = "flat_stove_1_g22", reach: float = 0.032,
              push: float = 0.07) -> list[Phase]:
    """Turn a stove knob on: with the gripper closed, come down beside the knob's lever ``reach`` metres
    out from its hinge and push it round the positive way (LIBERO's ``Turnon``: hinge >= 0.5 rad)."""

    def remember(c: Ctx) -> np.ndarray:
        hinge = np.asarray(c.data().body(knob).xpos, dtype=np.float64)
        r = _flat(c.geom(lever) - hinge)
        c.memo["at"] = hinge + reach * r + np.array([0, 0, c.geom(lever)[2] - hinge[2]])
        c.memo["tangent"] = _flat(np.cross(c.joint_axis(knob), r))
        return c.memo["at"] - 0.05 * c.memo["tangent"] + np.array([0, 0, 0.10])

    return [
        Phase("above-knob", remember, CLOSE, steps=100, tol=0.01),
        Phase("lower", lambda c: c.memo["at"] - 0.05 * c.memo["tangent"] + np.array([0, 0, KNOB_DZ]), CLOSE,
              steps=50, tol=0.006, speed=0.5),
        Phase("push", lambda c: c.memo["at"] + push * c.memo["tangent"] + np.array([0, 0, KNOB_DZ]), CLOSE,
              steps=90, tol=0.008, speed=0.6),
        Phase("lift", lambda c: c.eef() + np.array([0, 0, 0.08]), CLOSE, steps=30, tol=0.02),
    ]


def _rotate_about(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).apply(v)


def grasp_turn_knob(knob: str = "flat_stove_1_button", lever: str = "flat_stove_1_g22", reach: float = 0.035,
                    dz: float = 0.012, turn: float = 0.8, pieces: int = 4) -> list[Phase]:
    """Turn a stove knob on by holding its lever: the open fingers come down across the lever ``reach``
    metres out from the hinge (closing along the lever's tangent), close on it, and the hand carries
    the lever round the hinge ``turn`` radians the positive way in ``pieces`` arcs, turning its yaw
    with it; then it lets go and rises. Holding the lever, not pushing it, keeps the contact from
    sliding over the lever's top edge, where a push stalls (LIBERO-10's kitchen scene 3)."""

    def hinge(c: Ctx) -> np.ndarray:
        return np.asarray(c.data().body(knob).xpos, dtype=np.float64).copy()

    def setup(c: Ctx) -> np.ndarray:
        h, axis = hinge(c), c.joint_axis(knob)
        r = _flat(c.geom(lever) - h)
        c.memo["knob"] = {"hinge": h, "axis": axis, "r": r, "z": c.geom(lever)[2] - h[2] + dz}
        return at(c, 0.0) + np.array([0, 0, 0.08])

    def at(c: Ctx, angle: float) -> np.ndarray:
        k = c.memo["knob"]
        return k["hinge"] + reach * _rotate_about(k["r"], k["axis"], angle) + np.array([0, 0, k["z"]])

    def yaw(c: Ctx, angle: float) -> float:
        k = c.memo["knob"]
        t = _flat(np.cross(k["axis"], _rotate_about(k["r"], k["axis"], angle)))  # the fingers close along it
        return _half_turn(float(np.arctan2(t[1], t[0])) - c.memo["closing0"])

    phases = [
        Phase("above-lever", setup, OPEN, steps=100, tol=0.01, yaw=lambda c: yaw(c, 0.0)),
        Phase("down-to-lever", lambda c: at(c, 0.0), OPEN, steps=40, tol=0.005, speed=0.5),
        Phase("hold-lever", None, CLOSE, steps=10, hold=True),
    ]
    for j in range(1, pieces + 1):
        a = turn * j / pieces
        phases.append(Phase(f"turn-{j}", lambda c, a=a: at(c, a), CLOSE, steps=25, tol=0.004, speed=0.5,
                            yaw=lambda c, a=a: yaw(c, a)))
    return phases + [
        Phase("let-go", None, OPEN, steps=8, hold=True),
        Phase("off-lever", lambda c: c.eef() + np.array([0, 0, 0.08]), OPEN, steps=30, tol=0.02),
    ]


def push_to(obj: str, goal: Callable[[Ctx], np.ndarray], *, rim: float, stages: int = 2) -> list[Phase]:
    """Slide a dish (``obj``, inner rim radius ``rim``) along the table until its centre is at ``goal``:
    the closed gripper comes down inside the dish, just above its floor, and drags it by the inner
    wall of the rim on the goal's side. After each of ``stages`` strokes it lifts, reads the dish's new
    position and aims the next stroke from there (nothing needs to be free behind the dish)."""

    def floor(c: Ctx) -> float:
        xpos = c.data().geom_xpos
        # the dish's floor: its collision geom nearest the centre (in plan)
        o = c.obj(obj)
        geoms = _body_collision_geoms(c, _main_body(c, obj))
        return float(xpos[min(geoms, key=lambda g: float(np.linalg.norm((xpos[g] - o)[:2])))][2])

    def inside(c: Ctx) -> np.ndarray:
        o = c.obj(obj)
        c.memo["dir"] = _flat(goal(c) - o)
        return np.array([o[0], o[1], floor(c) - 0.006]) - 0.02 * c.memo["dir"]

    phases: list[Phase] = []
    for k in range(stages):
        share = 1.0 / (stages - k)  # of what is left, this stroke covers

        def stroke(c: Ctx, share=share) -> np.ndarray:
            o, g = c.obj(obj), goal(c)
            aim = o + share * (g - o) + (rim - 0.005) * c.memo["dir"]
            return np.array([aim[0], aim[1], floor(c) - 0.006])

        phases += [
            # the hand (long along the fingers' closing axis, world y at yaw 0) turned across the stroke:
            # it stays clear of what stands behind the dish (the cabinet's handles)
            Phase(f"above-{k}", lambda c: inside(c) + np.array([0, 0, 0.08]), CLOSE, steps=100, tol=0.012,
                  yaw=lambda c: _half_turn(float(np.arctan2(c.memo["dir"][1], c.memo["dir"][0])))),
            # aimed a little below the dish's floor: the fingers press on it (the table holds it up)
            Phase(f"down-{k}", inside, CLOSE, steps=28, tol=0.006, speed=0.5),
            Phase(f"drag-{k}", stroke, CLOSE, steps=90, tol=0.012, speed=0.35),
            Phase(f"up-{k}", lambda c: c.eef() + np.array([0, 0, 0.07]), CLOSE, steps=25, tol=0.02),
        ]
    return phases


def _half_turn(yaw: float) -> float:
    """The same gripper yaw (its fingers are symmetric) within [-pi/2, pi/2)."""
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


def _main_body(c: Ctx, obj: str) -> str:
    m = c.model()
    import mujoco

    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(c.env.raw.obj_body_id[obj]))


def object_aabb(c: Ctx, obj: str) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box of an object's collision geoms (its main body and that body's children)."""
    m, d = c.model(), c.data()
    root = int(c.env.raw.obj_body_id[obj])
    bodies = [b for b in range(m.nbody) if b == root or m.body_parentid[b] == root]
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for b in bodies:
        for g in range(int(m.body_geomadr[b]), int(m.body_geomadr[b] + m.body_geomnum[b])):
            if not (m.geom_contype[g] or m.geom_conaffinity[g]):
                continue
            rot = d.geom_xmat[g].reshape(3, 3)
            if m.geom_type[g] == 7:  # mesh: its vertices
                mid = int(m.geom_dataid[g])
                v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]] @ rot.T + d.geom_xpos[g]
                lo, hi = np.minimum(lo, v.min(0)), np.maximum(hi, v.max(0))
                continue
            half = np.abs(rot) @ m.geom_size[g] if m.geom_type[g] == 6 else np.full(3, m.geom_rbound[g])
            lo, hi = np.minimum(lo, d.geom_xpos[g] - half), np.maximum(hi, d.geom_xpos[g] + half)
    return lo, hi


def top_grasp(obj: str, depth: float = 0.02) -> Callable[[Ctx], np.ndarray]:
    """Grasp offset: the object's axis (its origin in plan), ``depth`` below its top (cans, a pot's lid)."""

    def offset(c: Ctx) -> np.ndarray:
        _, hi = object_aabb(c, obj)
        return np.array([0.0, 0.0, hi[2] - depth - c.obj(obj)[2]])

    return offset


def _mug_side(c: Ctx, obj: str) -> np.ndarray:
    """Horizontal unit vector from a mug's axis to the side of its wall taken: away from the handle
    (the collision geom farthest from the axis), on the robot's side of the mug."""
    o = c.obj(obj)
    xpos = c.data().geom_xpos
    geoms = _body_collision_geoms(c, _main_body(c, obj))
    far = max(geoms, key=lambda g: float(np.linalg.norm((xpos[g] - o)[:2])))
    handle = _flat(xpos[far] - o)
    side = np.array([-handle[1], handle[0], 0.0])  # across the handle, either way
    return side if side[0] <= 0 else -side  # the one facing the robot (it stands at -x)


def rim_grasp(obj: str, wall: float = 0.044, below_top: float = 0.015) -> Callable[[Ctx], np.ndarray]:
    """Grasp offset on a mug's wall, ``wall`` out from its axis across from its handle."""

    def offset(c: Ctx) -> np.ndarray:
        _, hi = object_aabb(c, obj)
        u = _mug_side(c, obj)
        return wall * u + np.array([0.0, 0.0, hi[2] - below_top - c.obj(obj)[2]])

    return offset


def rim_yaw(obj: str, wrist_centred: bool = False) -> Callable[[Ctx], float]:
    """Gripper yaw that closes the fingers radially across the mug's wall at ``rim_grasp``'s side;
    with ``wrist_centred``, of the two yaws that do (half a turn apart), the one ``wrist_yaw`` picks."""

    def yaw(c: Ctx) -> float:
        u = _mug_side(c, obj)
        y = _half_turn(float(np.arctan2(u[1], u[0])) - c.memo["closing0"])
        return wrist_yaw(c, y) if wrist_centred else y

    return yaw


WRIST_JOINT = "robot0_joint7"


def wrist_yaw(c: Ctx, yaw: float) -> float:
    """Of ``yaw`` and ``yaw`` -+ pi (the same grasp: the fingers are symmetric), the one that leaves the
    Panda's last joint nearest the middle of its range (+-2.90 rad).

    With the tool vertical the last joint turns opposite to the hand's yaw, so a yaw change of ``d``
    moves it by about ``-d``; the arm's other vertical joints move it too as the hand crosses the
    table (up to ~1 rad from one side of LIVING_ROOM_SCENE5 to the other), so the middle, not the
    nearest turn, is kept: a carry to the far side then has room. Without this, ``_half_turn``'s
    yaw brought the joint to 2.56 rad at the second mug, and the carry to the right plate ran it into
    its limit (the hand lost its yaw and stopped 2-3 cm short)."""
    m, d = c.model(), c.data()
    j = m.joint(WRIST_JOINT)
    lo, hi = (float(v) for v in m.jnt_range[j.id])
    q = float(d.joint(WRIST_JOINT).qpos[0])
    cur = np.asarray(d.site("gripper0_grip_site").xmat).reshape(3, 3)
    now = float(np.arctan2(cur[1, 0], cur[0, 0])) - c.memo["closing0"]
    now = (now + np.pi) % (2 * np.pi) - np.pi
    middle = 0.5 * (lo + hi)

    def turn(y: float) -> float:  # the hand's yaw change, the short way round
        return (y - now + np.pi) % (2 * np.pi) - np.pi

    return min((yaw, yaw - np.pi, yaw + np.pi), key=lambda y: abs(q - turn(y) - middle))


def _top(obj_site: str) -> Callable[[Ctx], np.ndarray]:
    return lambda c: c.site(obj_site)


# The Panda's fingers close along world y (at yaw 0): grip the bowl's wall on its -y side, where the
# wall (5 mm thick) is 4.7-5.2 cm from the bowl's axis, 3-4.5 cm above its foot.
BOWL_GRASP = (0.0, -0.048, 0.03)

# The middle drawer's handle is taken with the tool tipped down: the hand stays above what stands in front.
DRAWER_TILT = 0.5
PLANS: dict[str, Callable[[], list[Phase]]] = {
    "open_the_middle_drawer_of_the_cabinet": lambda: open_drawer("middle", tilt=DRAWER_TILT),
    "open_the_top_drawer_and_put_the_bowl_inside": lambda: open_drawer(
        "top", pull=0.16, pull_speed=1.0, reach_speed=1.0) + pick_leaning(
            "akita_black_bowl_1", _at(_top("wooden_cabinet_1_top_region"), 0, 0, -0.03),
            wall=lambda c: np.array([-1.0, 0, 0]), lean=lambda c: np.array([0, 1.0, 0]), tilt=0.5,
            radius=0.048, height=0.03),
    "push_the_plate_to_the_front_of_the_stove": lambda: push_to(
        "plate_1", _top("main_table_stove_front_region"), rim=0.045),
    "turn_on_the_stove": lambda: turn_knob(),
    "put_the_bowl_on_the_plate": lambda: pick_place(
        "akita_black_bowl_1", lambda c: c.obj("plate_1") + np.array([0, 0, 0.01]), grasp=BOWL_GRASP),
    "put_the_bowl_on_the_stove": lambda: pick_place(
        "akita_black_bowl_1", _at(_top("flat_stove_1_cook_region"), 0, 0, 0.03), grasp=BOWL_GRASP),
    "put_the_bowl_on_top_of_the_cabinet": lambda: pick_place(
        "akita_black_bowl_1", _at(_top("wooden_cabinet_1_top_side"), 0, 0, 0.005), grasp=BOWL_GRASP,
        carry_z=1.30),
    "put_the_cream_cheese_in_the_bowl": lambda: pick_place(
        "cream_cheese_1", lambda c: c.obj("akita_black_bowl_1") + np.array([0, 0, 0.02]), grasp=(0.0, 0.0, -0.002),
        yaw=_box_yaw("cream_cheese_1")),
    "put_the_wine_bottle_on_top_of_the_cabinet": lambda: pick_place(
        "wine_bottle_1", _at(_top("wooden_cabinet_1_top_side"), 0, 0, 0.005), grasp=(0.0, 0.0, 0.12),
        carry_z=1.40),
    "put_the_wine_bottle_on_the_rack": lambda: pick_place(
        "wine_bottle_1", _at(_top("wine_rack_1_top_region"), 0, 0, -0.06), grasp=(0.0, 0.0, 0.12),
        carry_z=1.42),
}


# LIBERO-10 (the paper's 4 long-horizon tasks): two stages each, sequenced in one plan; the scene's
# prefix is part of LIBERO's task name.
LIBERO_10_PLANS: dict[str, Callable[[], list[Phase]]] = {
    "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket": lambda: [
        *pick_place("alphabet_soup_1", _at(_top("basket_1_contain_region"), 0, -0.03, 0.03), grasp=top_grasp(
            "alphabet_soup_1"), carry_z=0.72),
        *pick_place("tomato_sauce_1", _at(_top("basket_1_contain_region"), 0, 0.03, 0.03), grasp=top_grasp(
            "tomato_sauce_1"), carry_z=0.72)],
    "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it": lambda: [
        *grasp_turn_knob(turn=1.0),
        *pick_place("moka_pot_1", _at(_top("flat_stove_1_cook_region"), 0, 0, 0.03), grasp=top_grasp(
            "moka_pot_1", 0.025), carry_z=1.15)],
    "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate":
        lambda: [
            *pick_place("porcelain_mug_1", _at(lambda c: c.obj("plate_1"), 0, 0, 0.01), grasp=rim_grasp(
                "porcelain_mug_1"), yaw=rim_yaw("porcelain_mug_1"), carry_z=0.68, measure_held=True),
            # the right plate is at y ~ 0.3 m: the wrist is turned to where a carry there leaves it room
            *pick_place("white_yellow_mug_1", _at(lambda c: c.obj("plate_2"), 0, 0, 0.01), grasp=rim_grasp(
                "white_yellow_mug_1"), yaw=rim_yaw("white_yellow_mug_1", wrist_centred=True), carry_z=0.68,
                measure_held=True)],
    "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate":
        lambda: [
            *pick_place("porcelain_mug_1", _at(lambda c: c.obj("plate_1"), 0, 0, 0.01), grasp=rim_grasp(
                "porcelain_mug_1"), yaw=rim_yaw("porcelain_mug_1"), carry_z=0.68),
            *pick_place("chocolate_pudding_1", _at(_top("living_room_table_plate_right_region"), 0, 0, 0.02),
                        grasp=top_grasp("chocolate_pudding_1", 0.012), yaw=_box_yaw("chocolate_pudding_1"),
                        carry_z=0.62)],
}
PLANS.update(LIBERO_10_PLANS)


def plan_for(task: str) -> list[Phase]:
    if task not in PLANS:
        raise ConfigError(f"no scripted policy for LIBERO task {task!r}; scripted: {', '.join(sorted(PLANS))}")
    return PLANS[task]()


def scripted_tasks() -> list[str]:
    return sorted(PLANS)


SETTLE_STEPS = 10  # no-op steps after a random reset so objects rest before the episode starts


@dataclass
class ScriptedEpisode:
    states: np.ndarray  # (T+1,S) flattened MuJoCo states, the first is the episode's start
    actions: np.ndarray  # (T,7) float64
    obs: list[dict]  # T+1 robosuite observations (low-dim)
    success: bool
    seed: int
    phase: str  # the phase reached (for failure reports)


def simulate_scripted(env, seed: int, max_steps: int | None = None, init_index: int | None = None) -> ScriptedEpisode:
    """State-only rollout of the task's scripted plan from a seeded random placement (or an init
    state); stops at the first success."""
    max_steps = max_steps or env.max_steps
    obs = env.reset(init_index=init_index, seed=seed)
    if init_index is None:
        for _ in range(SETTLE_STEPS):
            obs, _ = env.step(np.array([0, 0, 0, 0, 0, 0, OPEN]))
    policy = ScriptedLibero(env, plan_for(env.task))
    states, actions, observations, success = [env.get_state()], [], [obs], False
    for _ in range(max_steps):
        action = policy()
        obs, success = env.step(action)
        actions.append(np.clip(action, -1, 1))
        states.append(env.get_state())
        observations.append(obs)
        if success:
            break
    phase = policy.plan[policy.i].name if not policy.done else "done"
    return ScriptedEpisode(np.stack(states), np.stack(actions), observations, success, seed, phase)
