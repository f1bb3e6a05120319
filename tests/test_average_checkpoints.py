"""`experiments.average_checkpoints`: a uniform average of a run's checkpoints, loadable like any checkpoint."""

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from safetensors.torch import load_file

from experiments.average_checkpoints import average_checkpoints
from lerobot_saivla.modeling_saivla import SaiVLAPolicy
from tests.tiny_dataset import make_tiny_dataset
from tests.tiny_models import save_checkpoint, tiny_config_for


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    base = tmp_path_factory.mktemp("average")
    make_tiny_dataset(base / "dataset", num_episodes=1, episode_length=12)
    meta = LeRobotDataset("local/saivla_tiny", root=base / "dataset").meta
    folders = [save_checkpoint(tiny_config_for(meta), meta, base / f"step{seed}", seed=seed) for seed in (1, 2, 3)]
    wider = save_checkpoint(tiny_config_for(meta, dim_model=48), meta, base / "wider", seed=4)
    return folders, wider


def test_the_average_is_the_mean_of_the_weights_and_loads_as_a_policy(checkpoints, tmp_path):
    folders, _ = checkpoints
    record = average_checkpoints(folders, tmp_path / "average")
    states = [load_file(str(folder / "model.safetensors")) for folder in folders]
    averaged = load_file(str(tmp_path / "average" / "model.safetensors"))
    assert record["tensors"] == len(averaged) == len(states[0])
    floats = [key for key, value in averaged.items() if value.is_floating_point()]
    assert floats and any(not torch.equal(states[0][key], states[1][key]) for key in floats)
    for key, value in averaged.items():
        mean = torch.stack([state[key].float() for state in states]).mean(0)
        expected = mean if value.is_floating_point() else states[-1][key]
        torch.testing.assert_close(value, expected.to(value.dtype))
    policy = SaiVLAPolicy.from_pretrained(tmp_path / "average")  # config and processors came along
    assert (tmp_path / "average" / "policy_preprocessor.json").is_file()
    torch.testing.assert_close(policy.state_dict()[floats[0]], averaged[floats[0]])


def test_checkpoints_of_different_architectures_are_refused(checkpoints, tmp_path):
    folders, wider = checkpoints
    with pytest.raises(ValueError, match="does not have the architecture"):
        average_checkpoints([folders[0], wider], tmp_path / "average")
    with pytest.raises(ValueError, match="at least two"):
        average_checkpoints(folders[:1], tmp_path / "average")
