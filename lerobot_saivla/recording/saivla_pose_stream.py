"""A pose stream (VR-style: two hand poses + grips, from a file or a loopback socket) as a LeRobot `Teleoperator`
(``saivla_pose_stream``), mapped to the sim's joint targets by `PoseToJointMapper`."""

from __future__ import annotations

import numpy as np

from lerobot_saivla.recording.config_saivla_pose_stream import SaiVLAPoseStreamConfig
from lerobot_saivla.recording.pose_stream import PoseToJointMapper, open_pose_source
from lerobot_saivla.recording.saivla_sim import _CONNECTED, connected_sim
from lerobot_saivla.recording.sim_teleoperator import SimTeleoperator
from lerobot_saivla.robot.model import CONTROL_FPS


class SaiVLAPoseStream(SimTeleoperator):
    config_class = SaiVLAPoseStreamConfig
    name = "saivla_pose_stream"

    def __init__(self, config: SaiVLAPoseStreamConfig) -> None:
        super().__init__(config)
        self.config = config
        self.source = None
        self.mapper = None

    @property
    def is_connected(self) -> bool:
        return self.source is not None

    def connect(self, calibrate: bool = True) -> None:
        self.source = open_pose_source(self.config.source)

    def get_action(self) -> dict:
        if not self.is_connected:
            raise RuntimeError(f"{self} is not connected; call connect() first.")
        if self.mapper is None:  # start from the robot's targets (it connects after the teleoperator)
            start = None
            if _CONNECTED:
                robot = connected_sim(self.config.robot_id)
                robot.teleoperator = self
                start = np.asarray(robot.env._target, dtype=np.float64)
            self.mapper = PoseToJointMapper(self.config, start)
        target = self.mapper.step(self.source.next())
        return self.to_action(target)

    def metadata(self) -> dict:
        config = self.config
        return {
            "source": f"pose_stream:{config.source}",
            "rate_hz": CONTROL_FPS,
            "limits": {
                "cartesian_step_m": config.max_cartesian_step,
                "rotation_step_rad": config.max_rotation_step,
                "joint_step_rad": config.max_joint_step,
                "gripper_step_m": config.max_gripper_step,
                "reach_tolerance_m": config.reach_tolerance,
            },
            "events": dict(self.mapper.events) if self.mapper else {},
            "steps": self.mapper.steps if self.mapper else 0,
        }

    def disconnect(self) -> None:
        if self.source is not None:
            self.source.close()
            self.source = None
