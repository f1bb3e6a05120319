"""What our teleoperators share: they emit the sim robot's 16 joint / hand targets and need no calibration."""

from __future__ import annotations

from functools import cached_property

import numpy as np
from lerobot.teleoperators.teleoperator import Teleoperator

from lerobot_saivla.recording.saivla_sim import MOTOR_NAMES


class SimTeleoperator(Teleoperator):
    """Base of ``saivla_expert`` and ``saivla_pose_stream``: action features = `MOTOR_NAMES`, no feedback."""

    @cached_property
    def action_features(self) -> dict:
        return dict.fromkeys(MOTOR_NAMES, float)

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

    @staticmethod
    def to_action(command: np.ndarray) -> dict[str, float]:
        """(16,) targets → LeRobot's action dict."""
        return {name: float(value) for name, value in zip(MOTOR_NAMES, command, strict=True)}
