"""The real bimanual robot preset (issue: deployment, item 4): LeRobot's `bi_so_follower` (two SO arms in degrees)
recorded with `bi_so_leader` (configs/robot/bi_so_record.json, a `lerobot-record --config_path`) and trained with
configs/policy/saivla_bi_so.json — checked as far as a machine without the arms allows: the configs parse, the robot's
features are the ones the bimanual-SO dataset of the units tests has, and the real `lerobot-train` with the preset
trains on such a dataset in degrees and decodes actions in degrees."""

import json
import os
import subprocess
import sys
from pathlib import Path

import draccus
import pytest
import torch

from benchmarks.robot_units import FAMILIES, make_family_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES

REPO = Path(__file__).resolve().parents[1]
RECORD = REPO / "configs" / "robot" / "bi_so_record.json"
PRESET = REPO / "configs" / "policy" / "saivla_bi_so.json"
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}


def test_the_record_config_parses_and_the_robot_has_the_bimanual_so_features():
    from lerobot.robots import make_robot_from_config
    from lerobot.scripts.lerobot_record import RecordConfig
    from lerobot.utils.feature_utils import hw_to_dataset_features
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    with draccus.config_type("json"):
        config = draccus.parse(RecordConfig, str(RECORD), args=[])
    assert (config.robot.type, config.teleop.type) == ("bi_so_follower", "bi_so_leader")
    arms = (config.robot.left_arm_config, config.robot.right_arm_config, config.teleop.left_arm_config,
            config.teleop.right_arm_config)  # fmt: skip
    assert all(arm.use_degrees for arm in arms)  # follower and leader in degrees: the preset's joint_units
    robot = make_robot_from_config(config.robot)  # built, not connected: no port is opened
    action = hw_to_dataset_features(robot.action_features, "action")["action"]
    observation = hw_to_dataset_features(robot.observation_features, "observation")
    family = FAMILIES["bi_so"]
    assert action["names"] == family["names"]  # 12 joints and grippers, `<arm>_<motor>.pos`
    assert observation["observation.state"]["names"] == family["names"]
    cameras = {key.removeprefix("observation.images.") for key in observation if key.startswith("observation.images.")}
    assert cameras == set(family["cameras"])  # top, left_wrist, right_wrist
    preset = json.loads(PRESET.read_text())["policy"]
    assert all(key.removeprefix("observation.images.") in cameras for key in preset["cerebrum_image_keys"])


@pytest.mark.integration
def test_lerobot_train_with_the_preset_trains_on_bimanual_so_degrees_and_acts_in_degrees(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    root = make_family_dataset(tmp_path / "bi_so", "bi_so", "degrees", num_episodes=2, episode_length=120).root
    tiny = {key: value for key, value in TINY_POLICY_OVERRIDES.items() if key != "device"}
    flags = [f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}" for k, v in tiny.items()]
    result = subprocess.run(
        [
            str(Path(sys.executable).parent / "lerobot-train"),
            f"--config_path={PRESET}",
            "--dataset.repo_id=local/bi_so",
            f"--dataset.root={root}",
            f"--output_dir={tmp_path / 'train'}",
            "--policy.device=cpu",
            "--steps=2",
            "--save_freq=2",
            "--batch_size=2",
            "--num_workers=0",
            *flags,
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env=ENV,
    )  # fmt: skip  (tiny sizes and the embedded Cerebrum / text encoder: the preset's own models are downloads)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-4000:]
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["joint_units"] == saved["tokenizer_calibration"]["joint_units"] == "degrees"
    assert saved["cerebrum_image_keys"] == ["observation.images.top"]
    assert saved["tokenizer_calibration"]["label_reproduction"] >= 0.9

    policy = SaiVLAPolicy.from_pretrained(checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    frame = LeRobotDataset("local/bi_so", root=root)[5]
    observation = {key: frame[key][None] for key in frame if key.startswith("observation.")}
    observation["task"] = [frame["task"]]
    action = postprocessor(policy.select_action(preprocessor(observation)))
    step = torch.tensor(saved["tokenizer_calibration"]["step"])
    assert action.shape == (1, 12) and torch.isfinite(action).all()
    assert ((action[0] - frame["observation.state"]).abs() <= step + 1e-4).all()  # one 1° step at most, in degrees
    assert step[:5].tolist() == pytest.approx([1.0] * 5)  # the arm joints' grid: 1 degree
