"""Pose streams (a file or a loopback socket) and their mapping to joint targets through IK with rate and safety
limits (paper §Data: VR pose streams are mapped to joint-space trajectories with rate and safety limits, logged
alongside the data).

Every command that is clamped or refused is counted by reason (``non_finite``, ``malformed``, ``workspace``,
``rate_limited``, ``unreachable``, ``joint_rate``) and logged (the first few of each reason), and the counts go to
the dataset's meta.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from collections import Counter
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

from lerobot_saivla.envs.bimanual_env import WORKSPACE_HIGH, WORKSPACE_LOW
from lerobot_saivla.robot.ik import ArmIK, rotation_error
from lerobot_saivla.robot.model import (
    ARM_JOINT_SLICES,
    ARMS,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    HAND_INDEX,
    HOME_STATE,
    JOINT_LOWER,
    JOINT_UPPER,
    compile_bimanual_model,
)

logger = logging.getLogger(__name__)

MAX_LOGS_PER_REASON = 5
REFUSALS = ("non_finite", "malformed", "unreachable")  # the arm holds its previous target
CLAMPS = ("workspace", "rate_limited", "joint_rate")  # the command is limited and still executed


class FilePoseSource:
    """Replays a JSON-lines pose file, one message per `next()`; holds the last message at the end."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"Pose file {self.path} does not exist; expected a JSON-lines file of poses.")
        self._lines = [line for line in self.path.read_text().splitlines() if line.strip()]
        self._index = 0

    def next(self) -> str | None:
        if not self._lines:
            return None
        line = self._lines[min(self._index, len(self._lines) - 1)]
        self._index += 1
        return line

    @property
    def exhausted(self) -> bool:
        return self._index >= len(self._lines)

    def close(self) -> None:
        pass


class SocketPoseSource:
    """Listens on a loopback TCP port; a client streams JSON lines; `next()` returns the latest complete line."""

    def __init__(self, url: str) -> None:
        parsed = urlparse(url)
        if parsed.scheme != "tcp" or parsed.hostname not in ("127.0.0.1", "localhost", "::1") or parsed.port is None:
            raise ValueError(
                f"Pose socket must be tcp://127.0.0.1:<port> (port 0: any free port; loopback only: a teleoperation "
                f"stream must not be reachable from the network), got {url!r}."
            )
        self._server = socket.create_server((parsed.hostname, parsed.port))
        self._server.settimeout(0.2)
        self._latest: str | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True, name="saivla-pose-stream")
        self._thread.start()

    @property
    def port(self) -> int:
        return self._server.getsockname()[1]

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                connection, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with connection, connection.makefile("r") as stream:
                for line in stream:
                    if self._stop.is_set():
                        return
                    if line.strip():
                        with self._lock:
                            self._latest = line

    def next(self) -> str | None:
        with self._lock:
            return self._latest

    exhausted = False

    def close(self) -> None:
        self._stop.set()
        self._server.close()
        self._thread.join(timeout=1.0)


def open_pose_source(source: str):
    return SocketPoseSource(source) if source.startswith("tcp://") else FilePoseSource(source)


def _quat_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    import mujoco

    matrix = np.zeros(9)
    mujoco.mju_quat2Mat(matrix, quaternion / np.linalg.norm(quaternion))
    return matrix.reshape(3, 3)


def _limited_rotation(goal: np.ndarray, current: np.ndarray, max_angle: float) -> tuple[np.ndarray, bool]:
    """``goal`` rotation, or ``current`` turned towards it by at most ``max_angle`` (rad)."""
    import mujoco

    error = rotation_error(goal, current)  # world-frame axis-angle
    angle = float(np.linalg.norm(error))
    if angle <= max_angle:
        return goal, False
    quat, matrix = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(quat, error / angle, max_angle)
    mujoco.mju_quat2Mat(matrix, quat)
    return matrix.reshape(3, 3) @ current, True


class PoseToJointMapper:
    """Maps pose messages to 16-D joint targets (per arm 7 joints + hand opening), one control step per call.

    Args:
        config: a `SaiVLAPoseStreamConfig` (limits and tolerances).
        start: (16,) joint targets to start from (default: the home posture).
    """

    def __init__(self, config, start: np.ndarray | None = None) -> None:
        import mujoco

        self.config = config
        self.workspace = (WORKSPACE_LOW, WORKSPACE_HIGH)
        self.model = compile_bimanual_model((), wrist_cameras=False, with_pot=False)
        self.data = mujoco.MjData(self.model)
        self.ik = {arm: ArmIK(self.model, self.data, arm) for arm in ARMS}
        self.target = np.array(HOME_STATE if start is None else start, dtype=np.float64)  # (16,)
        self.goal = {}  # per arm: (position (3,), rotation (3, 3)) last commanded
        for arm in ARMS:
            self.goal[arm] = self.ik[arm].forward(self.target[ARM_JOINT_SLICES[arm]])
        self.events: Counter = Counter()
        self.steps = 0

    def _note(self, reason: str, arm: str, detail: str) -> None:
        self.events[reason] += 1
        if self.events[reason] <= MAX_LOGS_PER_REASON:
            action = "refused (arm holds)" if reason in REFUSALS else "clamped"
            logger.warning("pose stream step %d, %s arm: %s %s: %s", self.steps, arm, reason, action, detail)

    def _parse_arm(self, message: dict, arm: str):
        entry = message.get(arm)
        if not isinstance(entry, dict) or not {"position", "quaternion"} <= entry.keys():
            self._note("malformed", arm, f"expected {{'position': [3], 'quaternion': [4], 'grip': g}}, got {entry!r}")
            return None
        try:
            position = np.asarray(entry["position"], dtype=np.float64).reshape(3)
            quaternion = np.asarray(entry["quaternion"], dtype=np.float64).reshape(4)
            grip = float(entry.get("grip", 0.0))
        except (TypeError, ValueError) as error:
            self._note("malformed", arm, f"{error}: {entry!r}")
            return None
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion)) and np.isfinite(grip)):
            self._note("non_finite", arm, f"position {position}, quaternion {quaternion}, grip {grip}")
            return None
        if np.linalg.norm(quaternion) < 1e-6:
            self._note("malformed", arm, "zero quaternion")
            return None
        return position, _quat_to_matrix(quaternion), grip

    def step(self, line: str | dict | None) -> np.ndarray:
        """One control step: the next (16,) joint targets for pose message ``line`` (None: hold)."""
        self.steps += 1
        message = line
        if isinstance(line, str):
            try:
                message = json.loads(line)
            except json.JSONDecodeError as error:
                self._note("malformed", "both", f"not JSON ({error})")
                message = None
        if message is None:
            return self.target.astype(np.float32)
        if not isinstance(message, dict):
            self._note("malformed", "both", f"expected a JSON object, got {type(message).__name__}")
            return self.target.astype(np.float32)
        config = self.config
        for arm in ARMS:
            parsed = self._parse_arm(message, arm)
            if parsed is None:
                continue
            position, rotation, grip = parsed
            clamped = np.clip(position, *self.workspace)
            if not np.allclose(clamped, position):
                self._note("workspace", arm, f"{position.round(3)} -> {clamped.round(3)}")
            last_position, last_rotation = self.goal[arm]
            move = clamped - last_position
            distance = float(np.linalg.norm(move))
            if distance > config.max_cartesian_step:
                self._note("rate_limited", arm, f"jump of {distance * 100:.1f} cm in one step")
                clamped = last_position + move * (config.max_cartesian_step / distance)
            rotation, turned = _limited_rotation(rotation, last_rotation, config.max_rotation_step)
            if turned:
                self._note("rate_limited", arm, "rotation faster than max_rotation_step")
            joints = ARM_JOINT_SLICES[arm]
            q_previous = self.target[joints]
            q_goal = self.ik[arm].solve(q_previous, clamped, rotation, iterations=20)
            residual = float(np.linalg.norm(self.ik[arm].forward(q_goal)[0] - clamped))
            if residual > config.reach_tolerance:
                self._note("unreachable", arm, f"IK misses {clamped.round(3)} by {residual * 100:.1f} cm")
                continue
            step = np.clip(q_goal - q_previous, -config.max_joint_step, config.max_joint_step)
            if not np.allclose(step, q_goal - q_previous):
                self._note("joint_rate", arm, "joint speed above max_joint_step")
            self.target[joints] = np.clip(q_previous + step, JOINT_LOWER, JOINT_UPPER)
            self.goal[arm] = (clamped, rotation)
            opening = GRIPPER_OPEN - float(np.clip(grip, 0.0, 1.0)) * (GRIPPER_OPEN - GRIPPER_CLOSED)
            hand = HAND_INDEX[arm]
            delta = np.clip(opening - self.target[hand], -config.max_gripper_step, config.max_gripper_step)
            self.target[hand] += delta
        return self.target.astype(np.float32)
