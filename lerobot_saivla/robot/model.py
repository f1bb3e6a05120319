"""Build the bimanual MuJoCo model: the scene plus two Panda arms attached with MjSpec, plus the task objects.

Robot and scene are separate MJCF files (`assets/panda_arm.xml`, `assets/scene.xml`); `build_bimanual_spec`
attaches the one arm model twice with the prefixes ``left/`` and ``right/`` and adds the task's objects as free
bodies, then adds the ``home`` keyframe. Nothing is compiled at import time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ASSET_DIR = Path(__file__).parent / "assets"
ARM_XML = ASSET_DIR / "panda_arm.xml"
SCENE_XML = ASSET_DIR / "scene.xml"

ARMS = ("left", "right")
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
GRIPPER_JOINT = "finger_joint1"
ACTION_DIM = 16  # per arm: 7 joint targets (rad) + 1 gripper opening target (m per finger)
STATE_NAMES = tuple(name for arm in ARMS for name in [*(f"{arm}_joint_{i}" for i in range(1, 8)), f"{arm}_gripper"])
"""Names of the 16 state / action dims, left arm first (also the dataset feature names)."""
ENVIRONMENT_STATE_NAMES = ("object_x", "object_y", "object_z", "object_qw", "object_qx", "object_qy", "object_qz",
                           "goal_x", "goal_y", "goal_z")  # fmt: skip
"""The privileged ``environment_state`` observation (`SaiVLABimanualEnv(environment_state=True)`)."""
OBJECT_QUATERNION = (ENVIRONMENT_STATE_NAMES.index("object_qw"), ENVIRONMENT_STATE_NAMES.index("object_qz") + 1)
"""[start, stop) of the object's unit quaternion (w, x, y, z) in the environment state."""
HAND_INDEX = {arm: STATE_NAMES.index(f"{arm}_gripper") for arm in ARMS}
"""Per arm: the index of its hand opening in the 16-D state / action vector."""
ARM_JOINT_SLICES = {arm: slice(STATE_NAMES.index(f"{arm}_joint_1"), HAND_INDEX[arm]) for arm in ARMS}
"""Per arm: the slice of its 7 joint angles in the 16-D state / action vector."""
ARM_JOINT_DIMS = tuple(i for i, name in enumerate(STATE_NAMES) if "gripper" not in name)
"""The 14 arm-joint dimensions of the 16-D state / action (the hands left out): where jitter and jerk are measured."""

ARM_BASE_POS = {"left": (-0.55, 0.30, 0.0), "right": (-0.55, -0.30, 0.0)}
"""Base positions on the table (m); both arms face +x (towards the main camera)."""

HOME_ARM_QPOS = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
"""Franka's 'ready' pose (rad): hand above the table pointing down, ~0.3 m in front of the base."""
GRIPPER_OPEN = 0.04
GRIPPER_CLOSED = 0.0

JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
JOINT_VELOCITY_LIMIT = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])  # rad/s (Franka datasheet)
ACTION_LOW = np.concatenate([JOINT_LOWER, [GRIPPER_CLOSED]] * 2).astype(np.float32)
ACTION_HIGH = np.concatenate([JOINT_UPPER, [GRIPPER_OPEN]] * 2).astype(np.float32)
HOME_STATE = np.array([*HOME_ARM_QPOS, GRIPPER_OPEN] * 2, dtype=np.float32)  # (16,)

TIMESTEP = 0.002  # s, physics step (scene.xml)
CONTROL_FPS = 20  # Hz
N_SUBSTEPS = round(1.0 / (CONTROL_FPS * TIMESTEP))  # 25 physics steps per control step


@dataclass(frozen=True)
class ClothSpec:
    """A square cloth: a MuJoCo flex of ``count`` x ``count`` vertices ``spacing`` m apart, with inextensible
    edges (vertex radius 3 mm, 30 g). Vertex (ix, iy) has index ``ix * count + iy`` and rests at
    x = (ix - (count - 1) / 2) * spacing, y likewise, about the table centre.

    The squares are split along alternating diagonals (`triangles`), so the mesh is mirror-symmetric about both
    centre lines and every corner vertex belongs to two triangles (a grid flexcomp splits every square along the
    same diagonal, which leaves two corners a single triangle that a pinch squashes)."""

    count: int = 9  # odd: an even number of squares per side keeps the alternating split symmetric
    spacing: float = 0.025
    mass: float = 0.03

    def __post_init__(self) -> None:
        if self.count < 3 or self.count % 2 == 0:
            raise ValueError(f"ClothSpec.count must be odd and >= 3 (a symmetric triangulation), got {self.count}.")

    @property
    def half_extent(self) -> float:
        return (self.count - 1) * self.spacing / 2.0

    def vertex(self, ix: int, iy: int) -> int:
        return ix * self.count + iy

    def rest_positions(self) -> np.ndarray:
        """(count², 3) vertex rest positions in the cloth frame (m), in vertex-index order."""
        ix, iy = np.meshgrid(np.arange(self.count), np.arange(self.count), indexing="ij")
        offsets = (np.stack([ix, iy], axis=-1).reshape(-1, 2) - (self.count - 1) / 2.0) * self.spacing
        return np.concatenate([offsets, np.zeros((self.count**2, 1))], axis=1)

    def triangles(self) -> np.ndarray:
        """(2 (count - 1)², 3) vertex indices of the triangles, counter-clockwise seen from above (+z). Square
        (ix, iy) is split along its diagonal through (ix, iy) when ix + iy is even, else along the other one."""
        triangles = []
        for ix in range(self.count - 1):
            for iy in range(self.count - 1):
                a, b = self.vertex(ix, iy), self.vertex(ix + 1, iy)  # a b: -y edge, d c: +y edge
                c, d = self.vertex(ix + 1, iy + 1), self.vertex(ix, iy + 1)
                triangles += [(a, b, c), (a, c, d)] if (ix + iy) % 2 == 0 else [(a, b, d), (b, c, d)]
        return np.array(triangles)

    def xml(self) -> str:
        points = " ".join(f"{value:.6g}" for value in self.rest_positions().ravel())
        elements = " ".join(str(index) for index in self.triangles().ravel())
        return (
            f'<flexcomp name="cloth" type="direct" dim="2" point="{points}" element="{elements}" '
            f'pos="0 0 0.004" radius="0.003" mass="{self.mass}" rgba="0.85 0.85 0.95 1">'
            '<contact condim="3" selfcollide="none" solref="0.005 1" friction="1.2 0.05 0.001"/>'
            '<edge equality="true" damping="0.02"/></flexcomp>'
        )


@dataclass(frozen=True)
class ObjectSpec:
    """A graspable task object. Sizes are MuJoCo geom sizes (half extents / radius, half length), in metres."""

    name: str
    shape: str  # "box" | "cylinder" | "sphere"
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    mass: float = 0.06

    @property
    def half_height(self) -> float:
        """Half height of the object resting upright on the table."""
        if self.shape == "sphere":
            return self.size[0]
        return self.size[2] if self.shape == "box" else self.size[1]


def _geom_type(shape: str):
    import mujoco

    types = {
        "box": mujoco.mjtGeom.mjGEOM_BOX,
        "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    }
    if shape not in types:
        raise ValueError(f"Unknown object shape {shape!r}; expected one of {sorted(types)}.")
    return types[shape]


def build_bimanual_spec(
    objects: Sequence[ObjectSpec] = (),
    *,
    wrist_cameras: bool = True,
    with_pot: bool = True,
    cloth: ClothSpec | None = None,
):
    """The scene with both arms, ``objects`` (free bodies named by `ObjectSpec.name`), an optional cloth, and
    a `home` key."""
    import mujoco

    scene_xml = SCENE_XML.read_text()
    if cloth is not None:  # flexcomp is an MJCF macro: it enters as XML, before the arms are attached
        scene_xml = scene_xml.replace("</worldbody>", f"{cloth.xml()}\n  </worldbody>", 1)
    scene = mujoco.MjSpec.from_string(scene_xml)
    if not with_pot:
        scene.delete(scene.body("pot"))
    for arm in ARMS:
        child = mujoco.MjSpec.from_file(str(ARM_XML))
        if not wrist_cameras:
            child.delete(child.camera("wrist"))
        frame = scene.worldbody.add_frame(pos=list(ARM_BASE_POS[arm]))
        scene.attach(child, frame=frame, prefix=f"{arm}/")
    for spec in objects:
        body = scene.worldbody.add_body(name=spec.name, pos=[0.0, 0.0, spec.half_height])
        body.add_freejoint(name=f"{spec.name}_free")
        body.add_geom(
            name=f"{spec.name}_geom",
            type=_geom_type(spec.shape),
            size=list(spec.size) + [0.0] * (3 - len(spec.size)),
            rgba=list(spec.rgba),
            mass=spec.mass,
            friction=[1.2, 0.05, 0.001],
            condim=4,
            solref=[0.01, 1.0],
        )
        body.add_site(name=f"{spec.name}_site", size=[0.005, 0, 0], group=4)
    model = scene.compile()
    qpos = model.qpos0.copy()
    ctrl = np.zeros(model.nu)
    for arm in ARMS:
        for joint, value in zip(ARM_JOINTS, HOME_ARM_QPOS, strict=True):
            qpos[model.joint(f"{arm}/{joint}").qposadr[0]] = value
        for finger in ("finger_joint1", "finger_joint2"):
            qpos[model.joint(f"{arm}/{finger}").qposadr[0]] = GRIPPER_OPEN
        for index, joint in enumerate(ARM_JOINTS):
            ctrl[model.actuator(f"{arm}/{joint}").id] = HOME_ARM_QPOS[index]
        ctrl[model.actuator(f"{arm}/gripper").id] = GRIPPER_OPEN
    scene.add_key(name="home", qpos=qpos.tolist(), ctrl=ctrl.tolist())
    return scene


def compile_bimanual_model(
    objects: Sequence[ObjectSpec] = (),
    *,
    wrist_cameras: bool = True,
    with_pot: bool = True,
    cloth: ClothSpec | None = None,
):
    """Compiled `mujoco.MjModel` of `build_bimanual_spec`."""
    return build_bimanual_spec(objects, wrist_cameras=wrist_cameras, with_pot=with_pot, cloth=cloth).compile()


class BimanualIndex:
    """Named accessors into qpos / ctrl for the 16-D state and action (dm_control-style, no magic slices)."""

    def __init__(self, model) -> None:
        self.arm_qpos = []  # 16 qpos addresses in state order
        self.actuators = []  # 16 actuator ids in action order
        for arm in ARMS:
            self.arm_qpos += [model.joint(f"{arm}/{j}").qposadr[0] for j in ARM_JOINTS]
            self.arm_qpos.append(model.joint(f"{arm}/{GRIPPER_JOINT}").qposadr[0])
            self.actuators += [model.actuator(f"{arm}/{j}").id for j in ARM_JOINTS]
            self.actuators.append(model.actuator(f"{arm}/gripper").id)
        self.arm_qpos = np.array(self.arm_qpos)
        self.actuators = np.array(self.actuators)
        self.tcp_sites = {arm: model.site(f"{arm}/tcp").id for arm in ARMS}
        self.home_key = model.key("home").id


ACTION_MODES = ("joint", "end_effector")
"""The action layouts: 16-D joint targets, or 14-D grasp-centre poses (`EE_STATE_NAMES`) mapped by IK."""

# End-effector layout (the ``end_effector`` action mode): per arm the grasp centre's position (m), its orientation as
# a rotation vector relative to the arm's home orientation (rad; zero at home), and the hand opening (m).
EE_STATE_NAMES = tuple(
    name
    for arm in ARMS
    for name in (*(f"{arm}_{axis}" for axis in ("x", "y", "z", "rx", "ry", "rz")), f"{arm}_gripper")
)
"""Names of the 14 end-effector state / action dims, left arm first."""
EE_ACTION_DIM = len(EE_STATE_NAMES)


def action_mode_of(action_dim: int) -> str:
    """The sim action mode an action of this width acts in: 14 → "end_effector" (`EE_STATE_NAMES`), else "joint"."""
    return "end_effector" if action_dim == EE_ACTION_DIM else "joint"


def action_names(action_dim: int) -> tuple[str, ...]:
    """Names of the dims of a state / action of this width: `EE_STATE_NAMES` (14) or `STATE_NAMES` (joint mode)."""
    return EE_STATE_NAMES if action_mode_of(action_dim) == "end_effector" else STATE_NAMES


EE_POSITION_SLICES = {arm: slice(EE_STATE_NAMES.index(f"{arm}_x"), EE_STATE_NAMES.index(f"{arm}_rx")) for arm in ARMS}
EE_ROTATION_SLICES = {arm: slice(EE_STATE_NAMES.index(f"{arm}_rx"), EE_STATE_NAMES.index(f"{arm}_gripper"))
                      for arm in ARMS}  # fmt: skip
EE_HAND_INDEX = {arm: EE_STATE_NAMES.index(f"{arm}_gripper") for arm in ARMS}
