"""experiments/phase_timing.py: the phase steps of an episode in the real sim; what a half-speed controller reads as."""

import os

import pytest

from experiments import phase_timing

os.environ.setdefault("MUJOCO_GL", "egl")


def _slowed(expert, every: int):
    """The scripted expert advancing only on every ``every``-th step, holding the accepted target in between (the
    same motions, ``every`` times slower)."""
    calls = [0]

    def act(env, observation, step):
        calls[0] += 1
        return expert.act() if (calls[0] - 1) % every == 0 else env.commanded_target

    return act


def test_expert_phases_come_in_order_and_a_half_speed_expert_succeeds_only_past_the_horizon():
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert

    env = SaiVLABimanualEnv("move_by_distance", 0, 16, 16)
    horizon = env.spec_task.max_steps
    steps = 2 * horizon
    expert = ScriptedExpert(env)
    fast = phase_timing.run_episode(env, lambda env, observation, step: expert.act(), 0, steps, 0.03,
                                    lambda env: expert.reset())  # fmt: skip
    slow_expert = ScriptedExpert(env)
    slow = phase_timing.run_episode(env, _slowed(slow_expert, 2), 0, steps, 0.03, lambda env: slow_expert.reset())
    env.close()

    assert fast["success"] and fast["success_extended"] and not fast["diverged"]
    assert fast["reach_step"] < fast["close_step"] < fast["success_step"] < horizon
    assert fast["closest_approach"] < 0.03 and fast["guarded_steps"] == 0  # the expert never presses on the floor
    # The episode ends at success: one trace sample per 5 steps up to there.
    assert len(fast["trace"]) == fast["success_step"] // phase_timing.TRACE_EVERY + 1
    # Half speed: every phase takes about twice as long, the success lands past the horizon.
    assert not slow["success"] and slow["success_extended"]
    assert 1.7 < slow["reach_step"] / fast["reach_step"] < 2.3
    assert slow["success_step"] >= horizon

    summary = {name: phase_timing.summarize(records, horizon) for name, records in (("fast", [fast]), ("slow", [slow]))}
    assert summary["fast"]["success"] == 1 and summary["slow"]["success"] == 0
    assert summary["slow"]["success_extended"] == 1 and summary["slow"]["success_count"] == 1
    reach_ratio = phase_timing.ratio(summary["slow"]["reach_step"], summary["fast"]["reach_step"])
    assert reach_ratio == pytest.approx(slow["reach_step"] / fast["reach_step"])
    assert phase_timing.ratio(None, 100) is None and phase_timing.ratio(100, None) is None


def test_summary_counts_only_episodes_that_reached_a_phase():
    records = [
        {"success": False, "success_extended": False, "closest_approach": 0.10, "reach_step": None,
         "close_step": 300, "success_step": None, "guarded_steps": 120},
        {"success": True, "success_extended": True, "closest_approach": 0.01, "reach_step": 100,
         "close_step": 110, "success_step": 220, "guarded_steps": 0},
        {"success": False, "success_extended": True, "closest_approach": 0.02, "reach_step": 200,
         "close_step": 210, "success_step": 400, "guarded_steps": 3},
    ]  # fmt: skip
    summary = phase_timing.summarize(records, 360)
    assert summary["success"] == pytest.approx(1 / 3) and summary["success_extended"] == pytest.approx(2 / 3)
    assert summary["reach_step"] == 150 and summary["reach_count"] == 2
    assert summary["close_step"] == 210 and summary["close_count"] == 3
    assert summary["success_step"] == 310 and summary["success_count"] == 2
    assert summary["closest_approach"] == 0.02 and summary["guarded_steps"] == 3
