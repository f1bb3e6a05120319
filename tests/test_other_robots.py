"""`saivla` on datasets shaped like other robots' (LeRobot's SO-101, bimanual SO, ALOHA; their units, names and
cameras, no `meta/saivla.json`): the ternary grid is chosen in the data's own units and reproduces the demonstrated
motion; the real `lerobot-train` trains on each, and the checkpoint loads and acts (issue: other robots' datasets,
item 1)."""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from benchmarks.robot_units import FAMILIES, make_family_dataset
from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.calibration import calibrate_tokenizer
from lerobot_saivla.tokenizer import TernaryCalibration
from tests.tiny_models import TINY_POLICY_OVERRIDES, tiny_config_for

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
CASES = [("so101", "degrees"), ("so101", "range_100"), ("bi_so", "degrees"), ("bi_so", "range_100"),
         ("aloha", "radians")]  # fmt: skip


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("robots")
    return {
        case: make_family_dataset(base / "_".join(case), *case, num_episodes=2, episode_length=200).root
        for case in [*CASES, ("so101", "radians")]
    }


def _config(root: Path, **overrides) -> SaiVLAConfig:
    """A tiny saivla config with the dataset's features (as `make_policy` sets them), uncalibrated."""
    return tiny_config_for(LeRobotDataset(f"local/{root.name}", root=root).meta, **overrides)


@pytest.mark.parametrize("case", CASES, ids=["-".join(case) for case in CASES])
def test_the_grid_follows_the_datas_units_and_reproduces_the_motion(datasets, case, caplog):
    family, units = case
    with caplog.at_level(logging.INFO, logger="lerobot_saivla.calibration"):
        calibration = calibrate_tokenizer(_config(datasets[case]), datasets[case])
    expected = "radians" if units == "radians" else "degrees"  # −100..100 gets the step of degrees: 1 unit
    assert calibration.joint_units == expected
    joint_steps = [s for s, kind in zip(calibration.step, calibration.dim_kinds, strict=True) if kind == "joint"]
    assert joint_steps == pytest.approx([0.0174533 if units == "radians" else 1.0] * len(joint_steps), rel=1e-4)
    assert calibration.dim_kinds.count("gripper") == (2 if family != "so101" else 1)
    assert calibration.label_reproduction >= 0.9
    # Measured over 20-step windows whatever the policy's K (the tiny K = 4 here): a unit check, not a K check.
    paper_k = calibrate_tokenizer(_config(datasets[case], chunk_size=20, n_action_steps=20), datasets[case])
    assert paper_k.label_reproduction == pytest.approx(calibration.label_reproduction)
    assert f"joints in {expected}" in caplog.text and "the labels reproduce" in caplog.text
    assert "reproduce only" not in caplog.text  # no warning


def test_degrees_read_as_radians_are_reported_and_refused_when_strict(datasets, caplog):
    root = datasets[("so101", "degrees")]
    with caplog.at_level(logging.WARNING, logger="lerobot_saivla.calibration"):
        wrong = calibrate_tokenizer(_config(root, joint_units="radians"), root)  # the behaviour before the fix
    assert wrong.label_reproduction < 0.1
    assert "reproduce only" in caplog.text and "--policy.joint_units" in caplog.text
    with pytest.raises(ValueError, match=r"reproduce only .* --policy.joint_units"):
        calibrate_tokenizer(_config(root, joint_units="radians", strict_label_reproduction=True), root)
    # An explicit unit wins over the inference; radians data are inferred as radians.
    assert calibrate_tokenizer(_config(root, joint_units="degrees"), root).joint_units == "degrees"
    radians = datasets[("so101", "radians")]
    assert calibrate_tokenizer(_config(radians), radians).joint_units == "radians"


def test_calibrations_saved_before_the_units_field_load_as_radians():
    saved = {"step": [0.0175], "deadband": [0.009], "class_weights": [[1.0, 1.0, 1.0]], "speed_limit": [0.02],
             "dim_kinds": ["joint"]}  # fmt: skip
    calibration = TernaryCalibration.from_dict(saved)
    assert calibration.joint_units == "radians" and calibration.label_reproduction is None
    assert TernaryCalibration.from_dict(calibration.to_dict()) == calibration
    with pytest.raises(ValueError, match="joint_units"):
        TernaryCalibration.from_dict({**saved, "joint_units": "grads"})


@pytest.mark.integration
@pytest.mark.parametrize("case", CASES, ids=["-".join(case) for case in CASES])
def test_lerobot_train_trains_on_each_and_the_checkpoint_acts(datasets, case, tmp_path):
    root = datasets[case]
    flags = [f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}"
             for k, v in TINY_POLICY_OVERRIDES.items()]  # fmt: skip
    result = subprocess.run(
        [str(BIN / "lerobot-train"), "--policy.type=saivla", "--policy.push_to_hub=false",
         f"--dataset.repo_id=local/{root.name}", f"--dataset.root={root}", f"--output_dir={tmp_path / 'train'}",
         "--wandb.enable=false", "--steps=2", "--save_freq=2", "--batch_size=2", "--num_workers=0", *flags],
        capture_output=True, text=True, timeout=900, env=ENV,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-4000:]
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["tokenizer_calibration"]["label_reproduction"] >= 0.9
    assert saved["tokenizer_calibration"]["joint_units"] == ("radians" if case[1] == "radians" else "degrees")
    assert saved["roi_calibration"] is None and saved["prompt_fields"] is None  # no meta/saivla.json: defaults

    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    policy = SaiVLAPolicy.from_pretrained(checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    dataset = LeRobotDataset(f"local/{root.name}", root=root)
    frame = dataset[5]
    cameras = [f"observation.images.{camera}" for camera in FAMILIES[case[0]]["cameras"]]
    observation = {key: frame[key][None] for key in ["observation.state", *cameras]}
    observation["task"] = [frame["task"]]
    action = postprocessor(policy.select_action(preprocessor(observation)))
    width = len(FAMILIES[case[0]]["names"])
    assert action.shape == (1, width) and torch.isfinite(action).all()
    # The first target is at most one step per dimension from the measured state, in the data's own units.
    step = torch.tensor(saved["tokenizer_calibration"]["step"])
    assert ((action[0] - frame["observation.state"]).abs() <= step + 1e-4).all()
