"""Diagnostic experiments: observation-blind replays (experiments/blind_replay.py) and the ParaCAT head's fit to the
expert's next chunk on dataset frames and in the live sim (experiments/head_fit.py)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from experiments import blind_replay, head_fit

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    root = tmp_path_factory.mktemp("diagnostics") / "dataset"
    config = GeneratorConfig(root=root, repo_id="local/saivla_diag", tasks={"move_by_distance": [0]},
                             episodes_per_task=2, image_size=(32, 32), video=False, workers=1)  # fmt: skip
    return root, generate_dataset(config)


def test_blind_replay_reads_the_demonstrations_and_replays_one_exactly(generated):
    root, meta = generated
    demos = blind_replay.task_actions(root)
    assert list(demos) == [("move_by_distance", 0)]
    assert [len(d) for d in demos["move_by_distance", 0]] == [e["length"] for e in meta["episodes"]]
    first, second = demos["move_by_distance", 0]
    horizon = max(len(first), len(second)) + 5
    mean = blind_replay.mean_trajectory([first, second], horizon)
    assert mean.shape == (horizon, 16)
    np.testing.assert_allclose(mean[0], (first[0] + second[0]) / 2)
    np.testing.assert_allclose(mean[-1], (first[-1] + second[-1]) / 2)  # ended episodes hold their last action
    # The sim is deterministic: a demonstration replayed open loop on its own seed succeeds again.
    replay = blind_replay.run_episode("move_by_distance", 0, meta["episodes"][0]["seed"], first)
    assert replay["success"] and replay["closest_approach"] < 0.03 and replay["object_moved"] > 0.05


def _tiny_checkpoint(root: Path, directory: Path) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_saivla import SaiVLAConfig
    from tests.tiny_models import TINY_POLICY_OVERRIDES, save_checkpoint

    meta = LeRobotDatasetMetadata("local/saivla_diag", root=root)
    return save_checkpoint(SaiVLAConfig(**TINY_POLICY_OVERRIDES), meta, directory)


def test_fit_statistics_measure_speed_and_direction():
    labelled = torch.tensor([[4.0, -2.0], [0.0, 6.0], [-3.0, 1.0]])
    half = head_fit.fit_statistics(labelled, 0.5 * labelled)
    assert half["slope"] == pytest.approx(0.5) and half["correlation"] == pytest.approx(1.0)
    assert half["direction_agreement"] == 1.0 and half["mean_abs_predicted"] == pytest.approx(16 / 6 / 2)
    exact = head_fit.fit_statistics(labelled, labelled)
    assert exact["r2"] == pytest.approx(1.0) and exact["slope"] == pytest.approx(1.0)
    assert head_fit.fit_statistics(labelled, -labelled)["direction_agreement"] == 0.0


def test_head_fit_on_dataset_frames_and_in_the_live_sim(generated, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    root, _ = generated
    checkpoint = _tiny_checkpoint(root, tmp_path / "saivla")
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = str(checkpoint)
    dataset = LeRobotDataset("local/saivla_diag", root=root, delta_timestamps={"action": [k / 20 for k in range(4)]})
    policy = make_policy(config, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    frames = [0, 10, 50, 100, 150]
    labelled, predicted = head_fit.chunk_displacements(policy, preprocessor, dataset, frames, 2, live=True)
    assert labelled.shape == predicted.shape == (5, 16)
    assert torch.equal(labelled, labelled.round()) and labelled.abs().max() <= 4  # K = 4 ternary labels summed
    assert predicted.abs().max() <= 4 and labelled.abs().sum() > 0  # the expert moves within these chunks
    # Live sim, 24 steps = 6 chunks of K = 4 per episode, one episode per driver.
    for driver in ("expert", "policy"):
        labelled, predicted = head_fit.env_displacements(
            checkpoint, [("move_by_distance", 0)], 1, driver, image_size=(32, 32), max_steps=24
        )
        assert labelled.shape == predicted.shape == (6, 16), driver
        assert torch.equal(labelled, labelled.round()) and labelled.abs().sum() > 0, driver
