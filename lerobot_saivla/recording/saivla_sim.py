"""The bimanual sim as a LeRobot `Robot` (``saivla_sim``).

Observations: one float per joint and hand (``left_joint_1.pos`` ... ``right_gripper.pos``, which lerobot-record folds
into a 16-D ``observation.state``) and one (H, W, 3) image per camera (``main``, optionally ``left_wrist`` and
``right_wrist``). Action: the same 16 names as absolute joint / hand targets, passed through the env's safety
layer (joint limits, per-step change, workspace guard); `send_action` returns what the sim accepted. With
``--robot.action_mode=end_effector`` state and action are the 14 end-effector quantities (``left_x.pos`` ...
``right_gripper.pos``, `motor_names`), and the accepted action is the pose of the joints the sim accepted.

A teleoperator drives scene changes: `request_new_scene()` makes the robot reset the sim to the next seed right
after the current step, so the next observation already shows the new scene. Seeds, calibration and teleoperation
metadata go to the dataset's ``meta/saivla.json`` on `disconnect` (see `SaiVLASimConfig.dataset_root`).
"""

from __future__ import annotations

import logging
import os
from functools import cached_property

import numpy as np
from lerobot.robots.robot import Robot

from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
from lerobot_saivla.recording.config_saivla_sim import SaiVLASimConfig
from lerobot_saivla.recording.meta import base_meta
from lerobot_saivla.robot.model import EE_STATE_NAMES, STATE_NAMES
from lerobot_saivla.utils.dataset import load_saivla_meta, write_saivla_meta

logger = logging.getLogger(__name__)

MOTOR_NAMES = [f"{name}.pos" for name in STATE_NAMES]  # LeRobot's convention for position-controlled joints


def motor_names(action_mode: str = "joint") -> list[str]:
    """The robot's state / action names in an action mode (`MOTOR_NAMES` in joint mode)."""
    return MOTOR_NAMES if action_mode == "joint" else [f"{name}.pos" for name in EE_STATE_NAMES]


_CONNECTED: dict[str, SaiVLASim] = {}  # connected sim robots by id, so teleoperators in this process find them


def connected_sim(robot_id: str | None = None) -> SaiVLASim:
    """The connected `SaiVLASim` with this id (None: the only connected one)."""
    if robot_id is not None and robot_id in _CONNECTED:
        return _CONNECTED[robot_id]
    if robot_id is None and len(_CONNECTED) == 1:
        return next(iter(_CONNECTED.values()))
    raise RuntimeError(
        f"This teleoperator drives a connected saivla_sim robot (id {robot_id!r}); connected: {sorted(_CONNECTED)}. "
        "Use it with --robot.type=saivla_sim in the same process (lerobot-record / lerobot-teleoperate), and pass "
        "--teleop.robot_id=<the robot's --robot.id> when several are connected."
    )


class SaiVLASim(Robot):
    config_class = SaiVLASimConfig
    name = "saivla_sim"

    def __init__(self, config: SaiVLASimConfig) -> None:
        super().__init__(config)
        self.config = config
        self.motor_names = motor_names(config.action_mode)
        self.env = None
        self.cameras = {name: (config.image_height, config.image_width) for name in self._camera_names()}
        self.scene_seeds: list[int] = []  # seed of every scene shown, in order
        self.scene_version = 0  # increments at every new scene (teleoperators replan on change)
        self.teleoperator = None  # set by our teleoperators; its `metadata()` goes to meta/saivla.json
        self._new_scene_requested = False
        self._observation = None

    def _camera_names(self) -> list[str]:
        return ["main", *(["left_wrist", "right_wrist"] if self.config.wrist_cameras else [])]

    @cached_property
    def observation_features(self) -> dict:
        features: dict = dict.fromkeys(self.motor_names, float)
        for camera in self._camera_names():
            size = self.cameras[camera] if camera == "main" else (self.config.wrist_size, self.config.wrist_size)
            features[camera] = (*size, 3)
        return features

    @cached_property
    def action_features(self) -> dict:
        return dict.fromkeys(self.motor_names, float)

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise RuntimeError(f"{self} is already connected.")
        os.environ.setdefault("MUJOCO_GL", "egl")

        config = self.config
        self.env = SaiVLABimanualEnv(
            config.suite,
            config.task_id,
            config.image_height,
            config.image_width,
            wrist_cameras=config.wrist_cameras,
            wrist_size=(config.wrist_size, config.wrist_size),
            action_mode=config.action_mode,
        )
        self._reset_scene()
        _CONNECTED[self.id or "saivla_sim"] = self
        if config.dataset_root is None:
            logger.warning(
                "saivla_sim: --robot.dataset_root is not set, so camera calibration, the robot model id and the "
                "task prompt fields will not be written to the dataset's meta/saivla.json (ROIs and JSON prompts "
                "then fall back). Pass the same folder as --dataset.root."
            )

    def calibrate(self) -> None:  # the sim's joints are exact: nothing to calibrate
        pass

    def configure(self) -> None:
        pass

    def request_new_scene(self) -> None:
        """Reset the sim to the next seed after the current step (a teleoperator's "reset the scene")."""
        self._new_scene_requested = True

    def _reset_scene(self) -> None:
        seed = self.config.seed + len(self.scene_seeds)
        self._observation, _ = self.env.reset(seed=seed)
        self.scene_seeds.append(seed)
        self.scene_version += 1
        self._new_scene_requested = False

    def get_observation(self) -> dict:
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected; call connect() first.")
        state = self._observation["agent_pos"]
        observation = {name: float(value) for name, value in zip(self.motor_names, state, strict=True)}
        observation.update(self._observation["pixels"])
        return observation

    def send_action(self, action: dict) -> dict:
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected; call connect() first.")
        names = self.motor_names
        missing = [name for name in names if name not in action]
        if missing:
            raise ValueError(
                f"saivla_sim (action_mode={self.config.action_mode!r}) expects an action with the {len(names)} keys "
                f"{names[0]} ... {names[-1]}; missing {missing}. Use a teleoperator whose action features match "
                "(saivla_expert with the same --teleop.action_mode, saivla_pose_stream in joint mode)."
            )
        target = np.array([action[name] for name in names], dtype=np.float32)
        self._observation, _, _, _, info = self.env.step(target)
        if info["physics_diverged"]:
            logger.warning("saivla_sim: the physics diverged on seed %d; starting a new scene.", self.scene_seeds[-1])
            self._new_scene_requested = True
        sent = {name: float(value) for name, value in zip(names, self.env.commanded_action, strict=True)}
        if self._new_scene_requested:
            self._reset_scene()
        return sent

    def metadata(self) -> dict:
        """What goes to meta/saivla.json: sim calibration and tasks, scene seeds, the teleoperator's metadata."""
        meta = base_meta(self.env, self.motor_names)
        meta["recorder"] = {"tool": "lerobot-record", "robot": self.name, "scene_seeds": list(self.scene_seeds)}
        meta["teleoperation"] = self.teleoperator.metadata() if self.teleoperator is not None else None
        return meta

    def disconnect(self) -> None:
        if not self.is_connected:
            return
        if self.config.dataset_root is not None and (self.config.dataset_root / "meta").is_dir():
            meta = self.metadata()
            previous = load_saivla_meta(self.config.dataset_root)  # a resumed recording keeps earlier seeds
            if previous is not None and previous.get("recorder"):
                meta["recorder"]["scene_seeds"] = previous["recorder"]["scene_seeds"] + meta["recorder"]["scene_seeds"]
                meta["tasks"] = {**previous.get("tasks", {}), **meta["tasks"]}
            path = write_saivla_meta(self.config.dataset_root, meta)
            logger.info("saivla_sim: wrote %s", path)
        self.env.close()
        self.env = None
        for key in [key for key, robot in _CONNECTED.items() if robot is self]:
            del _CONNECTED[key]
