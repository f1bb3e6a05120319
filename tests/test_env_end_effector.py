"""The sim's end-effector action mode: grasp-centre poses in, IK to joint targets, the joint mode's safety layer."""

from __future__ import annotations

import math
import os

import gymnasium as gym
import numpy as np
import pytest

from lerobot_saivla.envs import GYM_IDS
from lerobot_saivla.envs.bimanual_env import WORKSPACE_LOW, SaiVLABimanualEnv
from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
from lerobot_saivla.robot.kinematics import end_effector_state, rotation_matrix, rotation_vector
from lerobot_saivla.robot.model import (
    EE_ACTION_DIM,
    EE_HAND_INDEX,
    EE_POSITION_SLICES,
    EE_ROTATION_SLICES,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    HOME_STATE,
)

os.environ.setdefault("MUJOCO_GL", "egl")

POSITION_GRID = 0.005  # m: the ternary grid's δp
ANGLE_GRID = math.radians(1.0)  # rad: the angular grid


def _env(**kwargs) -> SaiVLABimanualEnv:
    return SaiVLABimanualEnv("move_by_distance", 0, 16, 16, action_mode="end_effector", **kwargs)


def _hold(env, target, steps: int):
    for _ in range(steps):
        observation, _, _, _, info = env.step(target)
    return observation, info


def test_home_is_zero_rotation_and_the_state_matches_forward_kinematics():
    env = _env()
    observation, _ = env.reset(seed=0)
    state = observation["agent_pos"]
    assert state.shape == env.observation_space["agent_pos"].shape == env.action_space.shape == (EE_ACTION_DIM,)
    for arm in ("left", "right"):
        np.testing.assert_allclose(state[EE_ROTATION_SLICES[arm]], 0.0, atol=2e-3)  # the home orientation
    # The measured state is the robot description's forward kinematics of the measured joints.
    joints = env.data.qpos[env.index.arm_qpos]
    np.testing.assert_allclose(state, end_effector_state(joints), atol=1e-5)


def test_the_mapped_joints_reach_the_commanded_pose_within_the_grid():
    env = _env()
    observation, _ = env.reset(seed=1)
    target = observation["agent_pos"].astype(np.float64).copy()
    target[EE_POSITION_SLICES["left"]] += [0.04, -0.03, -0.08]
    target[EE_ROTATION_SLICES["left"]] += [0.0, 0.1, -0.2]  # rad
    target[EE_POSITION_SLICES["right"]] += [0.02, 0.05, -0.05]
    target[EE_HAND_INDEX["right"]] = GRIPPER_CLOSED
    observation, info = _hold(env, target, 40)
    reached = observation["agent_pos"]
    for arm in ("left", "right"):
        assert np.abs(reached[EE_POSITION_SLICES[arm]] - target[EE_POSITION_SLICES[arm]]).max() < POSITION_GRID
        assert np.abs(reached[EE_ROTATION_SLICES[arm]] - target[EE_ROTATION_SLICES[arm]]).max() < ANGLE_GRID
    assert reached[EE_HAND_INDEX["right"]] < 0.005  # closing on nothing
    assert not info["workspace_violation"] and info["joint_target"].shape == (16,)
    np.testing.assert_array_equal(info["joint_target"], env.commanded_target)


def test_safety_flags_hold_in_end_effector_mode():
    env = _env()
    observation, _ = env.reset(seed=2)
    jump = observation["agent_pos"].astype(np.float64).copy()
    jump[EE_POSITION_SLICES["left"]] += [0.3, 0.0, 0.0]  # 30 cm in one step: far above the joint speed bound
    _, _, _, _, info = env.step(jump)
    assert info["safety_clamped"] and info["speed_limit_clamped"].any()
    below = observation["agent_pos"].astype(np.float64).copy()
    below[EE_POSITION_SLICES["left"].start + 2] = -0.2  # under the table
    observation, info = _hold(env, below, 25)
    assert info["workspace_violation"]
    assert observation["agent_pos"][EE_POSITION_SLICES["left"].start + 2] > WORKSPACE_LOW[2] - 0.01


def test_wrong_shape_and_non_finite_actions_are_refused():
    env = _env()
    env.reset(seed=3)
    with pytest.raises(ValueError, match=r"shape \(14,\) in action_mode='end_effector'.*got shape \(16,\)"):
        env.step(HOME_STATE)
    nan = np.zeros(EE_ACTION_DIM)
    nan[4] = np.nan
    with pytest.raises(ValueError, match=r"NaN/inf at indices \[4\]"):
        env.step(nan)
    rejecting = _env(invalid_action="reject")
    rejecting.reset(seed=3)
    before = rejecting.commanded_target
    _, _, _, _, info = rejecting.step(nan)
    assert info["action_rejected"]
    np.testing.assert_array_equal(rejecting.commanded_target, before)  # the arm holds
    with pytest.raises(ValueError, match="action_mode must be one of"):
        SaiVLABimanualEnv("move_by_distance", 0, 16, 16, action_mode="cartesian")


def test_rotation_targets_are_continuous_through_the_home_pose():
    env = _env()
    observation, _ = env.reset(seed=4)
    target = observation["agent_pos"].astype(np.float64).copy()
    measured = []
    for roll in np.linspace(-0.1, 0.1, 9):  # the hands' roll sits at 180° at home, where Euler angles wrap
        target[EE_ROTATION_SLICES["left"]] = [roll, 0.0, 0.0]
        observation, _ = _hold(env, target, 6)
        measured.append(observation["agent_pos"][EE_ROTATION_SLICES["left"]][0])
    steps = np.diff(measured)
    assert np.all(steps > 0) and np.all(steps < 0.05)  # monotone through zero, no wrap
    # The maps themselves: exp / log are inverse away from π, and zero maps to the identity.
    vectors = np.array([[0.0, 0.0, 0.0], [1e-9, 0.0, 0.0], [0.3, -0.2, 0.1], [0.0, 0.0, 3.0]])
    np.testing.assert_allclose(rotation_vector(rotation_matrix(vectors)), vectors, atol=1e-9)
    np.testing.assert_allclose(rotation_matrix(np.zeros(3)), np.eye(3))


def test_the_lerobot_env_config_and_gym_ids_pass_the_mode():
    config = SaiVLABimanualEnvConfig(task="move_by_distance", action_mode="end_effector")
    assert config.features["action"].shape == config.features["agent_pos"].shape == (EE_ACTION_DIM,)
    assert config.gym_kwargs["action_mode"] == "end_effector"
    with pytest.raises(ValueError, match=r"--env\.action_mode must be one of"):
        SaiVLABimanualEnvConfig(task="move_by_distance", action_mode="cartesian")
    env = gym.make(GYM_IDS["put_in_pot"], task_id=0, observation_height=16, observation_width=16,
                   action_mode="end_effector")  # fmt: skip
    observation, _ = env.reset(seed=0)
    assert observation["agent_pos"].shape == (EE_ACTION_DIM,)


def test_joint_mode_reports_its_accepted_joint_target_too():
    env = SaiVLABimanualEnv("move_by_distance", 0, 16, 16)
    observation, _ = env.reset(seed=0)
    _, _, _, _, info = env.step(observation["agent_pos"] + 0.01)
    np.testing.assert_array_equal(info["joint_target"], env.commanded_target)


@pytest.mark.parametrize(("suite", "task_id"), [("move_by_distance", 0), ("put_in_pot", 0)])
def test_the_scripted_expert_succeeds_in_end_effector_mode_within_the_grid(suite, task_id):
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.rollout import run_episode

    env = SaiVLABimanualEnv(suite, task_id, 16, 16, action_mode="end_effector")
    expert, commands = [], []

    def reset(env):
        expert[:] = [ScriptedExpert(env)]
        expert[0].reset()

    def act(env, observation, step):
        commands.append(expert[0].act())
        return commands[-1]

    episode = run_episode(env, act, seed=1_000_000, max_steps=env.spec_task.max_steps, reset=reset)
    assert episode.info["is_success"] and episode.terminated
    change = np.abs(np.diff(np.array(commands, dtype=np.float64), axis=0))  # (T - 1, 14) per control step
    for arm in ("left", "right"):
        assert change[:, EE_POSITION_SLICES[arm]].max() <= POSITION_GRID  # ≤ δp per axis
        assert change[:, EE_ROTATION_SLICES[arm]].max() <= ANGLE_GRID  # ≤ 1° per axis


def test_wrist_rois_project_an_end_effector_state_directly():
    from lerobot_saivla.robot.camera import roi_geometry

    env = _env()
    env.reset(seed=5)
    joints = env.data.qpos[env.index.arm_qpos].copy()[None]  # (1, 16)
    calibration = env.camera_calibration("main")
    from_joints = roi_geometry(joints, calibration)
    from_poses = roi_geometry(end_effector_state(joints), calibration)  # (1, 14): positions read, no kinematics
    np.testing.assert_allclose(from_poses.boxes, from_joints.boxes, atol=1e-6)
    with pytest.raises(ValueError, match=r"joint state \(16\) or end-effector state \(14\)"):
        roi_geometry(np.zeros((1, 7)), calibration)


def test_recording_configs_check_the_action_mode(tmp_path):
    from lerobot_saivla.recording.config_saivla_expert import SaiVLAExpertConfig
    from lerobot_saivla.recording.config_saivla_sim import SaiVLASimConfig
    from lerobot_saivla.recording.generate import GeneratorConfig

    with pytest.raises(ValueError, match="a joint-mode remedy for now"):
        GeneratorConfig(root=tmp_path / "x", action_mode="end_effector", push_deg=2.0)
    with pytest.raises(ValueError, match="action_mode must be one of"):
        GeneratorConfig(root=tmp_path / "y", action_mode="cartesian")
    with pytest.raises(ValueError, match=r"--robot\.action_mode must be one of"):
        SaiVLASimConfig(action_mode="cartesian")
    with pytest.raises(ValueError, match=r"--teleop\.action_mode must be one of"):
        SaiVLAExpertConfig(action_mode="cartesian")


@pytest.mark.parametrize(
    ("suite", "task_id", "takeover_phase"),
    [("move_by_distance", 0, 4), ("move_by_distance", 1, 5), ("put_in_pot", 1, 4)],
)
def test_an_expert_taking_over_a_held_object_carries_it_on_without_letting_go(suite, task_id, takeover_phase):
    """A DAgger takeover mid-carry (phase 4: over the goal at carry height) or mid-set-down (phase 5: lowering onto
    the goal) starts from the object in the hand: the new expert keeps the hand closed until it is over the goal
    and places the object there, as a policy's recovery label should."""
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.rollout import run_episode

    env = SaiVLABimanualEnv(suite, task_id, 16, 16, action_mode="end_effector")
    state = {"expert": None, "takeover": None, "offset": None}
    openings = []  # after the takeover: (the new plan's phase, the task hand's commanded opening, the object's lift)

    def reset(env):
        state["expert"] = ScriptedExpert(env)
        state["expert"].reset()

    def act(env, observation, step):
        expert = state["expert"]
        if state["takeover"] is None and expert.controllers[0].phase_index == takeover_phase:
            for _ in range(8):  # a few steps into the phase, so the hand is moving with the object
                command = expert.act()
                env.step(command)
            state["takeover"], state["offset"] = step, ScriptedExpert(env).held_offset()
            state["expert"] = ScriptedExpert(env)  # a new expert plans from the state reached
            state["expert"].reset()
        command = state["expert"].act()
        if state["takeover"] is not None:
            lift = float(env.data.xpos[env._object_body][2] - env._start_z)
            hand = command[EE_HAND_INDEX[env.spec_task.arm]]
            openings.append((state["expert"].controllers[0].phase_index, hand, lift))
        return command

    episode = run_episode(env, act, seed=1_000_003, max_steps=env.spec_task.max_steps, reset=reset)
    assert state["takeover"] is not None and state["offset"] is not None  # the takeover found the object held
    assert np.linalg.norm(state["offset"]) < 0.04
    assert episode.info["is_success"] and episode.terminated
    phases = len(state["expert"].controllers[0].phases)
    assert phases == (4 if takeover_phase == 5 else 5)  # corrected in place near the goal, else carried over it
    before_release = [(opening, lift) for phase, opening, lift in openings if phase < phases - 2]
    assert before_release and all(opening <= GRIPPER_CLOSED + 1e-6 for opening, _ in before_release)
    assert min(lift for _, lift in before_release[:-10]) > 0.005  # never dropped before the set-down


def test_an_expert_taking_over_beside_the_object_descends_to_the_grasp_without_going_back_up():
    """A takeover mid-descent (phase 1, the hand above the object and open) plans its hover at the hand's own height,
    not the approach height 12 cm up: the recovery's commanded height falls monotonically to the grasp (the labels
    there point down, as the demonstrations' do), and the episode still succeeds."""
    from lerobot_saivla.envs.expert import APPROACH_HEIGHT, ScriptedExpert
    from lerobot_saivla.rollout import run_episode

    env = SaiVLABimanualEnv("move_by_distance", 1, 16, 16, action_mode="end_effector")
    state = {"expert": None, "takeover": False, "heights": []}
    z = EE_POSITION_SLICES[env.spec_task.arm].stop - 1  # the task arm's commanded height in the pose command

    def reset(env):
        state["expert"] = ScriptedExpert(env)
        state["expert"].reset()

    def act(env, observation, step):
        expert = state["expert"]
        if not state["takeover"] and expert.controllers[0].phase_index == 1:
            for _ in range(12):  # some 5 cm down from the approach height
                env.step(expert.act())
            state["takeover"], state["expert"] = True, ScriptedExpert(env)
            state["expert"].reset()
            hover, grasp = (phase.position for phase in state["expert"].controllers[0].phases[:2])
            assert hover[2] - grasp[2] < APPROACH_HEIGHT - 0.03  # the hand's own height, not back up
        command = state["expert"].act()
        if state["takeover"] and state["expert"].controllers[0].phase_index <= 1:
            state["heights"].append(float(command[z]))
        return command

    episode = run_episode(env, act, seed=1_000_004, max_steps=env.spec_task.max_steps, reset=reset)
    assert state["takeover"] and len(state["heights"]) > 5
    assert np.all(np.diff(state["heights"]) <= 1e-6)  # down all the way to the grasp
    assert episode.info["is_success"] and episode.terminated


@pytest.mark.parametrize(("suite", "task_id", "close_steps"), [("move_by_distance", 1, 14), ("put_in_pot", 1, 14),
                                                               ("move_by_distance", 1, 0)])  # fmt: skip
def test_an_expert_taking_over_at_the_grasp_finishes_it_without_opening_or_going_back_up(suite, task_id, close_steps):
    """A takeover down at the object (phase 2, closing): ``close_steps`` into the closing, the pads on the object,
    the new expert closes where the hand is and lifts (`closed_on_offset`); at its start (open, at the grasp) it
    closes without a hover. Either way its labels there are the demonstrations' "close, then lift": the commanded
    opening never widens before the set-down, the hand never rises before it has closed, and the episode succeeds."""
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.rollout import run_episode

    env = SaiVLABimanualEnv(suite, task_id, 16, 16, action_mode="end_effector")
    arm = env.spec_task.arm
    z = EE_POSITION_SLICES[arm].stop - 1
    state = {"expert": None, "takeover": None, "closed_on": None, "commands": []}

    def reset(env):
        state["expert"] = ScriptedExpert(env)
        state["expert"].reset()

    def act(env, observation, step):
        expert = state["expert"]
        if state["takeover"] is None and expert.controllers[0].phase_index == 2:
            for _ in range(close_steps):
                env.step(expert.act())
            state["takeover"], state["expert"] = step, ScriptedExpert(env)
            state["closed_on"] = state["expert"].closed_on_offset()
            state["expert"].reset()
            state["z0"] = float(env.data.site_xpos[env.index.tcp_sites[arm]][2])
        command = state["expert"].act()
        if state["takeover"] is not None:
            state["commands"].append((state["expert"].controllers[0].phase_index, command[EE_HAND_INDEX[arm]],
                                      float(command[z])))  # fmt: skip
        return command

    episode = run_episode(env, act, seed=1_000_005, max_steps=env.spec_task.max_steps, reset=reset)
    assert state["takeover"] is not None
    assert (state["closed_on"] is not None) == (close_steps > 0)  # pads on it and narrower: closing on it
    phases = state["expert"].controllers[0].phases
    assert phases[0].gripper == (GRIPPER_CLOSED if close_steps else GRIPPER_OPEN)
    assert phases[0].position[2] < state["z0"] + 0.01  # no hover above the object
    release = len(phases) - 2
    openings = [opening for phase, opening, _ in state["commands"] if phase < release]
    assert np.all(np.diff(openings) <= 1e-6)  # closes, and stays closed until the set-down
    first_lift = next(k for k, (_, opening, _) in enumerate(state["commands"]) if opening <= GRIPPER_CLOSED + 1e-6)
    heights = [height for _, _, height in state["commands"][:first_lift]]
    assert max(heights, default=state["z0"]) < state["z0"] + 0.005  # down at the object until the hand has closed
    assert episode.info["is_success"] and episode.terminated
