"""`--teleop.type=saivla_expert`: the sim's scripted experts as a LeRobot teleoperator."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig


@TeleoperatorConfig.register_subclass("saivla_expert")
@dataclass(kw_only=True)
class SaiVLAExpertConfig(TeleoperatorConfig):
    """Args:
    robot_id: --robot.id of the saivla_sim robot to drive (null: the only one connected).
    hold_steps: control steps to hold still after a demonstration ends, before the scene is reset to the next
        seed (set --dataset.episode_time_s to cover one demonstration plus this hold).
    """

    robot_id: str | None = None
    hold_steps: int = 10

    def __post_init__(self) -> None:
        if self.hold_steps < 1:
            raise ValueError(f"--teleop.hold_steps must be ≥ 1, got {self.hold_steps}.")
