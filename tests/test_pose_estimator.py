"""lerobot_saivla/estimator.py and experiments/pose_estimator.py: the visual environment-state estimator, its
training on a recorded dataset's own video frames, and pose_probe's ``estimated`` lie that tells a policy its
reading."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_saivla.estimator import SpatialSoftArgmax, StateEstimator

os.environ.setdefault("MUJOCO_GL", "egl")


def test_the_soft_argmax_reads_each_channels_peak_position():
    maps = torch.zeros(1, 2, 8, 16)
    maps[0, 0, 2, 12] = 50.0  # row 2, column 12
    maps[0, 1, 7, 0] = 50.0  # the bottom-left corner
    points = SpatialSoftArgmax(8, 16)(maps).detach()  # (1, 2, 2): x, y in [-1, 1]
    np.testing.assert_allclose(points[0, 0], [-1 + 2 * 12 / 15, -1 + 2 * 2 / 7], atol=1e-3)
    np.testing.assert_allclose(points[0, 1], [-1.0, 1.0], atol=1e-3)


def test_the_estimator_learns_where_a_square_is_and_refuses_other_views():
    """A bright 4-pixel square at a random place on a 32² view: 300 steps take the position error (pixels) well
    below what predicting the mean gives."""
    torch.manual_seed(0)
    model = StateEstimator((32, 32), 2, channels=16, keypoints=8, hidden=32)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)

    def batch(n):
        positions = torch.randint(2, 28, (n, 2))
        images = torch.zeros(n, 3, 32, 32)
        for image, (row, column) in zip(images, positions, strict=True):
            image[:, row : row + 4, column : column + 4] = 1.0
        return images, (positions.float() - 15.0) / 8.0

    test_images, test_targets = batch(128)
    mean_error = (test_targets - test_targets.mean(0)).norm(dim=-1).mean() * 8.0
    for _ in range(300):
        images, targets = batch(32)
        loss = torch.nn.functional.mse_loss(model(images), targets)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        error = (model(test_images) - test_targets).norm(dim=-1).mean() * 8.0
    assert error < 0.25 * mean_error, (float(error), float(mean_error))

    with pytest.raises(ValueError, match=r"expects images \(B, 3, 32, 32\), got \(1, 3, 64, 64\)"):
        model(torch.zeros(1, 3, 64, 64))
    with pytest.raises(ValueError, match="multiples of 4"):
        StateEstimator((30, 32), 2)


def test_an_ensemble_averages_its_members_readings_in_physical_units():
    """Members with their own output normalizations: the ensemble's output, un-normalized with its `normalization()`,
    is the mean of the members' physical readings; its spec round-trips through `estimator_from_spec`; members of
    other widths and a bad ``members`` entry are refused."""
    from lerobot_saivla.estimator import check_estimator_spec, ensemble_of, estimator_from_spec, estimator_spec

    torch.manual_seed(0)
    members = [(StateEstimator((32, 32), 3, channels=8, keypoints=4, hidden=16).eval(), torch.randn(3),
                torch.rand(3) + 0.5) for _ in range(3)]  # fmt: skip
    ensemble = ensemble_of(members)
    image = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        expected = torch.stack([model(image) * std + mean for model, mean, std in members]).mean(dim=0)
        mean, std = ensemble.normalization()
        torch.testing.assert_close(ensemble(image) * std + mean, expected)
    spec = estimator_spec(ensemble, "observation.images.main", None)
    assert spec["members"] == 3 and spec["channels"] == 8 and spec["out_dim"] == 3
    rebuilt = estimator_from_spec(spec)
    rebuilt.load_state_dict(ensemble.state_dict())  # the same keys and shapes (member_mean / member_std included)
    torch.testing.assert_close(rebuilt.eval()(image), ensemble(image).detach())
    assert "members" not in estimator_spec(members[0][0], "observation.images.main", None)  # one stays one

    other = (StateEstimator((32, 32), 3, channels=16, keypoints=4, hidden=16), torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError, match="must share one architecture"):
        ensemble_of([members[0], other])
    with pytest.raises(ValueError, match=r"members must be an integer ≥ 2 .* got 1"):
        check_estimator_spec({**spec, "members": 1})
    with pytest.raises(ValueError, match=r"optionally \['members'\]"):
        check_estimator_spec({**spec, "member": 2})


@pytest.mark.integration
def test_the_experiment_trains_on_the_video_frames_and_the_probe_tells_its_estimate(tmp_path):
    """experiments.pose_estimator on a recorded dataset: the frames it decodes from the videos are the ones
    LeRobotDataset returns, it reports held-out errors and saves an estimator that pose_probe's ``estimated`` lie
    loads; the lie shows the policy the estimator's reading of each step's view, not the sim's state."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from experiments import pose_estimator, pose_probe
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    root = tmp_path / "data"
    generate_dataset(GeneratorConfig(root=root, repo_id="local/estimator_tiny", image_size=(32, 32), workers=1,
                                     tasks={"put_in_pot": [0], "move_by_distance": [0]}, episodes_per_task=1,
                                     environment_state=True, action_mode="end_effector"))  # fmt: skip
    views = pose_estimator.decode_views(root)
    dataset = LeRobotDataset("local/estimator_tiny", root=root)
    assert len(views) == len(dataset) and views.dtype == np.uint8
    for index in (0, len(dataset) // 2, len(dataset) - 1):
        frame = (dataset[index]["observation.images.main"].permute(1, 2, 0).numpy() * 255).round()
        np.testing.assert_array_equal(views[index], frame.astype(np.uint8))  # the same frame, in index order

    reach = pose_estimator.reach_frames(root, episodes=2, seed=0, targets=2, steps_per_target=6, every=3)
    assert reach["views"].shape == (8, 32, 32, 3) and reach["state"].shape == (8, 10)
    assert (reach["episode"] < 0).all()  # never mistaken for a dataset episode (the held-out split)
    moved = [np.abs(np.diff(reach["views"][i : i + 4].astype(int), axis=0)).sum() for i in (0, 4)]
    assert all(m > 0 for m in moved)  # the arms move between the frames of an episode

    report = pose_estimator.main(["--dataset-root", str(root), "--steps", "4", "--batch-size", "8",
                                  "--eval-every", "2", "--save-dir", str(tmp_path / "estimator"), "--reach-episodes",
                                  "1", "--output-dir", str(tmp_path), "--name", "tiny"])  # fmt: skip
    assert report["held_out_episodes"] == [0] and [p["step"] for p in report["curve"]] == [2, 4]
    assert report["reach_episodes"] == 1 and "random-reaching episodes" in (tmp_path / "tiny.md").read_text()
    assert {row["suite"] for row in report["rows"]} <= {"put_in_pot", "move_by_distance"} and report["rows"]
    assert all(np.isfinite(row["object_xy_cm_median"]) for row in report["rows"])
    assert json.loads((tmp_path / "tiny.json").read_text())["steps"] == 4
    assert "| step | samples | CPU-min |" in (tmp_path / "tiny.md").read_text()

    estimate = pose_probe.PoseEstimate(tmp_path / "estimator" / "estimator.safetensors")
    env = SaiVLABimanualEnv("put_in_pot", 0, 32, 32, environment_state=True, action_mode="end_effector")
    expert = ScriptedExpert(env)
    shown = []

    def act(env, observation, step):
        shown.append((observation["environment_state"].copy(), estimate(observation["pixels"]["main"])))
        return expert.act()

    record = pose_probe.measure_episode(env, act, 0, "estimated", 0.005, lambda env: expert.reset(), estimate)
    env.close()
    assert record["lie"] == "estimated" and shown
    for told, estimated in shown:
        np.testing.assert_allclose(told, estimated, atol=1e-5)  # what the policy was told is the estimate
        assert np.linalg.norm(told[3:7]) == pytest.approx(1.0, abs=1e-5)  # a unit quaternion
    with pytest.raises(ValueError, match="needs the main view and an estimator"):
        pose_probe.tell(shown[0][0], "estimated")


@pytest.mark.integration
def test_the_trace_follows_an_episode_told_the_estimate_and_one_told_the_truth(tmp_path):
    """experiments.estimator_trace with the committed R1 checkpoint and estimator: rows every N steps with finite
    distances; both episodes start from the same scene, so their first rows agree; bad episode specs are refused."""
    import argparse

    from experiments import estimator_trace

    report = estimator_trace.main(["--policy-path", "pretrained/ladder-r1-pose-ee-anneal/pretrained_model",
                                   "--estimator", "pretrained/pose-estimator-ee-64v/estimator.safetensors",
                                   "--episodes", "put_in_pot:0:0:estimated", "put_in_pot:0:0:truth", "--every", "5",
                                   "--max-steps", "12", "--output-dir", str(tmp_path), "--name", "trace"])  # fmt: skip
    estimated, truth = report["episodes"]
    assert [row["step"] for row in estimated["rows"]] == [0, 5, 10] and truth["told"] == "truth"
    assert estimated["rows"][0] == truth["rows"][0]  # the same seed: the same first frame and estimate
    assert all(np.isfinite(list(row.values())).all() for row in estimated["rows"] + truth["rows"])
    assert "## put_in_pot/0 seed 0, told the estimated" in (tmp_path / "trace.md").read_text()
    with pytest.raises(argparse.ArgumentTypeError, match=r"SUITE:TASK:SEED:truth\|estimated, got"):
        estimator_trace.parse_episode("put_in_pot:0:told")


@pytest.mark.integration
def test_closed_loop_frames_are_labelled_by_the_sim_where_the_estimate_leads_the_policy():
    """pose_estimator.policy_frames with the committed R1 checkpoint told the committed estimator's reading: a frame
    every 3 steps, the label the sim's true environment state (not the estimate), ids apart from the dataset's and
    the reach frames'; bad task specs are refused."""
    from experiments import pose_estimator
    from experiments.pose_probe import PoseEstimate

    estimator = "pretrained/pose-estimator-ee-64v-reach/estimator.safetensors"
    frames = pose_estimator.policy_frames([("put_in_pot", 1)], (64, 64), 1, 0,
                                          "pretrained/ladder-r1-pose-ee-anneal/pretrained_model", estimator,
                                          max_steps=9)  # fmt: skip
    assert frames["views"].shape == (3, 64, 64, 3) and frames["state"].shape == (3, 10)
    assert (frames["episode"] <= -1_000_000).all() and frames["successes"] == 0
    assert np.allclose(np.linalg.norm(frames["state"][:, 3:7], axis=1), 1.0, atol=1e-4)  # the sim's unit quaternion
    estimate = PoseEstimate(estimator)
    told = np.stack([estimate(view) for view in frames["views"]])
    assert not np.allclose(told, frames["state"], atol=1e-3)  # the label is the truth, not what the policy was told
    assert pose_estimator.policy_tasks(["put_in_pot:0,2", "move_by_distance:1"]) == [
        ("put_in_pot", 0), ("put_in_pot", 2), ("move_by_distance", 1)]  # fmt: skip
    with pytest.raises(SystemExit, match="--policy-tasks: Unknown suite 'put_in_pod'"):
        pose_estimator.policy_tasks(["put_in_pod:1"])


def test_the_partial_estimate_lies_replace_only_their_part_of_the_state():
    """pose_probe's ``estimated_object`` / ``estimated_goal``: the committed estimator's reading of a real sim view in
    place of the object's pose (position + quaternion) / the goal, the rest of the state the truth."""
    from experiments import pose_probe
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv

    env = SaiVLABimanualEnv("move_by_distance", 2, 64, 64, environment_state=True, action_mode="end_effector")
    observation, _ = env.reset(seed=4)
    env.close()
    estimate = pose_probe.PoseEstimate(Path("pretrained/pose-estimator-ee-64v-reach-long/estimator.safetensors"))
    truth, image = observation["environment_state"], observation["pixels"]["main"]
    read = pose_probe.tell(truth, "estimated", 4, image, estimate)
    assert np.abs(read - truth).max() > 1e-4  # an estimate, not the truth
    object_only = pose_probe.tell(truth, "estimated_object", 4, image, estimate)
    goal_only = pose_probe.tell(truth, "estimated_goal", 4, image, estimate)
    np.testing.assert_array_equal(object_only[:7], read[:7])
    np.testing.assert_array_equal(object_only[7:], truth[7:])
    np.testing.assert_array_equal(goal_only[:7], truth[:7])
    np.testing.assert_array_equal(goal_only[7:], read[7:])
    with pytest.raises(ValueError, match="'estimated_goal' lie needs the main view"):
        pose_probe.tell(truth, "estimated_goal")


def test_the_held_goal_lie_shows_the_first_views_goal_for_the_whole_episode():
    """pose_probe's ``held_goal`` (what `estimator_goal_hold_chunks=1` tells the policy): every step is shown the
    goal the estimator read on the episode's first view, and the true object pose."""
    from experiments import pose_probe
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert

    estimate = pose_probe.PoseEstimate(Path("pretrained/pose-estimator-ee-64v-reach-long/estimator.safetensors"))
    env = SaiVLABimanualEnv("move_by_distance", 2, 64, 64, environment_state=True, action_mode="end_effector")
    expert = ScriptedExpert(env)
    shown, first = [], {}

    def act(env, observation, step):
        first.setdefault("goal", estimate(observation["pixels"]["main"])[7:10])
        shown.append((step, observation["environment_state"].copy(), env._environment_state()))
        return expert.act()

    record = pose_probe.measure_episode(env, act, 1, "held_goal", 0.005, lambda env: expert.reset(), estimate)
    env.close()
    assert record["lie"] == "held_goal" and len(shown) > 100 and record["success"]  # the expert moves the object
    for _, told, truth in shown:
        np.testing.assert_array_equal(told[7:10], first["goal"])
        np.testing.assert_allclose(told[:7], truth[:7], atol=1e-6)
    assert np.abs(shown[-1][1][:2] - shown[0][1][:2]).max() > 0.05  # the object pose shown moved with the object
    with pytest.raises(ValueError, match="play it with measure_episode"):
        pose_probe.tell(shown[0][2], "held_goal", 1, np.zeros((64, 64, 3), np.uint8), estimate)


def test_the_tracked_lies_carry_the_object_with_the_expert_hand_and_say_how_far_off_it_was():
    """pose_probe's ``tracked_held_goal`` / ``tracked_object`` (what `estimator_track_object_in_hand` tells the policy):
    the view read once a chunk, the object carried with the hand once the expert has lifted it, within a centimetre
    of the truth over the carry; the goal the first view's (held) or the truth."""
    from experiments import pose_probe
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert

    estimate = pose_probe.PoseEstimate(Path("pretrained/pose-estimator-ee-64v-reach-long/estimator.safetensors"))
    env = SaiVLABimanualEnv("move_by_distance", 2, 64, 64, environment_state=True, action_mode="end_effector")
    expert = ScriptedExpert(env)
    records = {}
    for lie in ("tracked_held_goal", "tracked_object"):
        shown = []

        def act(env, observation, step, shown=shown):
            shown.append((observation["environment_state"].copy(), env._environment_state()))
            return expert.act()

        records[lie] = pose_probe.measure_episode(env, act, 4, lie, 0.005, lambda env: expert.reset(), estimate)
        told, truth = np.stack([s[0] for s in shown]), np.stack([s[1] for s in shown])
        if lie == "tracked_object":
            np.testing.assert_allclose(told[:, 7:10], truth[:, 7:10], atol=1e-6)
        else:
            np.testing.assert_array_equal(told[:, 7:10], told[:1, 7:10].repeat(len(told), 0))  # one goal, held
        lifted = truth[:, 2] > truth[0, 2] + 0.05
        assert lifted.sum() > 20 and np.linalg.norm(told[lifted, :2] - truth[lifted, :2], axis=1).max() < 0.01
    env.close()
    for record in records.values():
        assert record["success"] and record["tracked_steps"] > 40 and record["tracked_error"] < 0.01
