"""robosuite 1.4 (MuJoCo) tasks on several robot arms behind one small wrapper: the cross-embodiment bench.

The same task (``Lift``, ``Stack``, ``PickPlaceCan``, ...) is built for any of robosuite's single arms
(Panda, Sawyer, IIWA, UR5e, Jaco, Kinova3) with the same operational-space controller (OSC_POSE, delta
actions: 3 position + 3 axis-angle rotation + 1 gripper, in [-1, 1]; 0.05 m and 0.5 rad per unit), at
20 Hz, so one scripted plan in world coordinates drives every arm.

robosuite comes with the ``libero`` extra (robosuite 1.4.0). Under MuJoCo >= 3 the Sawyer does not
compile as shipped: the meshes of its head are open surfaces, and MuJoCo 3's mesh compiler refuses to
compute the inertia of a closed volume for them ("mesh volume is too small: robot0_head_1 . Try
setting inertia to shell"). Those geoms are visual only (group 1, no contacts; robosuite compiles with
``inertiagrouprange="0 0"``, and the head body carries an explicit ``<inertial>``), so the mesh's own
inertia enters nothing: ``fix_model_xml`` marks the robot's head meshes ``inertia="shell"`` in the XML
just before it is compiled (site-packages untouched), and the head's mass and inertia stay as the
robot's file gives them (tested). Once compiled, the Sawyer's first link rests on its fixed base with
friction that holds the base joint (MuJoCo 3 does not skip that parent-child pair, the parent being
welded to the world): the same function excludes robot parent-child contacts.

Stepping never renders (the observation is the simulator state); ``render`` draws the third-person
camera on demand through one ``mujoco.Renderer`` (no shadows or reflections), so the same object serves
state-only simulation and the rendering of recorded states afterwards.
"""

from __future__ import annotations

import logging
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any, Self

import numpy as np

from sofdata.errors import ConfigError

log = logging.getLogger(__name__)

ROBOTS = ("Panda", "Sawyer", "IIWA", "UR5e", "Jaco", "Kinova3")
CONTROLLER = "OSC_POSE"
CONTROL_HZ = 20
CAMERAS = ("agentview", "frontview", "sideview", "birdview")
DEFAULT_CAMERA = "agentview"
# OSC_POSE's default output scale per unit of action (robosuite's osc_pose.json).
ACTION_SCALE = (0.05, 0.05, 0.05, 0.5, 0.5, 0.5)
ACTION_DIM = 7
TRAIN_SEED_BASE = 0
EVAL_SEED_BASE = 1_000_000  # reset seeds of evaluation rollouts never overlap training ones
MODEL_SEED = 0  # what robosuite randomises while building a model (object sizes) is drawn from this seed
INSTALL_HINT = "pip install 'sofdata[libero]' (robosuite 1.4.0 comes with it; scripts/setup.sh)"


@dataclass(frozen=True)
class TaskSpec:
    env: str  # robosuite environment class
    language: str
    kwargs: tuple[tuple[str, Any], ...] = ()
    max_steps: int = 300


TASKS: dict[str, TaskSpec] = {
    "Lift": TaskSpec("Lift", "lift the cube", max_steps=200),
    "Stack": TaskSpec("Stack", "stack the red cube on the green cube", max_steps=300),
    "PickPlaceCan": TaskSpec("PickPlaceCan", "put the can in its bin", max_steps=350),
    "PickPlaceMilk": TaskSpec("PickPlaceMilk", "put the milk carton in its bin", max_steps=350),
    "PickPlaceBread": TaskSpec("PickPlaceBread", "put the bread in its bin", max_steps=350),
    "PickPlaceCereal": TaskSpec("PickPlaceCereal", "put the cereal box in its bin", max_steps=350),
    "NutAssemblyRound": TaskSpec("NutAssemblyRound", "put the round nut on the round peg", max_steps=400),
    "NutAssemblySquare": TaskSpec("NutAssemblySquare", "put the square nut on the square peg", max_steps=400),
    "Door": TaskSpec("Door", "open the door", max_steps=400),
}


def check_robot(robot: str) -> str:
    if robot not in ROBOTS:
        raise ConfigError(f"unknown robosuite robot {robot!r}; expected one of {', '.join(ROBOTS)}")
    return robot


def check_task(task: str) -> str:
    if task not in TASKS:
        raise ConfigError(f"unknown robosuite task {task!r}; known: {', '.join(TASKS)}")
    return task


def import_robosuite() -> Any:
    """Import robosuite quietly (it warns about a private macro file on every import); -> the module."""
    from sofdata.sim.metaworld_env import gl_backend

    gl_backend()
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import robosuite
    except ModuleNotFoundError as err:
        raise ConfigError(f"robosuite is not installed (no module {err.name!r}): {INSTALL_HINT}") from err
    for h in logging.getLogger("robosuite_logs").handlers:
        h.setLevel(logging.ERROR)
    return robosuite


def fix_model_xml(xml: str) -> str:
    """The model XML as MuJoCo 3 needs it for robosuite 1.4's arms (nothing else is changed):

    - every robot head mesh (``robot<i>_head_*``, the Sawyer's) gets ``inertia="shell"``: MuJoCo 3 refuses
      their open surfaces as volumes;
    - contacts between a robot body and its parent body are excluded. MuJoCo skips parent-child pairs
      itself, except where the parent is welded to the world: the Sawyer's first link (``right_l0``) then
      touches the fixed arm base it turns on (distance 0) and its friction holds the base joint (measured:
      the hand stalls 4 cm short of an OSC goal with -29 Nm on the first joint; with the pair excluded it
      reaches it). Pairs MuJoCo already skips are unaffected by the exclusion.
    """
    root = ET.fromstring(xml)
    changed = False
    for mesh in root.iter("mesh"):
        name = mesh.get("name", "")
        if name.startswith("robot") and "_head_" in name and mesh.get("inertia") is None:
            mesh.set("inertia", "shell")
            changed = True
    pairs = []

    def walk(body: ET.Element, parent: str | None) -> None:
        for child in body.findall("body"):
            name = child.get("name", "")
            if parent and parent.startswith("robot") and name.startswith("robot"):
                pairs.append((parent, name))
            walk(child, name)

    for world in root.findall("worldbody"):
        walk(world, None)
    if pairs:
        contact = root.find("contact")
        if contact is None:
            contact = ET.SubElement(root, "contact")
        have = {(e.get("body1"), e.get("body2")) for e in contact.findall("exclude")}
        for p, c in pairs:
            if (p, c) not in have:
                ET.SubElement(contact, "exclude", {"body1": p, "body2": c})
                changed = True
    return ET.tostring(root, encoding="unicode") if changed else xml


_FIXED_CLASSES: dict[str, type] = {}


def fixed_env_class(env_name: str) -> type:
    """A subclass of robosuite's environment ``env_name`` whose model XML goes through ``fix_model_xml``
    before each compile (robosuite compiles inside ``__init__``, before a processor could be set)."""
    if env_name not in _FIXED_CLASSES:
        import_robosuite()
        from robosuite.environments.base import REGISTERED_ENVS

        base = REGISTERED_ENVS[env_name]

        def _initialize_sim(self: Any, xml_string: str | None = None) -> None:
            base._initialize_sim(self, fix_model_xml(xml_string or self.model.get_xml()))

        # A plain ``type`` call would register the subclass with robosuite's environment registry
        # (its metaclass does so for every class): build it through the base's metaclass's parent.
        _FIXED_CLASSES[env_name] = type.__new__(type(base), f"Sofdata{env_name}", (base,),
                                               {"_initialize_sim": _initialize_sim, "__module__": __name__})
    return _FIXED_CLASSES[env_name]


def embodiment(robot: str, gripper: str = "") -> dict[str, Any]:
    """What an episode records about the arm that made it (``extra.embodiment``)."""
    return {"robot": robot, "gripper": gripper, "controller": CONTROLLER, "action_space": "osc_pose_delta",
            "action_dim": ACTION_DIM, "action_scale": list(ACTION_SCALE), "control_hz": float(CONTROL_HZ),
            "simulator": "robosuite"}


class RobosuiteTask:
    """One robosuite task on one arm: OSC_POSE at 20 Hz, seeded resets, success check and a camera."""

    def __init__(self, task: str, robot: str, *, size: int = 64, camera: str = DEFAULT_CAMERA,
                 render: bool = True) -> None:
        check_task(task)
        check_robot(robot)
        if camera not in CAMERAS:
            raise ConfigError(f"unknown robosuite camera {camera!r}; expected one of {', '.join(CAMERAS)}")
        if not 16 <= size <= 1024:
            raise ConfigError(f"robosuite image size must be in 16..1024, got {size}")
        import_robosuite()
        from robosuite.controllers import load_controller_config

        self.task, self.robot, self.spec = task, robot, TASKS[task]
        self.size, self.camera, self.rendering = size, camera, render
        self.language, self.max_steps = self.spec.language, self.spec.max_steps
        cls = fixed_env_class(self.spec.env)
        # robosuite draws parts of the model itself from numpy's global generator when it builds it (Lift's
        # cube size, for one): build from a fixed seed, so every instance, process and arm has the same scene.
        saved = np.random.get_state()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                np.random.seed(MODEL_SEED)
                self.env = cls(robots=robot, controller_configs=load_controller_config(default_controller=CONTROLLER),
                               has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                               use_object_obs=True, reward_shaping=False, control_freq=CONTROL_HZ,
                               hard_reset=False, horizon=100_000, ignore_done=True, **dict(self.spec.kwargs))
        finally:
            np.random.set_state(saved)
        self.sim = self.env.sim
        self.arm = self.env.robots[0]
        self.dt = 1.0 / CONTROL_HZ
        self.embodiment = embodiment(robot, type(self.arm.gripper).__name__)
        self._renderer = None
        self.steps = 0

    # simulation -------------------------------------------------------
    def reset(self, seed: int) -> None:
        """A fresh episode drawn from ``seed``: object placements and the arm's initial joint noise come
        from numpy's global generator in robosuite, which is seeded here and restored after."""
        saved = np.random.get_state()
        try:
            np.random.seed(seed % 2**32)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.env.reset()
        finally:
            np.random.set_state(saved)
        # robosuite's soft reset keeps the gripper's command ramp of the last episode: start from zero,
        # so an episode depends on its seed only.
        grip = self.arm.gripper
        if hasattr(grip, "current_action"):
            grip.current_action = np.zeros_like(grip.current_action)
        self.steps = 0

    def step(self, action: np.ndarray) -> bool:
        """One control step; -> success after it."""
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:ACTION_DIM], -1.0, 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env.step(action)
        self.steps += 1
        return self.check_success()

    def check_success(self) -> bool:
        return bool(self.env._check_success())

    def get_state(self) -> np.ndarray:
        return np.asarray(self.sim.get_state().flatten(), dtype=np.float64).copy()

    def set_state(self, state: np.ndarray) -> None:
        self.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.sim.forward()

    # poses (for scripted plans) ---------------------------------------
    def eef_pos(self) -> np.ndarray:
        return np.asarray(self.sim.data.site_xpos[self.arm.eef_site_id], dtype=np.float64).copy()

    def eef_mat(self) -> np.ndarray:
        return np.asarray(self.sim.data.site_xmat[self.arm.eef_site_id], dtype=np.float64).reshape(3, 3).copy()

    def body_pos(self, body: str) -> np.ndarray:
        return np.asarray(self.sim.data.body_xpos[self.sim.model.body_name2id(body)], dtype=np.float64).copy()

    def body_mat(self, body: str) -> np.ndarray:
        bid = self.sim.model.body_name2id(body)
        return np.asarray(self.sim.data.body_xmat[bid], dtype=np.float64).reshape(3, 3).copy()

    def site_pos(self, site: str) -> np.ndarray:
        return np.asarray(self.sim.data.site_xpos[self.sim.model.site_name2id(site)], dtype=np.float64).copy()

    def site_mat(self, site: str) -> np.ndarray:
        sid = self.sim.model.site_name2id(site)
        return np.asarray(self.sim.data.site_xmat[sid], dtype=np.float64).reshape(3, 3).copy()

    def grasping(self, obj: Any) -> bool:
        return bool(self.env._check_grasp(gripper=self.arm.gripper, object_geoms=obj))

    def finger_axis(self) -> np.ndarray:
        """Unit vector (world) from the right finger pad to the left one: the axis the gripper closes along."""
        m, d = self.sim.model, self.sim.data
        geoms = self.arm.gripper.important_geoms
        left = np.mean([d.geom_xpos[m.geom_name2id(g)] for g in geoms["left_fingerpad"]], axis=0)
        right = np.mean([d.geom_xpos[m.geom_name2id(g)] for g in geoms["right_fingerpad"]], axis=0)
        v = left - right
        return v / max(np.linalg.norm(v), 1e-9)

    # rendering --------------------------------------------------------
    def _get_renderer(self) -> Any:
        import mujoco

        if self._renderer is None:
            if not self.rendering:
                raise ConfigError("this robosuite environment was made without a renderer (render=False)")
            model = self.sim.model._model
            model.vis.quality.offsamples = 0
            self._renderer = mujoco.Renderer(model, self.size, self.size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return self._renderer

    def render(self, camera: str | None = None) -> np.ndarray:
        """(size,size,3) uint8 RGB, upright, of the current state."""
        r = self._get_renderer()
        r.update_scene(self.sim.data._data, camera=camera or self.camera)
        return np.ascontiguousarray(r.render())

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        try:
            self.env.close()
        except Exception as err:  # noqa: BLE001  (robosuite's renderer may be gone at interpreter exit)
            log.debug("closing robosuite env: %s", err)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
