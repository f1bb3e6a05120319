"""`saivla_bimanual`: two 7-DoF Franka Panda arms with parallel-jaw hands at a table (the paper's dual-arm setup,
D = 16), as a Gymnasium env.

Observation (LeRobot's env conventions, so `preprocess_observation` maps it to `observation.images.<cam>` and
`observation.state`):
    ``pixels``: {"main": (H, W, 3) uint8, and "left_wrist" / "right_wrist" when `wrist_cameras=True`}
    ``agent_pos``: (16,) float32 — per arm, left first: 7 joint angles (rad) and the finger opening (m, 0..0.04).
    ``environment_state`` (only with ``environment_state=True``; object tasks): (10,) float32, privileged —
        the object's position (m) and orientation quaternion (w, x, y, z), and the task's goal position (m: the
        target point of move_by_distance, the pot's base centre for put_in_pot); `ENVIRONMENT_STATE_NAMES`.
        LeRobot maps it to ``observation.environment_state``. For upper-bound experiments (is perception the
        bottleneck?); a real robot would need an object tracker for it.
Action: (16,) absolute joint-position targets in the same layout (rad, and m for the hands).

End-effector mode (``action_mode="end_effector"``, LIBERO-style Cartesian control): action and ``agent_pos`` are (14,)
— per arm, left first, the grasp centre's position (m, world frame), its orientation as a rotation vector relative
to the arm's home orientation (rad, zero at home: R = exp([r]×) · R_home, continuous through the home pose, where the
hands' roll sits at 180°) and the hand opening (m) (`EE_STATE_NAMES`). Each command's position is clipped to the
workspace box (a ``workspace_violation``), mapped to joint targets by damped-least-squares IK (`robot.ik.ArmIK`,
from the commanded joints) and then passes the joint mode's safety layer unchanged. ``info["joint_target"]``
(16,) is the accepted joint target in both modes (at reset too); `saivla eval` measures an end-effector policy's
jitter and jerk on it, so they stay joint-space quantities comparable with the joint mode's.

Control runs at 20 Hz (`CONTROL_FPS`) over a 2 ms physics step (25 substeps). Safety: each action is clipped to
the joint limits and to a maximum change per step (Franka's joint velocity limits × 50 ms; 1 cm for the hands);
an arm whose target would put its grasp centre below the table top or outside the workspace box moves only as far
along its step as stays inside (the other arm and the hands' commands pass; ``info["workspace_violation"]``);
NaN / inf or wrong-shape actions raise (or, with ``invalid_action="reject"``, are held and flagged); a physics
divergence ends the episode with ``info["physics_diverged"]``. ``info["action_clamped"]``: any clip of the command;
``info["safety_clamped"]``: an arm joint clipped at its limit or any dimension at its speed bound (a safety event);
``info["hand_saturated"]``: a hand commanded past fully open / closed and clipped to it (a saturating actuator, not
a safety event: a policy that integrates its gripper command keeps commanding "open" on an open hand);
``info["joint_limit_clamped"]`` / ``info["speed_limit_clamped"]``: (16,) bool, which dimensions the safety clip
held at a joint limit / at the speed bound on this step.

Camera calibration (intrinsics K, extrinsics R, t in the OpenCV convention) is exposed by `camera_calibration`
and in ``info["camera_calibration"]`` at reset, not as per-frame observations.

Besides ``is_success`` and the suite's error (``position_error`` / ``orientation_error``, ``pot_distance``,
``fold_error``), object tasks report progress short of success (m): ``hand_object_distance`` (the closer grasp
centre to the object), ``object_displacement`` (on the table, from where it settled at reset) and ``object_lift``.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_saivla.envs.tasks import (
    CLOTH_REST_SPEED,
    FOLD_TOLERANCE,
    MOVE_TOLERANCE,
    POT_INNER_RADIUS,
    POT_RIM_HEIGHT,
    TaskSpec,
    get_task,
)
from lerobot_saivla.robot.camera import camera_calibration_from_model, occlusion_free, roi_geometry
from lerobot_saivla.robot.ik import ArmIK
from lerobot_saivla.robot.kinematics import (
    end_effector_rotation,
    end_effector_state,
    home_rotations,
    quaternion_yaw,
    rotation_vector,
)
from lerobot_saivla.robot.model import (
    ACTION_DIM,
    ACTION_HIGH,
    ACTION_LOW,
    ACTION_MODES,
    ARM_JOINT_SLICES,
    ARMS,
    CONTROL_FPS,
    EE_ACTION_DIM,
    EE_HAND_INDEX,
    EE_POSITION_SLICES,
    EE_ROTATION_SLICES,
    ENVIRONMENT_STATE_NAMES,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    HAND_INDEX,
    HOME_STATE,
    JOINT_VELOCITY_LIMIT,
    N_SUBSTEPS,
    BimanualIndex,
    compile_bimanual_model,
)

MAX_TARGET_STEP = np.concatenate([JOINT_VELOCITY_LIMIT / CONTROL_FPS, [0.01]] * 2).astype(np.float32)
"""Largest change of the commanded target per control step (rad for joints, m for the hands)."""
HAND_DIMS = np.array([i in HAND_INDEX.values() for i in range(ACTION_DIM)])
"""(16,) bool: the hand (finger opening) dimensions of the action."""
WORKSPACE_LOW = np.array([-0.7, -0.65, 0.02])  # m: box for the grasp centre; z floor keeps the pads above the table
WORKSPACE_HIGH = np.array([0.6, 0.65, 1.0])
EE_ACTION_LOW = np.concatenate([[*WORKSPACE_LOW, -np.pi, -np.pi, -np.pi, GRIPPER_CLOSED]] * 2).astype(np.float32)
EE_ACTION_HIGH = np.concatenate([[*WORKSPACE_HIGH, np.pi, np.pi, np.pi, GRIPPER_OPEN]] * 2).astype(np.float32)
"""(14,) bounds of the end-effector action: the workspace box, rotation vectors within ±π, the hand's range."""
IK_ITERATIONS = 20  # damped-least-squares iterations per command (as the pose-stream teleoperator)
GUARD_BISECTIONS = 8  # the workspace guard keeps 1 - 2⁻⁸ of an arm's step at most short of the boundary
DEFAULT_IMAGE_SIZE = (800, 1028)  # (H, W): the paper's main view, captured at 1028x800


IMAGE_SIDE_RANGE = (16, 1028)
"""Pixels per side a rendered view may have."""


def check_image_size(size, what: str) -> None:
    """Raise a ValueError naming ``what`` unless ``size`` is (height, width) within `IMAGE_SIDE_RANGE`."""
    low, high = IMAGE_SIDE_RANGE
    if len(size) != 2 or not all(low <= int(side) <= high for side in size):
        raise ValueError(f"{what} size must be (height, width), {low}..{high} pixels per side; got {tuple(size)}.")


class SaiVLABimanualEnv(gym.Env):
    """The bimanual tabletop env for one task of a suite (see `lerobot_saivla.envs.tasks`).

    Args:
        task: suite name, "put_in_pot" or "move_by_distance".
        task_id: index of the task within the suite.
        observation_height / observation_width: main-view size (default 800 x 1028, the paper's; 256 x 256 for
            fast runs). Wrist cameras render at `wrist_size`.
        wrist_cameras: add the physical wrist cameras of both hands to the observation.
        invalid_action: "raise" (default) or "reject" (hold the previous target, ``info["action_rejected"]``).
        render_mode: "rgb_array" (the main view).
        roi_visibility: also render the main camera's depth buffer and report, per hand, the fraction of probe
            pixels around its projected grasp centre that nothing closer hides, as ``info["roi_visibility"]`` (2,)
            (the occlusion term of the wrist-ROI confidence, paper §ROI).
        environment_state: add the privileged ``environment_state`` observation (object pose and goal, above);
            object tasks only.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FPS}

    def __init__(
        self,
        task: str = "put_in_pot",
        task_id: int = 0,
        observation_height: int = DEFAULT_IMAGE_SIZE[0],
        observation_width: int = DEFAULT_IMAGE_SIZE[1],
        wrist_cameras: bool = False,
        wrist_size: tuple[int, int] = (128, 128),
        invalid_action: str = "raise",
        render_mode: str | None = "rgb_array",
        roi_visibility: bool = False,
        environment_state: bool = False,
        action_mode: str = "joint",
    ) -> None:
        super().__init__()
        if invalid_action not in ("raise", "reject"):
            raise ValueError(f"invalid_action must be 'raise' or 'reject', got {invalid_action!r}.")
        if action_mode not in ACTION_MODES:
            raise ValueError(
                f"action_mode must be one of {ACTION_MODES} (joint targets, or grasp-centre poses mapped by IK); got "
                f"{action_mode!r}."
            )
        self.action_mode = action_mode
        check_image_size((observation_height, observation_width), "Main view")
        self.spec_task: TaskSpec = get_task(task, task_id)
        self.suite, self.task_id = task, task_id
        self.image_size = (observation_height, observation_width)
        self.wrist_cameras = wrist_cameras
        self.wrist_size = tuple(wrist_size)
        self.invalid_action = invalid_action
        self.render_mode = render_mode
        self.roi_visibility = roi_visibility
        self._needs_reset = True  # gym.make's OrderEnforcing wrapper says so too; a directly built env needs this
        self.environment_state = environment_state
        if environment_state and self.spec_task.obj is None:
            raise ValueError(
                f"environment_state=True needs an object task (one rigid object with a pose); {task} {task_id} "
                f"({self.spec_task.instruction!r}) has none. Use a put_in_pot or move_by_distance task, or "
                "environment_state=False."
            )

        import mujoco

        self._mujoco = mujoco
        task = self.spec_task
        self.has_pot = task.pot_region is not None
        self.model = compile_bimanual_model(
            [task.obj] if task.obj else [], wrist_cameras=wrist_cameras, with_pot=self.has_pot, cloth=task.cloth
        )
        self.data = mujoco.MjData(self.model)
        self.index = BimanualIndex(self.model)
        self._scratch = mujoco.MjData(self.model)  # for forward kinematics of candidate targets
        self._ik_data = mujoco.MjData(self.model)  # IK scratch of the end-effector mode
        self._ik = {arm: ArmIK(self.model, self._ik_data, arm) for arm in ARMS}
        if task.obj is not None:
            self._object_body = self.model.body(task.obj.name).id
            self._object_qpos = self.model.joint(f"{task.obj.name}_free").qposadr[0]
            self._object_qvel = self.model.joint(f"{task.obj.name}_free").dofadr[0]
            self._object_geom = self.model.geom(f"{task.obj.name}_geom").id
        if task.cloth is not None:  # each cloth vertex is a body with x, y, z slide joints
            vertex_bodies = [self.model.body(f"cloth_{i}").id for i in range(task.cloth.count**2)]
            self._cloth_x_qpos = self.model.body_jntadr[vertex_bodies]  # first joint of each vertex: x
            self._cloth_dofs = (self.model.body_dofadr[vertex_bodies][:, None] + np.arange(3)).ravel()  # (3 V,)
        self._pad_geoms = {self.model.geom(f"{arm}/{side}_pad").id for arm in ARMS for side in ("left", "right")}
        self._renderers: dict[tuple[int, int], object] = {}
        self._depth_renderer = None  # (depth, segmentation) renderers of the main camera, for roi_visibility
        self._main_calibration = None
        hand_bodies = {arm: [self.model.body(f"{arm}/{name}").id for name in ("hand", "left_finger", "right_finger")]
                       for arm in ARMS}  # fmt: skip
        self._hand_geoms = {
            arm: np.flatnonzero(np.isin(self.model.geom_bodyid, ids)) for arm, ids in hand_bodies.items()
        }

        cameras = {"main": spaces.Box(0, 255, (*self.image_size, 3), np.uint8)}
        if wrist_cameras:
            cameras.update({f"{arm}_wrist": spaces.Box(0, 255, (*self.wrist_size, 3), np.uint8) for arm in ARMS})
        # Measured joints / hands stay within their limits up to contact penetration (0.05 margin); a measured grasp
        # centre may leave the commanded workspace box by as much.
        low, high = (EE_ACTION_LOW, EE_ACTION_HIGH) if self.end_effector else (ACTION_LOW, ACTION_HIGH)
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict(cameras),
                "agent_pos": spaces.Box(low - 0.05, high + 0.05, low.shape, np.float32),
                **(
                    {"environment_state": spaces.Box(-np.inf, np.inf, (len(ENVIRONMENT_STATE_NAMES),), np.float32)}
                    if environment_state
                    else {}
                ),
            }
        )
        self.action_space = spaces.Box(low, high, low.shape, np.float32)
        self._target = HOME_STATE.copy()
        self._start_xy = np.zeros(2)
        self._start_yaw = 0.0

    @property
    def end_effector(self) -> bool:
        """Whether actions and states are grasp-centre poses (``action_mode="end_effector"``)."""
        return self.action_mode == "end_effector"

    @property
    def commanded_target(self) -> np.ndarray:
        """(16,) the joint / hand targets the position actuators track now (the last action after the safety
        clipping; the home pose after reset)."""
        return self._target.copy()

    @property
    def commanded_action(self) -> np.ndarray:
        """The accepted command in the action's own layout: `commanded_target` (16,) in joint mode, in end-effector
        mode the pose (14,) those joint targets put the grasp centres at (forward kinematics)."""
        if self.end_effector:
            return end_effector_state(self._target).astype(np.float32)
        return self.commanded_target

    def copy_state_from(self, other: SaiVLABimanualEnv) -> None:
        """Make this env's sim state (MuJoCo data) and commanded target those of ``other``, an env of the same task
        reset with the same seed (same objects and pot): a shadow copy to plan in without touching ``other``."""
        if other.suite != self.suite or other.task_id != self.task_id:
            raise ValueError(
                f"copy_state_from needs an env of the same task: this one is {self.suite}:{self.task_id}, the other "
                f"{other.suite}:{other.task_id}."
            )
        self._mujoco.mj_copyData(self.data, other.model, other.data)
        self._target = other.commanded_target

    # Task text, as LeRobot's evaluation loop asks for it (`env.call("task_description")`).

    @property
    def task_description(self) -> str:
        return self.spec_task.instruction

    @property
    def task(self) -> str:
        return self.spec_task.instruction

    @property
    def prompt_fields(self) -> dict[str, object]:
        return self.spec_task.prompt_fields

    # Calibration.

    def camera_names(self) -> list[str]:
        return ["main", *([f"{arm}/wrist" for arm in ARMS] if self.wrist_cameras else [])]

    def camera_calibration(self, camera: str = "main") -> dict[str, object]:
        """K, R, t of a camera for the image size this env renders it at (wrist cameras move with the hand)."""
        height, width = self.image_size if camera == "main" else self.wrist_size
        return camera_calibration_from_model(self.model, self.data, camera, height, width)

    # Gymnasium API.

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._needs_reset = False
        mujoco = self._mujoco
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.index.home_key)
        task = self.spec_task
        if self.has_pot:
            self.data.mocap_pos[self.model.body("pot").mocapid[0]] = [*self._sample(task.pot_region), 0.0]
        xy = self._sample(task.object_region)
        if task.cloth is not None:
            self.data.qpos[self._cloth_x_qpos] += xy[0]
            self.data.qpos[self._cloth_x_qpos + 1] += xy[1]
        else:
            yaw = self.np_random.uniform(-math.pi / 6, math.pi / 6) if task.obj.shape != "sphere" else 0.0
            position = [*xy, task.obj.half_height + 0.001]
            self.data.qpos[self._object_qpos : self._object_qpos + 7] = [*position, *self._yaw_quat(yaw)]
        mujoco.mj_forward(self.model, self.data)
        for _ in range(N_SUBSTEPS * 4):  # let the object settle on the table
            mujoco.mj_step(self.model, self.data)
        self._target = HOME_STATE.copy()
        if task.obj is not None:
            self._start_xy = self.data.xpos[self._object_body][:2].copy()
            self._start_z = float(self.data.xpos[self._object_body][2])
            self._start_yaw = self._object_yaw()
        info = self._info()
        info["camera_calibration"] = {name: self.camera_calibration(name) for name in self.camera_names()}
        info["joint_target"] = self._target.copy()
        if self.roi_visibility:
            info["roi_visibility"] = self.hand_visibility()
        return self._observation(), info

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError(
                f"{type(self).__name__}.step() was called before reset(): call env.reset(seed=...) first "
                "(Gymnasium's API: an episode starts with reset)."
            )
        flags = {"action_clamped": False, "action_rejected": False, "workspace_violation": False,
                 "safety_clamped": False, "hand_saturated": False,
                 "joint_limit_clamped": np.zeros(ACTION_DIM, dtype=bool),
                 "speed_limit_clamped": np.zeros(ACTION_DIM, dtype=bool)}  # fmt: skip
        action = self._validated_action(action, flags)
        if action is not None and self.end_effector:
            action = self._joint_target(action, flags)  # (14,) poses → (16,) joint targets, then the same safety
        if action is not None:
            in_range = np.clip(action, ACTION_LOW, ACTION_HIGH)
            limited = np.clip(in_range, self._target - MAX_TARGET_STEP, self._target + MAX_TARGET_STEP)
            range_clipped = np.abs(in_range - action) > 1e-6  # (16,)
            speed_clipped = np.abs(limited - in_range) > 1e-6  # (16,)
            flags["action_clamped"] = bool(np.any(np.abs(limited - action) > 1e-6))
            flags["safety_clamped"] = bool(np.any(range_clipped & ~HAND_DIMS) or np.any(speed_clipped))
            flags["hand_saturated"] = bool(np.any(range_clipped & HAND_DIMS))
            flags["joint_limit_clamped"] = range_clipped & ~HAND_DIMS  # (16,) which arm joints hit a limit
            flags["speed_limit_clamped"] = speed_clipped  # (16,) which dimensions hit their speed bound
            guarded = self._workspace_guard(limited)
            flags["workspace_violation"] |= bool(np.any(guarded != limited))
            self._target = guarded.astype(np.float32)
        self.data.ctrl[self.index.actuators] = self._target
        warnings_before = self._warning_count()
        for _ in range(N_SUBSTEPS):
            self._mujoco.mj_step(self.model, self.data)
        # mj_step leaves positions one substep behind qpos: refresh them so that the rendered view, the sites and
        # the returned state describe the same instant.
        self._mujoco.mj_forward(self.model, self.data)
        diverged = self._warning_count() > warnings_before or not np.all(np.isfinite(self.data.qpos))
        info = self._info()
        info.update(flags)
        info["joint_target"] = self._target.copy()  # (16,) accepted: what jitter / jerk are measured on
        if self.roi_visibility:
            info["roi_visibility"] = self.hand_visibility()
        info["physics_diverged"] = diverged
        if diverged:
            self._mujoco.mj_resetDataKeyframe(self.model, self.data, self.index.home_key)
            self._mujoco.mj_forward(self.model, self.data)
            info["is_success"] = False
        success = bool(info["is_success"])
        return self._observation(), float(success), success or diverged, False, info

    def render(self):
        return self._render("main", self.image_size)

    def close(self) -> None:
        for renderer in self._depth_renderer or ():
            renderer.close()
        self._depth_renderer = None
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    # Internals.

    def _sample(self, region) -> np.ndarray:
        (x0, x1), (y0, y1) = region
        return np.array([self.np_random.uniform(x0, x1), self.np_random.uniform(y0, y1)])

    @staticmethod
    def _yaw_quat(yaw: float) -> list[float]:
        return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]

    def _object_yaw(self) -> float:
        return quaternion_yaw(self.data.xquat[self._object_body])

    def _warning_count(self) -> int:
        """MuJoCo's instability warnings (it resets the state itself when it issues one)."""
        mjwarn = self._mujoco.mjtWarning
        unstable = (mjwarn.mjWARN_BADQPOS, mjwarn.mjWARN_BADQVEL, mjwarn.mjWARN_BADQACC)
        return sum(int(self.data.warning[int(w)].number) for w in unstable)

    def _validated_action(self, action, flags: dict) -> np.ndarray | None:
        array = np.asarray(action, dtype=np.float64)
        problem = None
        width = EE_ACTION_DIM if self.end_effector else ACTION_DIM
        if array.shape != (width,):
            layout = ("grasp-centre position (m), rotation vector from home (rad) and hand opening (m)"
                      if self.end_effector else "7 joint targets (rad) and 1 hand opening (m)")  # fmt: skip
            problem = (
                f"Expected an action of shape ({width},) in action_mode={self.action_mode!r}: per arm {layout}, "
                f"left arm first; got shape {array.shape}."
            )
        elif not np.all(np.isfinite(array)):
            problem = f"The action contains NaN/inf at indices {np.flatnonzero(~np.isfinite(array)).tolist()}."
        if problem is None:
            return array
        if self.invalid_action == "raise":
            raise ValueError(problem + " Pass invalid_action='reject' to hold the previous target instead.")
        flags["action_rejected"] = True
        return None

    def _joint_target(self, pose: np.ndarray, flags: dict) -> np.ndarray:
        """(14,) end-effector command → (16,) joint targets: per arm the position clipped to the workspace box, then
        IK from the commanded joints (the other joints as measured); the hands pass through."""
        target = self._target.astype(np.float64)
        self._ik_data.qpos[:] = self.data.qpos
        for arm in ARMS:
            position = pose[EE_POSITION_SLICES[arm]]
            inside = np.clip(position, WORKSPACE_LOW, WORKSPACE_HIGH)
            flags["workspace_violation"] |= bool(np.any(inside != position))
            rotation = end_effector_rotation(arm, pose[EE_ROTATION_SLICES[arm]])
            joints = ARM_JOINT_SLICES[arm]
            target[joints] = self._ik[arm].solve(target[joints], inside, rotation, iterations=IK_ITERATIONS)
            target[HAND_INDEX[arm]] = pose[EE_HAND_INDEX[arm]]
        return target

    def _workspace_guard(self, target: np.ndarray) -> np.ndarray:
        """(16,) ``target`` with each arm whose grasp centre it would put outside the workspace box moved only as far
        along its step from the current target as stays inside (bisection; the previous target when none does).
        The other arm and both hands' open / close commands pass unchanged."""
        inside = self._arms_inside(target)
        if all(inside.values()):
            return target
        guarded = target.copy()
        for arm in ARMS:
            if inside[arm]:
                continue
            joints = ARM_JOINT_SLICES[arm]
            start, stop = self._target[joints].astype(np.float64), target[joints].astype(np.float64)
            low, high = 0.0, 1.0  # fraction of the step: `low` is inside, `high` outside
            for _ in range(GUARD_BISECTIONS):
                middle = 0.5 * (low + high)
                guarded[joints] = start + middle * (stop - start)
                low, high = (middle, high) if self._arms_inside(guarded)[arm] else (low, middle)
            guarded[joints] = start + low * (stop - start)
        return guarded

    def _arms_inside(self, target: np.ndarray) -> dict[str, bool]:
        """Per arm: whether ``target`` (16,) keeps its grasp centre inside the workspace box."""
        scratch = self._scratch
        scratch.qpos[:] = self.data.qpos
        scratch.qpos[self.index.arm_qpos] = target
        self._mujoco.mj_kinematics(self.model, scratch)
        inside = {}
        for arm in ARMS:
            tip = scratch.site_xpos[self.index.tcp_sites[arm]]
            inside[arm] = bool(np.all(tip >= WORKSPACE_LOW) and np.all(tip <= WORKSPACE_HIGH))
        return inside

    def _touched_by_hand(self) -> bool:
        """Whether a finger pad touches the task object (or, for cloth tasks, any cloth vertex)."""
        for contact in self.data.contact[: self.data.ncon]:
            geoms = {int(g) for g in contact.geom}
            if not geoms & self._pad_geoms:
                continue
            if self.spec_task.cloth is not None and max(int(f) for f in contact.flex) >= 0:
                return True
            if self.spec_task.obj is not None and self._object_geom in geoms:
                return True
        return False

    def fold_plan(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """For cloth tasks: (arm, current position of the corner to pick, of the corner to lay it on)."""
        cloth, vertices = self.spec_task.cloth, self.data.flexvert_xpos
        return [
            (arm, vertices[cloth.vertex(*start)].copy(), vertices[cloth.vertex(*goal)].copy())
            for arm, start, goal in self.spec_task.folds
        ]

    def _info(self) -> dict:
        task = self.spec_task
        info = {"task": task.instruction, "is_success": False}
        if task.cloth is not None:
            vertices = self.data.flexvert_xpos
            errors = [
                float(np.linalg.norm(vertices[task.cloth.vertex(*s)] - vertices[task.cloth.vertex(*g)]))
                for _, s, g in task.folds
            ]
            speed = float(np.abs(self.data.qvel[self._cloth_dofs]).max())  # fastest vertex axis, m/s
            info["fold_error"] = max(errors)
            info["is_success"] = bool(
                max(errors) < FOLD_TOLERANCE and not self._touched_by_hand() and speed < CLOTH_REST_SPEED
            )
            return info
        position = self.data.xpos[self._object_body]
        speed = float(np.linalg.norm(self.data.qvel[self._object_qvel : self._object_qvel + 3]))
        released = not self._touched_by_hand()
        # Progress short of success (m): the closer grasp centre's distance to the object, how far the object moved
        # on the table from where it settled at reset, and how high it is above that.
        tips = [self.data.site_xpos[self.index.tcp_sites[arm]] for arm in ARMS]
        info["hand_object_distance"] = float(min(np.linalg.norm(tip - position) for tip in tips))
        info["object_displacement"] = float(np.linalg.norm(position[:2] - self._start_xy))
        info["object_lift"] = float(position[2] - self._start_z)
        if task.suite == "put_in_pot":
            pot = self.data.mocap_pos[self.model.body("pot").mocapid[0]]
            radial = float(np.linalg.norm(position[:2] - pot[:2]))
            info["pot_distance"] = radial
            info["is_success"] = bool(radial < POT_INNER_RADIUS and position[2] < POT_RIM_HEIGHT and released)
        else:
            goal = self._start_xy + np.asarray(task.displacement)
            error = float(np.linalg.norm(position[:2] - goal))
            yaw_error = (self._object_yaw() - self._start_yaw + math.pi) % (2 * math.pi) - math.pi
            info["position_error"] = error
            info["orientation_error"] = abs(yaw_error)
            info["is_success"] = bool(error <= MOVE_TOLERANCE and released and speed < 0.02)
        return info

    def _render(self, camera: str, size: tuple[int, int]) -> np.ndarray:
        if size not in self._renderers:
            self._renderers[size] = self._mujoco.Renderer(self.model, height=size[0], width=size[1])
        renderer = self._renderers[size]
        renderer.update_scene(self.data, camera)
        return renderer.render()

    def hand_visibility(self) -> np.ndarray:
        """(2,) left / right: fraction of 3×3 probe pixels around each hand's projected grasp centre that nothing
        hides: the main camera's depth buffer is not in front of the grasp centre, or the segmentation buffer shows
        the hand itself there (1 = unoccluded; 0 behind the camera or out of view)."""
        if self._depth_renderer is None:
            height, width = self.image_size
            depth, segmentation = (self._mujoco.Renderer(self.model, height=height, width=width) for _ in range(2))
            depth.enable_depth_rendering()
            segmentation.enable_segmentation_rendering()
            self._depth_renderer = (depth, segmentation)
        buffers = []
        for renderer in self._depth_renderer:
            renderer.update_scene(self.data, "main")
            buffers.append(renderer.render())
        depth, segmentation = buffers  # (H, W) metres along the optical axis; (H, W, 2) object id, object type
        geoms = np.where(segmentation[..., 1] == self._mujoco.mjtObj.mjOBJ_GEOM, segmentation[..., 0], -1)
        own = np.stack([np.isin(geoms, self._hand_geoms[arm]) for arm in ARMS])[None]  # (1, 2, H, W)
        if self._main_calibration is None:  # the main camera is fixed in the world: compute it once
            self._main_calibration = self.camera_calibration("main")
        geometry = roi_geometry(self.data.qpos[self.index.arm_qpos], self._main_calibration)
        return occlusion_free(depth[None], geometry, own=own)[0].astype(np.float32)

    def _observation(self) -> dict:
        pixels = {"main": self._render("main", self.image_size)}
        if self.wrist_cameras:
            for arm in ARMS:
                pixels[f"{arm}_wrist"] = self._render(f"{arm}/wrist", self.wrist_size)
        joints = self.data.qpos[self.index.arm_qpos]
        state = (self._end_effector_state() if self.end_effector else joints).astype(np.float32)
        observation = {"pixels": pixels, "agent_pos": state}
        if self.environment_state:
            observation["environment_state"] = self._environment_state()
        return observation

    def _end_effector_state(self) -> np.ndarray:
        """(14,) the measured grasp-centre poses and hand openings (`EE_STATE_NAMES`), from the sim's own sites."""
        state = np.zeros(EE_ACTION_DIM)
        home = home_rotations()
        for arm in ARMS:
            site = self.index.tcp_sites[arm]
            state[EE_POSITION_SLICES[arm]] = self.data.site_xpos[site]
            relative = self.data.site_xmat[site].reshape(3, 3) @ home[arm].T
            state[EE_ROTATION_SLICES[arm]] = rotation_vector(relative)
            state[EE_HAND_INDEX[arm]] = self.data.qpos[self.index.arm_qpos[HAND_INDEX[arm]]]
        return state

    def _environment_state(self) -> np.ndarray:
        """(10,) object position, object quaternion (w, x, y, z), goal position (`ENVIRONMENT_STATE_NAMES`)."""
        pose = self.data.qpos[self._object_qpos : self._object_qpos + 7]  # free joint: x, y, z, qw, qx, qy, qz
        if self.has_pot:
            goal = self.data.mocap_pos[self.model.body("pot").mocapid[0]]
        else:
            goal = [*(self._start_xy + np.asarray(self.spec_task.displacement)), self._start_z]
        return np.concatenate([pose, goal]).astype(np.float32)
