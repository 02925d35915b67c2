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


class ScriptedLibero:
    """Runs a plan phase by phase; ``__call__(env) -> action (7,)``, ``done`` once the plan is over."""

    def __init__(self, env, plan: list[Phase]) -> None:
        self.env, self.plan = env, plan
        self.ctx = Ctx(env)
        self.i, self.t, self._target, self._yaw = 0, 0, None, 0.0
        self.base_ori = np.asarray(env.raw.sim.data.get_site_xmat("gripper0_grip_site")).reshape(3, 3).copy()
        self.base_ori = self._downward(self.base_ori)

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
                self._yaw = float(ph.yaw(self.ctx))
        self.t += 1
        eef = self.ctx.eef()
        err = self._target - eef
        action = np.zeros(7)
        action[:3] = np.clip(err * POS_GAIN * ph.speed, -ph.speed, ph.speed)
        cur = np.asarray(self.env.raw.sim.data.get_site_xmat("gripper0_grip_site")).reshape(3, 3)
        want = _yaw_mat(self._yaw) @ self.base_ori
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


def _carry(key: str, place: Callable[[Ctx], np.ndarray], dz: float) -> Callable[[Ctx], np.ndarray]:
    """Gripper target that brings the held object's origin to ``place`` + dz."""
    return lambda c: place(c) + c.memo[key] + np.array([0.0, 0.0, dz])


def pick_place(obj: str, place: Callable[[Ctx], np.ndarray], *, grasp: tuple[float, float, float],
               lift: float = 0.15, release_dz: float = 0.03, carry_z: float | None = None,
               yaw: Callable[[Ctx], float] | None = None, carry_speed: float = 0.5) -> list[Phase]:
    """Approach above ``obj`` (+grasp offset), descend, close, lift, carry above ``place``, lower, open, lift."""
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

    return [
        Phase("pre-grasp", pre, OPEN, steps=80, tol=0.01, yaw=yaw),
        Phase("descend", at, OPEN, steps=50, tol=0.006, speed=0.5),
        Phase("close", _remember_offset("grasp", obj), CLOSE, steps=12, hold=True),
        Phase("lift", up, CLOSE, steps=80, tol=0.02, speed=carry_speed),
        Phase("carry", above_place, CLOSE, steps=120, tol=0.012, speed=carry_speed),
        Phase("lower", _carry("grasp", place, release_dz), CLOSE, steps=60, tol=0.008, speed=0.4),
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


def _top(obj_site: str) -> Callable[[Ctx], np.ndarray]:
    return lambda c: c.site(obj_site)


# The Panda's fingers close along world y (at yaw 0): grip the bowl's wall on its -y side, where the
# wall (5 mm thick) is 4.7-5.2 cm from the bowl's axis, 3-4.5 cm above its foot.
BOWL_GRASP = (0.0, -0.048, 0.03)

PLANS: dict[str, Callable[[], list[Phase]]] = {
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
