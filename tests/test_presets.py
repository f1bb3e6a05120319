"""Shipped presets in configs/policy/ are whole `lerobot-train --config_path` configs (the env presets in
configs/env/ are `lerobot-eval --config_path` configs: tests/test_env_lerobot.py)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import draccus
import pytest
from lerobot.configs.train import TrainPipelineConfig

from tests.tiny_dataset import make_tiny_dataset

REPO = Path(__file__).resolve().parents[1]
PRESETS = sorted((REPO / "configs" / "policy").glob("*.json"))


@pytest.mark.parametrize("preset", PRESETS, ids=lambda p: p.stem)
def test_preset_parses_as_a_train_config(preset):
    import lerobot_saivla  # noqa: F401  (registers the policy type, as plugin discovery does)

    with draccus.config_type("json"):
        config = draccus.parse(TrainPipelineConfig, str(preset), args=["--dataset.repo_id=local/any"])
    assert config.policy.type == "saivla"
    assert config.policy.push_to_hub is False
    raw = json.loads(preset.read_text())["policy"]
    for key, value in raw.items():
        if key != "type":
            got = getattr(config.policy, key)
            assert (list(got) if isinstance(got, tuple) else got) == value, key


def test_bimanual_sim_preset_trains_on_the_sim_and_evaluates_in_it():
    import lerobot_saivla  # noqa: F401

    with draccus.config_type("json"):
        config = draccus.parse(
            TrainPipelineConfig, str(REPO / "configs/policy/saivla_bimanual_sim.json"), args=["--dataset.repo_id=x/y"]
        )
    assert config.env.type == "saivla_bimanual" and config.env.suites == ["put_in_pot"]
    assert config.env.task_ids == [0, 1, 2] and config.env.features["pixels/main"].shape == (256, 256, 3)
    assert config.env_eval_freq > 0 and config.eval.n_episodes > 0
    assert config.policy.use_roi and config.policy.image_size == (128, 128) and config.policy.chunk_size == 20


def test_paper_preset_keeps_the_paper_defaults():
    import lerobot_saivla  # noqa: F401

    with draccus.config_type("json"):
        config = draccus.parse(
            TrainPipelineConfig, str(REPO / "configs/policy/saivla_paper.json"), args=["--dataset.repo_id=x/y"]
        )
    policy = config.policy
    assert (policy.n_layers, policy.dim_model, policy.n_heads, policy.chunk_size) == (6, 1024, 8, 20)
    assert (policy.cerebrum_interval, policy.pons_num_context_tokens, policy.vision_dim) == (5, 24, 384)


@pytest.mark.integration
@pytest.mark.parametrize("preset", ["saivla_cpu", "saivla_cpu_fast"])
def test_cpu_preset_trains_through_lerobot_train(tmp_path, preset):
    make_tiny_dataset(tmp_path / "dataset", num_episodes=1, episode_length=24)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run(
        [
            str(Path(sys.executable).parent / "lerobot-train"),
            f"--config_path={REPO / 'configs/policy' / f'{preset}.json'}",
            "--dataset.repo_id=local/saivla_tiny",
            f"--dataset.root={tmp_path / 'dataset'}",
            f"--output_dir={tmp_path / 'outputs'}",
            "--steps=2",
            "--batch_size=2",
            "--num_workers=0",
            "--save_freq=2",
            "--log_freq=1",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    assert (tmp_path / "outputs" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()
