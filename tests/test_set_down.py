"""experiments/set_down.py: the set-down measurements of a real sim episode and the attribution of a failure."""

import os

import numpy as np

from experiments import set_down

os.environ.setdefault("MUJOCO_GL", "egl")

TOLERANCE, HEIGHT, SPEED = 0.01, 0.03, 0.05


def _env():
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv

    return SaiVLABimanualEnv("move_by_distance", 0, 16, 16, environment_state=True, action_mode="end_effector")


def test_the_expert_carries_onto_the_target_and_lets_go_at_the_table():
    from lerobot_saivla.envs.expert import ScriptedExpert

    env = _env()
    expert = ScriptedExpert(env)
    record = set_down.measure_episode(env, lambda env, observation, step: expert.act(), 0, 0.02,
                                      lambda env: expert.reset())  # fmt: skip
    env.close()

    assert record["success"] and record["final_error"] <= TOLERANCE
    assert record["carry_start"] < record["release_step"] <= record["steps"]
    assert record["carry_steps"] > 20
    assert record["closest_carried_error"] < TOLERANCE and abs(record["closest_along"]) < TOLERANCE
    assert record["release_error"] < TOLERANCE and record["release_height"] < 0.005  # set down, then opened
    assert record["release_speed"] < SPEED
    assert set_down.attribute(record, TOLERANCE, HEIGHT, SPEED) == "success"


def test_a_hand_that_stops_after_the_lift_is_a_carry_failure_short_of_the_target():
    """The expert until the object is 5 cm up, then the arm holds its measured pose (hand closed): the object is
    carried but never brought over the target, so the nearest carried point is short along the move."""
    from lerobot_saivla.envs.expert import ScriptedExpert

    env = _env()
    expert = ScriptedExpert(env)
    held = {}

    def act(env, observation, step):
        height = float(observation["environment_state"][2])  # the object centre's z
        held.setdefault("start_z", height)  # step 0: the object at rest
        if "pose" in held or height - held["start_z"] > 0.05:
            held.setdefault("pose", np.asarray(observation["agent_pos"], dtype=np.float32).copy())
            return held["pose"]
        return expert.act()

    def reset(env):
        expert.reset()
        held.clear()

    record = set_down.measure_episode(env, act, 0, 0.02, reset)
    env.close()

    displacement = float(np.linalg.norm(env.spec_task.displacement))
    assert not record["success"] and record["carry_start"] is not None and record["release_step"] is None
    assert record["closest_carried_error"] > TOLERANCE
    assert record["closest_along"] < -0.5 * displacement  # short of the target, along the commanded move
    assert set_down.attribute(record, TOLERANCE, HEIGHT, SPEED) == "carry"


def test_attribution_names_the_first_moment_that_missed():
    base = {"success": False, "carry_start": 100, "closest_carried_error": 0.004, "release_step": 200,
            "release_error": 0.006, "release_height": 0.002, "release_speed": 0.01}  # fmt: skip

    def cause(**changes):
        return set_down.attribute({**base, **changes}, TOLERANCE, HEIGHT, SPEED)

    assert cause() == "after"  # let go on the target, at the table, slowly: lost afterwards
    assert cause(success=True) == "success"
    assert cause(carry_start=None) == "no_carry"
    assert cause(closest_carried_error=0.03) == "carry"
    assert cause(release_step=None) == "release"  # carried over the target, never let go
    assert cause(release_error=0.02) == "release"
    assert cause(release_height=0.08) == "release"  # dropped from 8 cm
    assert cause(release_speed=0.2) == "release"

    records = [{**base, "cause": "after", "final_error": 0.02, "closest_along": -0.003, "closest_across": 0.002},
               {**base, "release_step": None, "release_error": None, "release_height": None, "release_speed": None,
                "cause": "release", "final_error": 0.04, "closest_along": 0.001, "closest_across": 0.004}]  # fmt: skip
    summary = set_down.summarize(records)
    assert summary["causes"] == {"success": 0, "no_carry": 0, "carry": 0, "release": 1, "after": 1}
    assert summary["release_step_count"] == 1 and summary["release_step"] == 200  # only the episode that let go
    assert summary["final_error"] == 0.03 and summary["final_error_count"] == 2
