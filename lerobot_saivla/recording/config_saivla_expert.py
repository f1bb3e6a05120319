"""`--teleop.type=saivla_expert`: the sim's scripted experts as a LeRobot teleoperator."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig

from lerobot_saivla.robot.model import ACTION_MODES


@TeleoperatorConfig.register_subclass("saivla_expert")
@dataclass(kw_only=True)
class SaiVLAExpertConfig(TeleoperatorConfig):
    """Args:
    robot_id: --robot.id of the saivla_sim robot to drive (null: the only one connected).
    hold_steps: control steps to hold still after a demonstration ends, before the scene is reset to the next
        seed (set --dataset.episode_time_s to cover one demonstration plus this hold).
    action_mode: the robot's --robot.action_mode ("joint" or "end_effector"): the expert then commands joint targets
        or grasp-centre poses.
    """

    robot_id: str | None = None
    hold_steps: int = 10
    action_mode: str = "joint"

    def __post_init__(self) -> None:
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"--teleop.action_mode must be one of {ACTION_MODES}; got {self.action_mode!r}.")
        if self.hold_steps < 1:
            raise ValueError(f"--teleop.hold_steps must be ≥ 1, got {self.hold_steps}.")
