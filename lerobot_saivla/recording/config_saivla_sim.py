"""`--robot.type=saivla_sim`: the bimanual sim as a LeRobot robot, for `lerobot-record` and `lerobot-teleoperate`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lerobot.robots.config import RobotConfig

from lerobot_saivla.envs.configs import EVAL_SEED_LIMIT
from lerobot_saivla.robot.model import ACTION_MODES


@RobotConfig.register_subclass("saivla_sim")
@dataclass(kw_only=True)
class SaiVLASimConfig(RobotConfig):
    """Args:
    suite / task_id: the sim task whose scene is recorded (`lerobot_saivla.envs.tasks`).
    image_height / image_width: main-view size in pixels.
    wrist_cameras: also record both hands' wrist cameras (`wrist_size` pixels, square).
    seed: seed of the first scene; the next scenes use seed + 1, + 2, ... Must be ≥ 1 000 000 (evaluation seeds
        stay below it, so recorded scenes never appear in an evaluation).
    action_mode: "joint" (16 joint / hand targets) or "end_effector" (14: per arm grasp-centre position, rotation
        vector from home and hand opening; the state carries the same), see `SaiVLABimanualEnv`.
    dataset_root: the dataset folder being recorded (pass the same value as --dataset.root): the calibration,
        robot model id, task prompt fields and teleoperation metadata are written to <root>/meta/saivla.json when
        the robot disconnects. Null: nothing is written (a warning says so).
    """

    suite: str = "put_in_pot"
    task_id: int = 0
    image_height: int = 256
    image_width: int = 256
    wrist_cameras: bool = False
    wrist_size: int = 128
    seed: int = EVAL_SEED_LIMIT
    action_mode: str = "joint"
    dataset_root: Path | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"--robot.action_mode must be one of {ACTION_MODES}; got {self.action_mode!r}.")
        if self.seed < EVAL_SEED_LIMIT:
            raise ValueError(
                f"--robot.seed must be ≥ {EVAL_SEED_LIMIT} (seeds below are reserved for evaluation), got {self.seed}."
            )
