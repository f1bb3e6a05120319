"""The shared episode loop (`lerobot_saivla.rollout`) on the real sim: who is stepped, when episodes end, what
observers see, and `EpisodeMetrics`' records of it."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest

from lerobot_saivla.envs import GYM_IDS
from lerobot_saivla.eval.metrics import EpisodeMetrics
from lerobot_saivla.robot.model import HOME_STATE
from lerobot_saivla.rollout import PerEnvController, run_episode, run_episodes, stack_observations

os.environ.setdefault("MUJOCO_GL", "egl")


def _env(max_episode_steps: int):
    return gym.make(GYM_IDS["move_by_distance"], task_id=0, observation_height=16, observation_width=16,
                    max_episode_steps=max_episode_steps)  # fmt: skip


def _hold(env, observation, step):
    return observation["agent_pos"]  # hold the measured pose


def test_each_env_is_stepped_until_its_own_episode_ends():
    envs = [_env(3), _env(5)]
    seen = []
    episodes = run_episodes(envs, PerEnvController(_hold), [7, 8], observers=[seen.append])
    assert [e.steps for e in episodes] == [3, 5]
    assert all(e.truncated and not e.terminated for e in episodes)
    assert [t.step for t in seen] == [0, 1, 2, 3, 4]
    assert [t.running.tolist() for t in seen] == [[True, True]] * 3 + [[False, True]] * 2
    assert seen[2].truncated.tolist() == [True, False] and seen[4].truncated.tolist() == [False, True]
    # The ended env keeps its last observation and info as placeholders; it is not stepped again.
    assert seen[3].next_observations[0] is seen[2].next_observations[0] and seen[4].infos[0] is seen[2].infos[0]
    assert seen[0].actions.shape == (2, 16)
    np.testing.assert_allclose(seen[0].observations[0]["agent_pos"], HOME_STATE, atol=1e-6)
    assert [e.seed for e in episodes] == [7, 8]


def test_max_steps_cuts_episodes_and_seeds_make_them_reproducible():
    first = run_episode(_env(50), _hold, seed=3, max_steps=4)
    again = run_episode(_env(50), _hold, seed=3, max_steps=4)
    other = run_episode(_env(50), _hold, seed=4, max_steps=4)
    assert first.steps == 4 and not (first.terminated or first.truncated)
    assert first.reset_info["position_error"] == again.reset_info["position_error"]
    assert first.reset_info["position_error"] != other.reset_info["position_error"]  # another scene
    assert run_episode(_env(50), _hold, seed=3, max_steps=0).steps == 0


def test_reset_hook_runs_after_the_env_reset_and_act_sees_each_step():
    calls = []
    env = _env(50)

    def act(env, observation, step):
        calls.append(("act", step, env.unwrapped.data.time))
        return observation["agent_pos"]

    run_episode(env, act, seed=0, max_steps=2, reset=lambda e: calls.append(("reset", None, e.unwrapped.data.time)))
    (_, _, reset_time), (_, first, first_time), (_, second, second_time) = calls
    assert [name for name, *_ in calls] == ["reset", "act", "act"] and (first, second) == (0, 1)
    assert first_time == reset_time  # the hook runs on the freshly reset sim, before any control step
    assert second_time == pytest.approx(reset_time + 0.05)  # one 20 Hz control step later


def test_bad_batches_are_refused_with_what_was_expected():
    with pytest.raises(ValueError, match="one seed per env: got 1 seeds for 2 envs"):
        run_episodes([_env(3), _env(3)], PerEnvController(_hold), [0])

    class OneAction:
        def reset(self, envs, observations, infos):
            pass

        def act(self, step, envs, observations, infos, running):
            return np.zeros((1, 16), dtype=np.float32)

    with pytest.raises(ValueError, match=r"returned 1 actions for 2 envs"):
        run_episodes([_env(3), _env(3)], OneAction(), [0, 1])


def test_episode_metrics_fold_the_loop_into_eval_records():
    envs = [_env(3), _env(5)]
    metrics = EpisodeMetrics(len(envs))
    records = metrics.records(run_episodes(envs, PerEnvController(_hold), [7, 8], observers=[metrics]))
    assert [r["steps"] for r in records] == [3, 5] and [r["seed"] for r in records] == [7, 8]
    assert all(not r["success"] and r["jitter"] == 0.0 for r in records)  # holding still never reverses
    assert all(r["position_error"] is not None and r["closest_approach"] > 0 for r in records)
    assert len(records[0]["joint_limit_rate_per_dim"]) == 16


def test_stack_observations_batches_nested_dicts():
    observations = [{"pixels": {"main": np.zeros((4, 4, 3))}, "agent_pos": np.ones(16)} for _ in range(3)]
    batched = stack_observations(observations)
    assert batched["pixels"]["main"].shape == (3, 4, 4, 3) and batched["agent_pos"].shape == (3, 16)


def test_episode_metrics_of_an_episode_cut_by_max_steps_keep_its_last_errors():
    metrics = EpisodeMetrics(1)
    episodes = run_episodes([_env(50).unwrapped], PerEnvController(_hold), [3], max_steps=4, observers=[metrics])
    (record,) = metrics.records(episodes)
    assert record["steps"] == 4 and not record["success"]
    assert record["position_error"] == pytest.approx(episodes[0].info["position_error"])


def test_jitter_and_jerk_follow_the_targets_the_env_accepted_not_the_ones_sent():
    """A policy that alternates far beyond the speed bound: the env accepts one bounded step each way, and the
    metrics measure that path (the joint mode too, as the end-effector mode), not the unreachable commands."""
    from lerobot_saivla.eval.metrics import jerk, jitter_rate

    far = HOME_STATE + np.where(np.arange(16) == 0, 1.0, 0.0)  # 1 rad on the first joint: over the speed bound

    def alternate(env, observation, step):
        return far if step % 2 == 0 else 2 * HOME_STATE - far

    metrics, accepted = EpisodeMetrics(1), []
    episodes = run_episodes([_env(6)], PerEnvController(alternate), [3], observers=[metrics, accepted.append])
    path = np.array([episodes[0].reset_info["joint_target"], *(t.infos[0]["joint_target"] for t in accepted)])
    assert np.all(np.abs(np.diff(path[:, 0])) < 0.5)  # bounded steps, far from the 2 rad the commands swing
    (record,) = metrics.records(episodes)
    assert record["jitter"] == pytest.approx(jitter_rate(path, dims=metrics.joint_dims))
    assert record["jerk"] == pytest.approx(jerk(path, 1.0 / metrics.fps, metrics.joint_dims))
