"""`saivla` deployed as LeRobot users deploy a policy (issue: deployment, item 1): LeRobot's own `lerobot-rollout`
drives the `saivla_sim` robot with a `saivla` checkpoint, and the actions it recorded are the policy's own, step for
step (replayed through the same LeRobot inference path)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import save_checkpoint, tiny_config_for

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
TASK = "put the red cube into the pot"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    base = tmp_path_factory.mktemp("rollout")
    dataset = make_sim_dataset(base / "dataset", suite="put_in_pot", task_id=0, num_episodes=1, episode_length=20,
                               image_size=(32, 32))  # fmt: skip
    return save_checkpoint(tiny_config_for(dataset.meta), dataset.meta, base / "checkpoint", seed=3)


def _rollout(checkpoint: Path, *flags: str) -> subprocess.CompletedProcess:
    command = [str(BIN / "lerobot-rollout"), f"--policy.path={checkpoint}", "--robot.type=saivla_sim",
               "--robot.image_height=32", "--robot.image_width=32", "--fps=10", "--play_sounds=false",
               "--device=cpu", *flags]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return result


def test_lerobot_rollout_runs_saivla_on_the_sim_robot_for_its_duration(checkpoint):
    result = _rollout(checkpoint, "--strategy.type=base", f"--task={TASK}", "--duration=2")
    log = result.stdout + result.stderr
    assert "Policy loaded: type=saivla" in log and "Duration limit reached" in log and "Rollout finished" in log


def test_the_actions_lerobot_rollout_records_are_the_policys_own(checkpoint, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference

    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    root = tmp_path / "recorded"
    _rollout(checkpoint, "--strategy.type=episodic", "--dataset.repo_id=local/rollout_saivla", f"--dataset.root={root}",
             f"--robot.dataset_root={root}", f"--dataset.single_task={TASK}", "--dataset.num_episodes=1",
             "--dataset.episode_time_s=4", "--dataset.reset_time_s=0", "--dataset.fps=10", "--dataset.video=false",
             "--dataset.push_to_hub=false")  # fmt: skip
    recorded = LeRobotDataset("local/rollout_saivla", root=root)
    # 4 s at 10 fps: 40 frames when the policy keeps up; under a loaded CPU the first decode (model warm-up) can take
    # seconds of it, so only a few frames are required
    assert recorded.meta.total_episodes == 1 and len(recorded) >= 3
    assert (root / "meta" / "saivla.json").is_file()  # the sim's calibration, as lerobot-record writes it

    policy = SaiVLAPolicy.from_pretrained(checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    policy.reset()
    replayed, actions = [], []
    for index in range(len(recorded)):
        frame = recorded[index]
        observation = {"observation.state": frame["observation.state"].numpy(),
                       "observation.images.main": (frame["observation.images.main"] * 255).round().to(torch.uint8)
                       .permute(1, 2, 0).numpy()}  # fmt: skip
        with torch.inference_mode():
            batch = preprocessor(
                prepare_observation_for_inference(observation, torch.device("cpu"), TASK, "saivla_sim")
            )
            replayed.append(postprocessor(policy.select_action(batch)).squeeze(0).numpy())
        actions.append(frame["action"].numpy())
    replayed, actions = np.stack(replayed), np.stack(actions)
    np.testing.assert_allclose(actions, replayed, atol=1e-4)  # the recorded actions are the policy's, step by step
    assert np.abs(np.diff(actions, axis=0)).max() > 0  # and it moved the robot
