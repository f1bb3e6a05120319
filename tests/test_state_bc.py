"""experiments/state_bc.py: behaviour cloning from the robot state + the privileged object pose, closed loop."""

import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    root = tmp_path_factory.mktemp("state_bc") / "dataset"
    config = GeneratorConfig(root=root, tasks={"move_by_distance": [1]}, episodes_per_task=1, image_size=(16, 16),
                             video=False, workers=1, environment_state=True)  # fmt: skip
    return root, generate_dataset(config)["episodes"][0]


def test_the_chunk_targets_are_the_next_actions_as_offsets_from_the_state(dataset):
    from experiments.state_bc import load_frames

    root, episode = dataset
    frames = load_frames(root, chunk=5)
    length = episode["length"]
    assert frames["tasks"] == [("move_by_distance", 1)] and frames["state"].shape == (length, 16)
    assert frames["env_state"].shape == (length, 10) and frames["target"].shape == (length, 5, 16)
    from lerobot_saivla.utils.dataset import load_episode_columns

    columns = load_episode_columns(root, ["observation.state", "action"])
    state, action = columns["observation.state"][0].numpy(), columns["action"][0].numpy()
    np.testing.assert_allclose(frames["target"][3, 2], action[5] - state[3], atol=1e-6)
    np.testing.assert_allclose(frames["target"][-1, 4], action[-1] - state[-1], atol=1e-6)  # the end repeats


def test_an_mlp_fit_to_one_demonstration_replays_it_closed_loop(dataset):
    """Trained on one episode, the MLP re-plans from the sim's state and the object's pose every 10 steps and
    brings the hand from ~50 cm to the cube of that episode's scene: targets, anchoring and chunk execution are
    consistent end to end (whether the grasp then holds is what the benchmark measures)."""
    from experiments.state_bc import StateMLP, load_frames, run_closed_loop, train
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv

    root, episode = dataset
    torch.manual_seed(0)
    frames = load_frames(root, chunk=20)
    model = StateMLP(frames, chunk=20, hidden=256, layers=2)
    _, losses = train(model, frames, 1500, 64, 1e-3, torch.Generator().manual_seed(0))
    assert np.mean(losses[-50:]) < 0.2 * np.mean(losses[:50])
    model.eval()
    env = SaiVLABimanualEnv("move_by_distance", 1, 16, 16, environment_state=True)
    result = run_closed_loop(model, env, 0, episode["seed"], n_action_steps=10, max_steps=env.spec_task.max_steps)
    assert result["closest_approach"] < 0.03, result


def test_the_benchmark_reports_a_curve_next_to_the_blind_peer(dataset, tmp_path):
    import json

    from experiments import state_bc

    root, _ = dataset
    report = state_bc.main(["--dataset-root", str(root), "--tasks", "move_by_distance:1", "--eval-at-steps", "20",
                            "80", "--episodes", "2", "--episode-length", "30", "--hidden", "64", "--batch-size",
                            "32", "--output-dir", str(tmp_path), "--name", "tiny"])  # fmt: skip
    assert [p["step"] for p in report["curve"]] == [20, 80] and report["curve"][1]["loss"] < report["curve"][0]["loss"]
    controllers = [(r["controller"], r.get("step")) for r in report["rows"]]
    assert controllers == [("mean_trajectory", None), ("state_mlp", 20), ("state_mlp", 80)]
    assert all(r["episodes"] == 2 and r["closest_approach"] > 0 for r in report["rows"])
    summary = report["summary"][0]
    assert summary["approach_ratio_to_blind"] == pytest.approx(
        summary["closest_approach"] / summary["blind_closest_approach"]
    )
    assert json.loads((tmp_path / "tiny.json").read_text())["summary"] == report["summary"]
    assert "ratio to blind" in (tmp_path / "tiny.md").read_text()
    with pytest.raises(SystemExit):
        state_bc.main(["--dataset-root", str(root), "--eval-at-steps", "80", "20"])  # not increasing


@pytest.fixture(scope="module")
def end_effector_dataset(tmp_path_factory):
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    root = tmp_path_factory.mktemp("state_bc_ee") / "dataset"
    config = GeneratorConfig(root=root, tasks={"move_by_distance": [1]}, episodes_per_task=1, image_size=(16, 16),
                             video=False, workers=1, environment_state=True, action_mode="end_effector")  # fmt: skip
    return root, generate_dataset(config)["episodes"][0]


def test_in_the_end_effector_mode_the_mlp_plans_poses_and_the_report_says_so(end_effector_dataset, tmp_path):
    """R0 in the end-effector action mode: 14-D poses as offsets from the measured end-effector state, executed by
    an env in that mode; fit to one demonstration, the replay brings the hand to that episode's cube."""
    from experiments import state_bc
    from experiments.state_bc import StateMLP, load_frames, run_closed_loop, train
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv

    root, episode = end_effector_dataset
    frames = load_frames(root, chunk=20)
    assert frames["state"].shape == (episode["length"], 14) and frames["target"].shape == (episode["length"], 20, 14)
    torch.manual_seed(0)
    model = StateMLP(frames, chunk=20, hidden=256, layers=2)
    train(model, frames, 1500, 64, 1e-3, torch.Generator().manual_seed(0))
    model.eval()
    env = SaiVLABimanualEnv("move_by_distance", 1, 16, 16, environment_state=True, action_mode="end_effector")
    result = run_closed_loop(model, env, 0, episode["seed"], n_action_steps=10, max_steps=env.spec_task.max_steps)
    assert result["closest_approach"] < 0.03, result
    report = state_bc.main(["--dataset-root", str(root), "--tasks", "move_by_distance:1", "--eval-at-steps", "20",
                            "--episodes", "1", "--episode-length", "20", "--hidden", "32", "--batch-size", "16",
                            "--output-dir", str(tmp_path), "--name", "tiny_ee"])  # fmt: skip
    assert report["action_mode"] == "end_effector"
    assert "state (14)" in (tmp_path / "tiny_ee.md").read_text()
