"""Fine-tuning a `saivla` checkpoint on another dataset (`lerobot-train --policy.path=<checkpoint>`): what the policy
learned from its first dataset (the ternary tokenizer's calibration, the prompt table, the ROI calibration, the state
statistics its buffers undo) is recalibrated on the new one, as LeRobot gives the normalizer the new dataset's
statistics; ``--policy.keep_calibration=true`` keeps the checkpoint's; resuming or evaluating never recalibrates
(issue: other robots' datasets, item 2)."""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.utils.constants import OBS_STATE
from safetensors.torch import load_file

from benchmarks.robot_units import make_family_dataset
from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.calibration import calibrate_config, state_denormalization
from lerobot_saivla.utils.dataset import dataset_fingerprint, write_saivla_meta
from tests.tiny_models import TINY_POLICY_OVERRIDES, tiny_config_for

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
PROMPTS = {"pick the cube": {"goal": "pick the red cube", "constraints": ["gently"], "objects": ["cube"],
                             "failure_cases": [], "environment": "table"}}  # fmt: skip


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """A: SO-101-shaped, joints in radians, with a prompt table; B: the same robot in degrees, no meta file."""
    base = tmp_path_factory.mktemp("fine_tune")
    first = make_family_dataset(base / "a", "so101", "radians", num_episodes=2, episode_length=120).root
    write_saivla_meta(first, {"tasks": {task: {"prompt_fields": fields} for task, fields in PROMPTS.items()}})
    second = make_family_dataset(base / "b", "so101", "degrees", num_episodes=2, episode_length=120, seed=1).root
    return first, second


def _meta(root: Path) -> LeRobotDatasetMetadata:
    return LeRobotDatasetMetadata(f"local/{root.name}", root=root)


_config = tiny_config_for


def test_calibration_records_its_dataset_and_recalibrates_only_on_another(datasets, caplog):
    first, second = (_meta(root) for root in datasets)
    config = calibrate_config(_config(first), first)
    assert config.calibration_dataset == {"repo_id": "local/a", "fingerprint": dataset_fingerprint(first)}
    assert config.prompt_fields == PROMPTS and config.tokenizer_calibration["joint_units"] == "radians"
    saved = json.loads(json.dumps(config.tokenizer_calibration))
    assert calibrate_config(config, first).tokenizer_calibration == saved  # its own dataset (resume): kept

    kept = calibrate_config(_config(first), first)
    kept.keep_calibration = True
    assert calibrate_config(kept, second).tokenizer_calibration == saved  # asked to keep: kept
    assert kept.prompt_fields == PROMPTS and kept.calibration_dataset["repo_id"] == "local/a"

    with caplog.at_level(logging.INFO, logger="lerobot_saivla.calibration"):
        calibrate_config(config, second)
    assert "recalibrating" in caplog.text and "keep_calibration" in caplog.text
    assert config.tokenizer_calibration["joint_units"] == "degrees"  # B's units, B's grid
    assert config.tokenizer_calibration == calibrate_config(_config(second), second).tokenizer_calibration
    assert config.prompt_fields is None  # B has no meta file: default prompts, not A's table
    assert config.calibration_dataset["fingerprint"] == dataset_fingerprint(second)


def _train(dataset: Path, output: Path, *extra: str) -> Path:
    result = subprocess.run(
        [str(BIN / "lerobot-train"), "--policy.push_to_hub=false", f"--dataset.repo_id=local/{dataset.name}",
         f"--dataset.root={dataset}", f"--output_dir={output}", "--wandb.enable=false", "--steps=2",
         "--save_freq=2", "--batch_size=2", "--num_workers=0", *extra],
        capture_output=True, text=True, timeout=900, env=ENV,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-4000:]
    return output / "checkpoints" / "last" / "pretrained_model"


def _state_buffers(checkpoint: Path) -> tuple[torch.Tensor, torch.Tensor]:
    tensors = load_file(checkpoint / "model.safetensors")
    return tensors["state_shift"], tensors["state_scale"]


@pytest.mark.integration
def test_lerobot_train_fine_tune_recalibrates_on_the_new_dataset(datasets, tmp_path):
    first, second = datasets
    flags = [f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}"
             for k, v in TINY_POLICY_OVERRIDES.items()]  # fmt: skip
    base = _train(first, tmp_path / "base", "--policy.type=saivla", *flags)
    base_config = json.loads((base / "config.json").read_text())
    assert base_config["tokenizer_calibration"]["joint_units"] == "radians"

    tuned = _train(second, tmp_path / "tuned", f"--policy.path={base}")
    tuned_config = json.loads((tuned / "config.json").read_text())
    calibration = tuned_config["tokenizer_calibration"]
    assert calibration["joint_units"] == "degrees" and calibration["label_reproduction"] >= 0.9
    assert tuned_config["prompt_fields"] is None and tuned_config["roi_calibration"] is None
    assert tuned_config["calibration_dataset"]["fingerprint"] == dataset_fingerprint(_meta(second))
    # The buffers: the loss's class weights are the new calibration's; the state map undoes the new normalizer.
    tensors = load_file(tuned / "model.safetensors")
    assert torch.equal(tensors["class_weights"], torch.tensor(calibration["class_weights"], dtype=torch.float32))
    config = SaiVLAConfig.from_pretrained(tuned)
    shift, scale = state_denormalization(config, _meta(second).stats, 6)
    assert torch.allclose(tensors["state_shift"], shift) and torch.allclose(tensors["state_scale"], scale)
    assert not torch.allclose(_state_buffers(base)[1], scale)  # A's radians spread is not B's degrees spread
    normalizer = json.loads((tuned / "policy_preprocessor.json").read_text())
    assert any("normalizer" in step.get("registry_name", "") for step in normalizer["steps"])
    stats = load_file(next(tuned.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")))
    assert torch.allclose(stats[f"{OBS_STATE}.mean"], torch.as_tensor(_meta(second).stats[OBS_STATE]["mean"]).float())

    kept = _train(second, tmp_path / "kept", f"--policy.path={base}", "--policy.keep_calibration=true")
    kept_config = json.loads((kept / "config.json").read_text())
    assert kept_config["tokenizer_calibration"] == base_config["tokenizer_calibration"]
    assert kept_config["prompt_fields"] == PROMPTS
    assert torch.allclose(_state_buffers(kept)[0], shift)  # the state map still follows LeRobot's normalizer


def test_calibration_reads_the_episodes_lerobots_metadata_lists(datasets, tmp_path):
    """Through LeRobot's metadata: every episode it lists (those its statistics cover), each from its data file; a
    dataset whose data files are not on disk (streamed from the Hub: only meta/ is local) gets an error that says
    how to get them."""
    import shutil

    from lerobot_saivla.utils.dataset import load_episode_columns

    first = _meta(datasets[0])
    columns = load_episode_columns(first, ["action", OBS_STATE])
    assert [len(episode) for episode in columns["action"]] == list(first.episodes["length"])
    assert columns[OBS_STATE][0].shape == (120, 6)
    assert torch.equal(load_episode_columns(datasets[0], ["action"])["action"][1], columns["action"][1])  # a folder

    streamed = tmp_path / "streamed"
    shutil.copytree(datasets[0] / "meta", streamed / "meta")  # what a streaming dataset has locally
    with pytest.raises(FileNotFoundError, match=r"data/chunk-000/file-000\.parquet.*not on disk.*hf download"):
        load_episode_columns(_meta(streamed), ["action"])
    with pytest.raises(FileNotFoundError, match=r"no meta/info\.json.*--dataset\.root"):
        load_episode_columns(tmp_path / "nothing_here", ["action"])
