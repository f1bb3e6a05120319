"""`calibration.calibrate_config`: the one step that computes what the policy learns from its dataset."""

from __future__ import annotations

import copy
import json
import os

import pytest
import torch
from lerobot.configs.types import NormalizationMode
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.processor import NormalizerProcessorStep
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.calibration import calibrate_config, state_denormalization
from lerobot_saivla.modeling_saivla import SaiVLAPolicy
from lerobot_saivla.utils.dataset import SAIVLA_META_FILE
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import EMBEDDED_HIDDEN_SIZE, TINY_POLICY_OVERRIDES

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("calibration") / "dataset"
    make_sim_dataset(root, num_episodes=1, episode_length=24, image_size=(32, 32))
    return LeRobotDataset("local/saivla_sim_tiny", root=root)


def _config(dataset, **overrides) -> SaiVLAConfig:
    """A config with the dataset's features, as LeRobot's `make_policy` sets them before building the policy."""
    config = SaiVLAConfig(**{**TINY_POLICY_OVERRIDES, **overrides})
    features = dataset_to_policy_features(dataset.meta.features)
    config.output_features = {k: f for k, f in features.items() if k == "action"}
    config.input_features = {k: f for k, f in features.items() if k != "action"}
    return config


def test_calibrate_config_fills_every_dataset_dependent_field(dataset):
    config = calibrate_config(_config(dataset), dataset.meta)
    assert len(config.tokenizer_calibration["step"]) == 16  # per action dimension, from the episodes
    assert set(config.prompt_fields) == set(dataset.meta.tasks.index)  # the meta file's task table
    assert {"K", "R", "t", "width", "height"} <= set(config.roi_calibration)  # the main camera, for the ROIs
    assert config.cerebrum_hidden_size == EMBEDDED_HIDDEN_SIZE  # from the VLM's config file
    assert config.ema_alpha == 0.8  # joint targets: the paper's EMA


def test_the_ema_follows_the_action_kinds_unless_it_is_set(dataset):
    from lerobot_saivla.calibration import default_ema_alpha
    from lerobot_saivla.modeling_saivla import executor_config

    assert default_ema_alpha(["joint"] * 7 + ["gripper"]) == 0.8
    assert default_ema_alpha(["cartesian"] * 3 + ["joint"] * 3 + ["gripper"]) == 0.7  # end-effector poses
    assert calibrate_config(_config(dataset, ema_alpha=0.5), dataset.meta).ema_alpha == 0.5  # set: kept
    with pytest.raises(ValueError, match=r"ema_alpha.*calibrate"):
        executor_config(_config(dataset))  # not calibrated yet: no silent default


def test_a_calibrated_config_is_never_recalibrated(dataset, tmp_path):
    calibrated = calibrate_config(_config(dataset), dataset.meta)
    before = copy.deepcopy(calibrated)
    elsewhere = type("Meta", (), {"root": tmp_path / "no_such_dataset"})()
    assert calibrate_config(calibrated, elsewhere) == before  # nothing read: the folder does not exist
    policy = SaiVLAPolicy(calibrated)  # and the policy builds without any dataset
    assert policy.use_roi and policy.tokenizer.calibration.action_dim == 16


def test_datasets_without_meta_keep_default_prompts_and_no_rois(dataset, tmp_path):
    import shutil

    root = tmp_path / "foreign"
    shutil.copytree(dataset.root, root)
    (root / SAIVLA_META_FILE).unlink()  # recorded elsewhere: no meta/saivla.json, another robot type
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "robot_type": "so101_follower"}))
    foreign = LeRobotDataset("local/foreign", root=root)
    config = calibrate_config(_config(foreign), foreign.meta)
    assert config.prompt_fields is None and config.roi_calibration is None
    assert config.tokenizer_calibration is not None
    assert not SaiVLAPolicy(config).use_roi


def test_without_a_dataset_an_uncalibrated_config_says_how_to_calibrate(dataset):
    with pytest.raises(ValueError, match="no dataset metadata was given"):
        calibrate_config(_config(dataset))


@pytest.mark.parametrize("mode", [NormalizationMode.MEAN_STD, NormalizationMode.MIN_MAX, NormalizationMode.IDENTITY])
def test_state_denormalization_undoes_lerobots_normalizer(dataset, mode):
    config = _config(dataset, normalization_mapping={"VISUAL": NormalizationMode.IDENTITY, "STATE": mode,
                                                     "ACTION": NormalizationMode.IDENTITY})  # fmt: skip
    stats = dataset.meta.stats
    normalizer = NormalizerProcessorStep(features=config.input_features, norm_map=config.normalization_mapping,
                                         stats=stats)  # fmt: skip
    state = torch.as_tensor(dataset[5][OBS_STATE])[None]  # (1, 16) rad / m
    normalized = normalizer._normalize_observation({OBS_STATE: state}, inverse=False)[OBS_STATE]
    shift, scale = state_denormalization(config, stats, 16)
    torch.testing.assert_close(normalized * scale + shift, state, atol=1e-5, rtol=0)
