"""What our teleoperators share: they emit the sim robot's targets (16 joint / hand targets, or its 14 end-effector
quantities in end-effector mode) and need no calibration."""

from __future__ import annotations

from functools import cached_property

import numpy as np
from lerobot.teleoperators.teleoperator import Teleoperator

from lerobot_saivla.recording.saivla_sim import motor_names


class SimTeleoperator(Teleoperator):
    """Base of ``saivla_expert`` and ``saivla_pose_stream``: action features = the robot's `motor_names` in the
    config's ``action_mode`` (joint mode when it has none), no feedback."""

    @cached_property
    def action_features(self) -> dict:
        return dict.fromkeys(motor_names(getattr(self.config, "action_mode", "joint")), float)

    @cached_property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:  # software teleoperators: nothing to calibrate
        pass

    def configure(self) -> None:
        pass

    def send_feedback(self, feedback: dict) -> None:
        pass

    def to_action(self, command: np.ndarray) -> dict[str, float]:
        """Targets (16,) or (14,) in end-effector mode → LeRobot's action dict."""
        return {name: float(value) for name, value in zip(self.action_features, command, strict=True)}
