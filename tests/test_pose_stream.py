"""The pose-stream teleoperator: VR-style hand poses → joint targets through IK, within rate and safety limits."""

import json
import logging
import math
import socket
import time

import mujoco
import numpy as np
import pytest

from lerobot_saivla.recording import SaiVLAPoseStreamConfig
from lerobot_saivla.recording.pose_stream import PoseToJointMapper
from lerobot_saivla.robot.ik import rotation_error
from lerobot_saivla.robot.kinematics import forward_kinematics
from lerobot_saivla.robot.model import ARMS, HOME_STATE, JOINT_LOWER, JOINT_UPPER

REACH_TOLERANCE_M = 0.005  # mapped targets put each hand within 5 mm of the streamed pose
ORIENTATION_TOLERANCE_RAD = math.radians(2.0)


def _pose_message(state: np.ndarray, grip: tuple[float, float] = (0.0, 0.0)) -> dict:
    poses = forward_kinematics(state)
    message = {}
    for arm, g in zip(ARMS, grip, strict=True):
        quaternion = np.zeros(4)
        mujoco.mju_mat2Quat(quaternion, poses[arm]["rotation"].flatten())
        message[arm] = {"position": poses[arm]["position"].tolist(), "quaternion": quaternion.tolist(), "grip": g}
    return message


@pytest.fixture(scope="module")
def expert_poses(tmp_path_factory):
    """A pose file from a real expert demonstration (its joint targets through forward kinematics), as a VR
    operator's hands would move, plus the joint trajectory it came from."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert

    env = SaiVLABimanualEnv("put_in_pot", 0, 16, 16)
    env.reset(seed=1_000_007)
    expert = ScriptedExpert(env)
    expert.reset()
    commands = []
    for _ in range(160):
        commands.append(expert.act())
        env.step(commands[-1])
    env.close()
    commands = np.array(commands)
    path = tmp_path_factory.mktemp("poses") / "poses.jsonl"
    lines = []
    for command in commands:
        grips = tuple(float(1.0 - command[offset * 8 + 7] / 0.04) for offset in range(2))
        lines.append(json.dumps(_pose_message(command, grips)))
    path.write_text("\n".join(lines) + "\n")
    return path, commands


def test_replayed_pose_file_is_reached_within_joint_and_velocity_limits(expert_poses):
    from lerobot.teleoperators.utils import make_teleoperator_from_config

    path, commands = expert_poses
    config = SaiVLAPoseStreamConfig(source=str(path))
    teleop = make_teleoperator_from_config(config)  # LeRobot's own factory finds our class
    teleop.connect()
    targets = []
    for _ in range(len(commands)):
        action = teleop.get_action()
        targets.append([action[name] for name in sorted(action, key=list(teleop.action_features).index)])
    metadata = teleop.metadata()
    teleop.disconnect()
    targets = np.array(targets)  # (T, 16)
    joints = [i for i in range(16) if i % 8 != 7]
    assert np.all(targets[:, joints] >= np.tile(JOINT_LOWER, 2) - 1e-9)
    assert np.all(targets[:, joints] <= np.tile(JOINT_UPPER, 2) + 1e-9)
    steps = np.abs(np.diff(np.vstack([HOME_STATE, targets]), axis=0))
    assert steps[:, joints].max() <= config.max_joint_step + 1e-6  # velocity limit per step (float32 actions)
    assert steps[:, [7, 15]].max() <= config.max_gripper_step + 1e-6
    reached, wanted = forward_kinematics(targets), forward_kinematics(commands)
    for arm in ARMS:
        position_error = np.linalg.norm(reached[arm]["position"] - wanted[arm]["position"], axis=1)
        assert position_error.max() < REACH_TOLERANCE_M, (arm, position_error.max())
        angles = [
            np.linalg.norm(rotation_error(a, b))
            for a, b in zip(reached[arm]["rotation"], wanted[arm]["rotation"], strict=True)
        ]
        assert max(angles) < ORIENTATION_TOLERANCE_RAD
    assert np.abs(targets[:, [7, 15]] - commands[:, [7, 15]]).max() < 0.005  # grips follow
    assert metadata["source"] == f"pose_stream:{path}" and metadata["steps"] == len(commands)
    assert metadata["events"].get("unreachable", 0) == 0


def test_bad_poses_are_clamped_or_refused_with_a_logged_reason(caplog):
    config = SaiVLAPoseStreamConfig()
    mapper = PoseToJointMapper(config)
    home = _pose_message(HOME_STATE)
    with caplog.at_level(logging.WARNING, logger="lerobot_saivla.recording.pose_stream"):
        # NaN: the arm holds its target.
        nan = json.loads(json.dumps(home))
        nan["left"]["position"][0] = float("nan")
        held = mapper.step(json.dumps(nan))
        assert np.allclose(held, HOME_STATE, atol=1e-6) and mapper.events["non_finite"] == 1
        # A 20 cm jump in one step: clamped to max_cartesian_step.
        jump = json.loads(json.dumps(home))
        jump["right"]["position"][1] += 0.20
        target = mapper.step(jump)
        moved = forward_kinematics(target)["right"]["position"] - np.asarray(home["right"]["position"])
        assert mapper.events["rate_limited"] >= 1 and np.linalg.norm(moved) <= config.max_cartesian_step + 1e-3
        # Not JSON / missing fields.
        mapper.step("{not json")
        mapper.step({"left": {"position": [0.1, 0.2]}, "right": home["right"]})
        assert mapper.events["malformed"] == 2
        # Far out of reach (and below the table): clamped to the workspace, then refused once unreachable.
        far = json.loads(json.dumps(home))
        far["left"]["position"] = [0.6, 0.65, -0.5]
        for _ in range(150):
            target = mapper.step(far)
        assert mapper.events["workspace"] >= 1 and mapper.events["unreachable"] >= 1
        assert np.all(np.isfinite(target)) and np.all(target[:7] >= JOINT_LOWER) and np.all(target[:7] <= JOINT_UPPER)
    reasons = " ".join(record.getMessage() for record in caplog.records)
    for reason in ("non_finite", "rate_limited", "malformed", "workspace", "unreachable"):
        assert reason in reasons


def test_socket_stream_on_loopback_feeds_the_teleoperator():
    from lerobot_saivla.recording.pose_stream import SocketPoseSource

    with pytest.raises(ValueError, match="loopback only"):
        SocketPoseSource("tcp://0.0.0.0:0")
    source = SocketPoseSource("tcp://127.0.0.1:0")
    try:
        assert source.next() is None
        message = _pose_message(HOME_STATE, grip=(1.0, 0.0))
        with socket.create_connection(("127.0.0.1", source.port), timeout=5) as client:
            client.sendall((json.dumps(message) + "\n").encode())
            deadline = time.time() + 5
            while source.next() is None and time.time() < deadline:
                time.sleep(0.01)
        assert json.loads(source.next()) == message
        mapper = PoseToJointMapper(SaiVLAPoseStreamConfig())
        target = mapper.step(source.next())
        assert target[7] < HOME_STATE[7]  # the left grip closes (rate limited), the right stays open
        assert target[15] == pytest.approx(HOME_STATE[15])
    finally:
        source.close()


def test_config_rejects_non_positive_limits_and_missing_files(tmp_path):
    with pytest.raises(ValueError, match="max_joint_step must be > 0"):
        SaiVLAPoseStreamConfig(max_joint_step=0.0)
    from lerobot_saivla.recording.pose_stream import FilePoseSource

    with pytest.raises(FileNotFoundError, match="JSON-lines"):
        FilePoseSource(tmp_path / "missing.jsonl")
