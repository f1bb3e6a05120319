"""The scripted expert as a LeRobot `Teleoperator` (``saivla_expert``): it plans on the connected ``saivla_sim``
robot's scene and emits its joint targets; after each demonstration it holds `hold_steps` steps, then asks the robot
for a new scene (next seed) and plans again."""

from __future__ import annotations

from lerobot_saivla.envs.expert import (
    CARTESIAN_STEP,
    EE_ANGLE_STEP,
    EE_POSITION_STEP,
    GRIPPER_STEP,
    JOINT_STEP,
    ScriptedExpert,
)
from lerobot_saivla.recording.config_saivla_expert import SaiVLAExpertConfig
from lerobot_saivla.recording.saivla_sim import connected_sim
from lerobot_saivla.recording.sim_teleoperator import SimTeleoperator
from lerobot_saivla.robot.model import CONTROL_FPS


class SaiVLAExpert(SimTeleoperator):
    config_class = SaiVLAExpertConfig
    name = "saivla_expert"

    def __init__(self, config: SaiVLAExpertConfig) -> None:
        super().__init__(config)
        self.config = config
        self._connected = False
        self._expert = None
        self._planned_scene = None
        self._held = 0
        self.demonstrations = 0

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self._connected = True  # the robot connects after the teleoperator: it is looked up on the first action

    def get_action(self) -> dict:
        if not self._connected:
            raise RuntimeError(f"{self} is not connected; call connect() first.")

        robot = connected_sim(self.config.robot_id)
        if robot.config.action_mode != self.config.action_mode:
            raise ValueError(
                f"saivla_expert commands action_mode={self.config.action_mode!r} but the saivla_sim robot runs "
                f"{robot.config.action_mode!r}: pass the same --teleop.action_mode as --robot.action_mode."
            )
        robot.teleoperator = self
        if self._planned_scene != robot.scene_version:
            self._expert = ScriptedExpert(robot.env)
            self._expert.reset()
            self._planned_scene, self._held = robot.scene_version, 0
            self.demonstrations += 1
        command = self._expert.act()
        if self._expert.done:
            self._held += 1
            if self._held >= self.config.hold_steps:
                robot.request_new_scene()
        return self.to_action(command)

    def metadata(self) -> dict:

        return {
            "source": "scripted_expert",
            "action_mode": self.config.action_mode,
            "rate_hz": CONTROL_FPS,
            "limits": {
                "joint_step_rad": JOINT_STEP,
                "gripper_step_m": GRIPPER_STEP,
                "cartesian_step_m": CARTESIAN_STEP,
                "ee_position_step_m": EE_POSITION_STEP,
                "ee_angle_step_rad": EE_ANGLE_STEP,
            },
            "hold_steps": self.config.hold_steps,
            "demonstrations": self.demonstrations,
        }

    def disconnect(self) -> None:
        self._connected = False
