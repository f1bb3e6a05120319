"""`--teleop.type=saivla_pose_stream`: two 6-DoF hand poses plus grip values (as a VR client sends them) mapped to
the sim's joint targets."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig


@TeleoperatorConfig.register_subclass("saivla_pose_stream")
@dataclass(kw_only=True)
class SaiVLAPoseStreamConfig(TeleoperatorConfig):
    """Args:
    source: a JSON-lines pose file (one message per control step, replayed in order; the last pose is held at the
        end) or ``tcp://127.0.0.1:<port>`` to listen on loopback for a client streaming the same lines (the latest
        message is used each step). A message is ``{"left": {"position": [x, y, z], "quaternion": [w, x, y, z],
        "grip": g}, "right": {...}}``: grasp-centre pose in the world frame (m), grip 0 = open .. 1 = closed.
    robot_id: --robot.id of the saivla_sim robot to start from (null: the only one connected, or home).
    max_cartesian_step: m per control step the commanded hand may move (a larger jump is clamped).
    max_rotation_step: rad per control step the commanded hand may turn.
    max_joint_step: rad per control step per joint (default 0.9 degrees, inside SaiVLA's ternary grid).
    max_gripper_step: m per control step of the hand opening.
    reach_tolerance: m; a pose the IK cannot reach within this is refused (the arm holds).
    """

    source: str = "poses.jsonl"
    robot_id: str | None = None
    max_cartesian_step: float = 0.01
    max_rotation_step: float = 0.1
    max_joint_step: float = math.radians(0.9)
    max_gripper_step: float = 0.0018
    reach_tolerance: float = 0.01

    def __post_init__(self) -> None:
        for name in (
            "max_cartesian_step",
            "max_rotation_step",
            "max_joint_step",
            "max_gripper_step",
            "reach_tolerance",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"--teleop.{name} must be > 0, got {getattr(self, name)}.")
