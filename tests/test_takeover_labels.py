"""experiments/takeover_labels.py: a takeover's first state and first labels, read from what the real scripted
expert records when it takes over down at the object (the DAgger rounds' lost lifts)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from experiments.takeover_labels import classify

os.environ.setdefault("MUJOCO_GL", "egl")


def _takeover_at_the_grasp(suite: str, task_id: int, close_steps: int, seed: int, steps: int = 20):
    """The expert plays an episode to its grasp phase, ``close_steps`` into the closing; a new expert takes over
    there. Returns the takeover's first ``steps`` (state, action, environment state) rows and the resting height."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert

    env = SaiVLABimanualEnv(suite, task_id, 16, 16, action_mode="end_effector", environment_state=True)
    observation, _ = env.reset(seed=seed)
    rest_z = float(observation["environment_state"][2])
    expert = ScriptedExpert(env)
    expert.reset()
    while expert.controllers[0].phase_index < 2:
        observation, *_ = env.step(expert.act())
    for _ in range(close_steps):
        observation, *_ = env.step(expert.act())
    takeover = ScriptedExpert(env)
    takeover.reset()
    rows = []
    for _ in range(steps):
        action = takeover.act()
        rows.append((observation["agent_pos"], action, observation["environment_state"]))
        observation, *_ = env.step(action)
    env.close()
    state, action, environment_state = (np.stack(column) for column in zip(*rows, strict=True))
    return state, action, environment_state, rest_z, env.spec_task.arm


@pytest.mark.parametrize(("suite", "task_id"), [("move_by_distance", 1), ("put_in_pot", 1)])
def test_a_takeover_closing_on_the_object_is_labelled_close_then_lift(suite, task_id):
    state, action, environment_state, rest_z, arm = _takeover_at_the_grasp(suite, task_id, 14, seed=1_000_006)
    verdict = classify(state, action, environment_state, arm, rest_z, near_m=0.015, label_steps=15)
    assert verdict == {"closed_on_resting": True, "opens": False, "rises": False}


def test_an_approach_from_above_is_not_closed_on_and_a_reopening_label_is_seen():
    state, action, environment_state, rest_z, arm = _takeover_at_the_grasp("move_by_distance", 0, 0, seed=1_000_007)
    verdict = classify(state, action, environment_state, arm, rest_z, near_m=0.015, label_steps=15)
    assert not verdict["closed_on_resting"] and not verdict["opens"]  # open at the grasp: it closes
    from lerobot_saivla.envs.expert import GRIPPER_STEP
    from lerobot_saivla.robot.model import EE_HAND_INDEX, EE_POSITION_SLICES

    reopening = action.copy()  # the old expert's labels there: open the hand at its rate and rise 6 cm
    reopening[:, EE_HAND_INDEX[arm]] = 0.02 + GRIPPER_STEP * np.arange(len(action))
    reopening[:, EE_POSITION_SLICES[arm].stop - 1] += np.linspace(0.0, 0.06, len(action))
    closed = state.copy()
    closed[0, EE_HAND_INDEX[arm]] = 0.02  # and a hand closed on the object
    relabelled = classify(closed, reopening, environment_state, arm, rest_z, near_m=0.015, label_steps=15)
    assert relabelled == {"closed_on_resting": True, "opens": True, "rises": True}
