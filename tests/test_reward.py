"""The RL reward (`reward.chunk_reward`) term by term, on hand-made `info` sequences: success once, progress as the
error's decrease, jerk and jitter of the accepted joint targets as the evaluation defines them (and additive over
chunks), the compute term from a GFLOP count, and clear errors for what it cannot use."""

import dataclasses

import numpy as np
import pytest

from lerobot_saivla.eval.metrics import JITTER_DEADBAND, jerk, jitter_rate
from lerobot_saivla.reward import HISTORY_STEPS, chunk_reward, initial_history
from lerobot_saivla.rl import RLConfig
from lerobot_saivla.robot.model import ARM_JOINT_DIMS, CONTROL_FPS

DT = 1.0 / CONTROL_FPS
WEIGHTS = RLConfig(policy_path="unused", output_dir="unused", reward_success=2.0, reward_progress=10.0,
                   reward_jerk=1e-3, reward_jitter=0.5, reward_compute=0.1)  # fmt: skip
HOME = np.zeros(16)


def _infos(targets, errors=None, success_at=None, key="position_error"):
    infos = []
    for t, target in enumerate(targets):
        info = {
            "joint_target": np.asarray(target, dtype=np.float64),
            "is_success": success_at is not None and t >= success_at,
        }
        if errors is not None and errors[t] is not None:
            info[key] = errors[t]
        infos.append(info)
    return infos


def _still(steps):
    return [HOME.copy() for _ in range(steps)]


def test_the_weights_are_rl_config_fields():
    fields = {field.name for field in dataclasses.fields(RLConfig)}
    assert {"reward_success", "reward_progress", "reward_jerk", "reward_jitter", "reward_compute"} <= fields
    assert "reward_latency" not in fields  # wall-clock time is not a reward term: noise on shared cores


def test_success_is_paid_once_the_first_chunk_that_reaches_it():
    history = initial_history({"joint_target": HOME})
    first = chunk_reward(_infos(_still(4), success_at=2), history, None, False, 0.0, WEIGHTS)
    assert first.succeeded and first.success == 2.0
    again = chunk_reward(_infos(_still(4), success_at=0), first.history, None, first.succeeded, 0.0, WEIGHTS)
    assert again.succeeded and again.success == 0.0
    never = chunk_reward(_infos(_still(4)), history, None, False, 0.0, WEIGHTS)
    assert not never.succeeded and never.success == 0.0 and never.total == 0.0  # standing still costs nothing


def test_progress_is_the_error_decrease_in_metres_and_telescopes():
    history = initial_history({"joint_target": HOME})
    reward = chunk_reward(_infos(_still(3), errors=[0.10, 0.08, 0.05]), history, 0.12, False, 0.0, WEIGHTS)
    assert reward.progress == pytest.approx(10.0 * (0.12 - 0.05)) and reward.error == pytest.approx(0.05)
    # the first chunk of an episode (no error before it) starts from its own first step
    first = chunk_reward(_infos(_still(3), errors=[0.10, 0.08, 0.05]), history, None, False, 0.0, WEIGHTS)
    assert first.progress == pytest.approx(10.0 * 0.05)
    worse = chunk_reward(_infos(_still(2), errors=[0.06, 0.09]), history, 0.05, False, 0.0, WEIGHTS)
    assert worse.progress == pytest.approx(-10.0 * 0.04)  # moving away is penalised by the same rate
    # steps without an error are skipped; a chunk with none keeps the error before it
    gaps = chunk_reward(_infos(_still(3), errors=[None, 0.07, None]), history, 0.09, False, 0.0, WEIGHTS)
    assert gaps.progress == pytest.approx(10.0 * 0.02) and gaps.error == pytest.approx(0.07)
    silent = chunk_reward(_infos(_still(2)), history, 0.09, False, 0.0, WEIGHTS)
    assert silent.progress == 0.0 and silent.error == pytest.approx(0.09)
    pot = chunk_reward(_infos(_still(2), errors=[0.2, 0.1], key="pot_distance"), history, None, False, 0.0, WEIGHTS)
    assert pot.progress == pytest.approx(1.0)  # put_in_pot's error: the distance to the pot


def test_jerk_of_a_cubic_and_of_constant_velocity():
    joint = ARM_JOINT_DIMS[0]
    times = np.arange(-HISTORY_STEPS, 6) * DT
    path = np.zeros((len(times), 16))
    path[:, joint] = 2.0 * times**3  # q = c t³: third derivative 6c everywhere, exactly in third differences
    reward = chunk_reward(_infos(path[HISTORY_STEPS:]), path[:HISTORY_STEPS], None, False, 0.0, WEIGHTS)
    expected = 6 * 2.0 / len(ARM_JOINT_DIMS)  # one of the arm joints moves: mean over the arm joints
    assert reward.mean_abs_jerk == pytest.approx(expected, rel=1e-6)
    assert reward.jerk == pytest.approx(-1e-3 * expected, rel=1e-6)
    linear = np.zeros((len(times), 16))
    linear[:, joint] = 0.3 * times
    steady = chunk_reward(_infos(linear[HISTORY_STEPS:]), linear[:HISTORY_STEPS], None, False, 0.0, WEIGHTS)
    assert steady.mean_abs_jerk == pytest.approx(0.0, abs=1e-6) and steady.jitter == 0.0
    hand = np.zeros((len(times), 16))
    hand[:, 7] = 5.0 * times**3  # a hand dim (not an arm joint): not in jerk or jitter
    assert 7 not in ARM_JOINT_DIMS
    assert chunk_reward(_infos(hand[HISTORY_STEPS:]), hand[:HISTORY_STEPS], None, False, 0.0, WEIGHTS).jerk == 0.0


def test_jitter_counts_reversals_once_and_chunks_add_up_to_the_episode():
    joint = ARM_JOINT_DIMS[0]
    rng = np.random.default_rng(0)
    episode = np.zeros((HISTORY_STEPS + 12, 16))
    episode[HISTORY_STEPS:, joint] = np.cumsum(rng.choice([-0.01, 0.0, 0.01], size=12))
    episode[HISTORY_STEPS:, ARM_JOINT_DIMS[3]] = np.cumsum(rng.choice([-0.01, 0.01], size=12))
    history, chunks = episode[:HISTORY_STEPS], []
    for start in (0, 5, 10):  # chunks of 5, 5 and 2 steps (the last one cut short by the episode's end)
        reward = chunk_reward(_infos(episode[HISTORY_STEPS + start : HISTORY_STEPS + start + 5]), history, None,
                              False, 0.0, WEIGHTS)  # fmt: skip
        chunks.append((reward, min(5, 12 - start)))
        history = reward.history
    steps = sum(t for _, t in chunks)
    # the steps-weighted chunk rates are the evaluation's rates over the whole episode (from the resting start)
    whole_jitter = jitter_rate(episode[1:], JITTER_DEADBAND, ARM_JOINT_DIMS)
    whole_jerk = jerk(episode, DT, ARM_JOINT_DIMS)["mean_abs"]
    assert sum(r.jitter_rate * t for r, t in chunks) / steps == pytest.approx(whole_jitter)
    assert sum(r.mean_abs_jerk * t for r, t in chunks) / steps == pytest.approx(whole_jerk)
    assert whole_jitter > 0
    # a reversal every step on one of the 14 arm joints: every pair of deltas flips on that joint
    zigzag = np.zeros((HISTORY_STEPS + 4, 16))
    zigzag[:, joint] = [0.0, 0.0, 0.0, 0.01, 0.0, 0.01, 0.0]
    reward = chunk_reward(_infos(zigzag[HISTORY_STEPS:]), zigzag[:HISTORY_STEPS], None, False, 0.0, WEIGHTS)
    assert reward.jitter_rate == pytest.approx(
        3 / (4 * len(ARM_JOINT_DIMS))
    )  # pairs 2-4 of 4 flip (the first starts at rest)
    assert reward.jitter == pytest.approx(-0.5 * reward.jitter_rate)


def test_compute_term_and_total():
    history = initial_history({"joint_target": HOME})
    reward = chunk_reward(_infos(_still(3), errors=[0.05, 0.04, 0.03], success_at=2), history, 0.05, False, 0.3,
                          WEIGHTS)  # fmt: skip
    assert reward.compute == pytest.approx(-0.1 * 0.3)
    assert reward.total == pytest.approx(2.0 + 10.0 * 0.02 - 0.03)
    assert reward.total == pytest.approx(
        reward.success + reward.progress + reward.jerk + reward.jitter + reward.compute
    )


def test_what_the_reward_cannot_use_is_refused_clearly():
    history = initial_history({"joint_target": HOME})
    with pytest.raises(ValueError, match="at least one executed step"):
        chunk_reward([], history, None, False, 0.0, WEIGHTS)
    with pytest.raises(KeyError, match="joint_target"):
        chunk_reward([{"is_success": False}], history, None, False, 0.0, WEIGHTS)
    with pytest.raises(KeyError, match="reset"):
        initial_history({"position_error": 0.1})
    with pytest.raises(ValueError, match=r"history must be the last 3 .* got \(2, 16\)"):
        chunk_reward(_infos(_still(2)), history[:2], None, False, 0.0, WEIGHTS)
    with pytest.raises(ValueError, match="gflop"):
        chunk_reward(_infos(_still(2)), history, None, False, -1.0, WEIGHTS)
