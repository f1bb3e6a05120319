"""experiments/pose_probe.py: the lies told to a policy, the grasp point of a real sim episode, the yaw regression."""

import math
import os

import numpy as np
import pytest

from experiments import pose_probe

os.environ.setdefault("MUJOCO_GL", "egl")


def _state(yaw: float) -> np.ndarray:
    """(10,) environment state: an object at (0.03, 0.10, 0.02) with ``yaw``, its goal 10 cm further along y."""
    quaternion = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    return np.array([0.03, 0.10, 0.02, *quaternion, 0.03, 0.20, 0.02], dtype=np.float32)


def test_each_lie_changes_only_what_it_names():
    state = _state(math.radians(-27))
    original = state.copy()

    np.testing.assert_array_equal(pose_probe.tell(state, "truth"), state)
    shifted = pose_probe.tell(state, "x+4cm")
    np.testing.assert_allclose(shifted - state, [0.04, 0, 0, 0, 0, 0, 0, 0.04, 0, 0], atol=1e-7)  # object and goal
    shifted = pose_probe.tell(state, "y+4cm")
    np.testing.assert_allclose(shifted - state, [0, 0.04, 0, 0, 0, 0, 0, 0, 0.04, 0], atol=1e-7)
    goal_only = pose_probe.tell(state, "goal_y+4cm") - state
    np.testing.assert_allclose(goal_only, [0, 0, 0, 0, 0, 0, 0, 0, 0.04, 0], atol=1e-7)  # the object stays
    mirrored = pose_probe.tell(state, "yaw_mirrored")
    assert pose_probe.yaw_of(mirrored[3:7]) == pytest.approx(math.radians(27), abs=1e-6)
    np.testing.assert_array_equal(mirrored[[0, 1, 2, 7, 8, 9]], state[[0, 1, 2, 7, 8, 9]])
    assert pose_probe.yaw_of(pose_probe.tell(state, "yaw_zero")[3:7]) == 0.0
    np.testing.assert_array_equal(state, original)  # the observation itself is never changed
    with pytest.raises(ValueError, match=r"Unknown lie 'x\+1m'.*truth"):
        pose_probe.tell(state, "x+1m")


def test_the_estimator_error_lies_move_object_and_goal_horizontally_by_their_size_per_episode():
    state = _state(math.radians(10))
    for lie, size in (("error1cm", 0.01), ("error2cm", 0.02)):
        told = pose_probe.tell(state, lie, seed=3) - state
        assert np.linalg.norm(told[0:2]) == pytest.approx(size, abs=1e-6)  # the object, horizontally
        assert np.linalg.norm(told[7:9]) == pytest.approx(size, abs=1e-6)  # the goal, in its own direction
        np.testing.assert_array_equal(told[[2, 3, 4, 5, 6, 9]], 0.0)  # heights and the orientation stay true
        assert not np.allclose(told[0:2], told[7:9])
        np.testing.assert_array_equal(pose_probe.tell(state, lie, seed=3), told + state)  # fixed for the episode
    directions = {tuple(np.round(pose_probe.tell(state, "error1cm", seed=s)[0:2] - state[0:2], 6)) for s in range(5)}
    assert len(directions) == 5  # each episode its own direction


def test_a_controller_blind_to_the_lie_grasps_the_true_object_four_cm_from_the_told_one():
    """The scripted expert reads the sim, not the observation: told the object is 4 cm further along x, it still
    grasps the real object, so the grasp point is ~0 cm from the true object and ~4 cm from the told one."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert

    env = SaiVLABimanualEnv("move_by_distance", 0, 16, 16, environment_state=True, action_mode="end_effector")
    expert = ScriptedExpert(env)
    shown = []

    def act(env, observation, step):
        shown.append(observation["environment_state"].copy())
        return expert.act()

    records = {lie: pose_probe.measure_episode(env, act, 0, lie, 0.005, lambda env: expert.reset())
               for lie in ("truth", "x+4cm")}  # fmt: skip
    env.close()

    truth, lie = records["truth"], records["x+4cm"]
    assert truth["grasp_step"] is not None and truth["lifted"] and truth["success"]
    goal = np.add(truth["true"], env.spec_task.displacement)  # the expert set the object down on its target
    assert np.linalg.norm(np.subtract(truth["final"], goal)) < 0.01
    assert np.linalg.norm(np.subtract(truth["grasp"], truth["true"])) < 0.01
    np.testing.assert_allclose(truth["told"], truth["true"])
    assert np.linalg.norm(np.subtract(lie["grasp"], lie["true"])) < 0.01
    assert np.linalg.norm(np.subtract(lie["grasp"], lie["told"])) == pytest.approx(0.04, abs=0.01)
    assert lie["grasp"] == pytest.approx(truth["grasp"], abs=1e-6)  # the same seed, the same (blind) expert
    assert shown[-1][0] == pytest.approx(lie["true"][0] + 0.04, abs=0.02)  # the act function saw the lie
    assert truth["yaw"] == pytest.approx(lie["yaw"]) and abs(truth["yaw"]) <= math.radians(45)

    summary = pose_probe.summarize([lie], {0: truth})
    assert summary["grasps"] == 1 and summary["shift_x"] == pytest.approx(0.0, abs=1e-6)
    assert summary["to_told"] == pytest.approx(0.04, abs=0.01) and summary["success"] == 1.0


def test_the_yaw_regression_finds_an_error_that_follows_the_yaw():
    yaws = np.radians([-30, -15, 0, 10, 25])
    records = [{"yaw": float(yaw), "grasp": [0.05 + 0.1 * yaw, 0.10], "true": [0.05, 0.10]} for yaw in yaws]
    fit = pose_probe.yaw_slope(records)
    assert fit["slope_x"] == pytest.approx(0.1) and fit["r_x"] == pytest.approx(1.0)
    assert fit["slope_y"] == pytest.approx(0.0, abs=1e-12) and fit["r_y"] is None  # no spread: no correlation
    assert pose_probe.yaw_slope(records[:2]) == {"slope_x": None, "slope_y": None, "r_x": None, "r_y": None}
    records.append({"yaw": 0.3, "grasp": None, "true": [0.05, 0.10]})  # an episode without a grasp is left out
    assert pose_probe.yaw_slope(records)["slope_x"] == pytest.approx(0.1)


def test_rows_group_the_episodes_and_the_report_rebuilds_from_its_json(tmp_path, monkeypatch):
    """Shifts are taken against the same seed's truth episode; a yaw-dependent shift has a signed median near 0 and a
    length that is not; ``--from-results`` rebuilds the same rows from the saved episodes without playing."""
    import json
    import sys

    def episode(lie, seed, grasp, yaw):
        return {"suite": "move_by_distance", "task_id": 0, "lie": lie, "seed": seed, "yaw": yaw, "grasp_step": 100,
                "grasp": grasp, "told": [0.0, 0.0], "true": [0.0, 0.0], "lifted": True, "success": False}  # fmt: skip

    episodes = [episode("truth", 0, [0.01, 0.0], -0.4), episode("truth", 1, [-0.01, 0.0], 0.4)]
    episodes += [episode("truth", 2, [0.0, 0.0], 0.0), episode("yaw_mirrored", 2, [0.0, 0.0], 0.0)]
    episodes += [episode("yaw_mirrored", 0, [-0.01, 0.0], 0.4), episode("yaw_mirrored", 1, [0.01, 0.0], -0.4)]
    rows = pose_probe.summary_rows(episodes)
    assert [row["lie"] for row in rows] == ["truth", "yaw_mirrored"]
    truth, mirrored = rows
    assert truth["slope_x"] == pytest.approx(-0.025) and truth["r_x"] == pytest.approx(-1.0)
    assert mirrored["shift_x"] == pytest.approx(0.0) and mirrored["shift_size"] == pytest.approx(0.02)

    results = tmp_path / "earlier.json"
    results.write_text(json.dumps({"command": "python -m experiments.pose_probe ...", "policy_path": "ckpt",
                                   "action_mode": "end_effector", "episodes_per_lie": 3, "close_mm": 5.0,
                                   "rows": rows, "episodes": episodes}))  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["pose_probe", "--from-results", str(results), "--output-dir", str(tmp_path),
                                      "--name", "rebuilt"])  # fmt: skip
    pose_probe.main()
    rebuilt = json.loads((tmp_path / "rebuilt.json").read_text())
    assert rebuilt["rows"] == json.loads(json.dumps(rows)) and rebuilt["policy_path"] == "ckpt"
    table = (tmp_path / "rebuilt.md").read_text()
    assert "rebuilt from `earlier.json`" in table and "| move_by_distance/0 | yaw_mirrored | 3/3 |" in table
    lines = table.splitlines()
    header = next(line for line in lines if line.startswith("| task | lie"))
    rule = lines[lines.index(header) + 1]
    for line in (line for line in lines if line.startswith("| move_by_distance/0 | ") and line.count("|") > 6):
        assert line.count("|") == header.count("|") == rule.count("|")  # every row fills every column
