"""The shipped checkpoint `pretrained/saivla-bimanual-sim` (issue 14): a Hub repo's layout, loaded exactly as from
the Hub (a local Hugging Face cache snapshot, offline, by repo id), acting in the sim, run by `lerobot-eval` by
repo id, and what `saivla publish`'s dry run stages from it is the folder itself."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from lerobot_saivla.demo import SHIPPED_CHECKPOINT, SHIPPED_REPO_ID
from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
from lerobot_saivla.eval.runner import EvalConfig, PolicyController, load_policy
from lerobot_saivla.modeling_saivla import SaiVLAPolicy
from lerobot_saivla.robot.model import EE_ACTION_DIM
from lerobot_saivla.rollout import run_episodes
from tests.offline_hub import place_in_hf_cache

BIN = Path(sys.executable).parent
HUB_FILES = {
    "README.md",  # the project's model card
    "config.json",
    "model.safetensors",
    "eval_results.json",
    "train_config.json",
    "policy_preprocessor.json",
    "policy_preprocessor_step_4_normalizer_processor.safetensors",
    "policy_postprocessor.json",
    "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
}


@pytest.fixture
def hub_cache(tmp_path, monkeypatch):
    """The shipped folder as the `main` snapshot of its repo id in a fresh Hugging Face cache (offline)."""
    import huggingface_hub.constants

    assert huggingface_hub.constants.HF_HUB_OFFLINE  # set by conftest before huggingface_hub was imported
    cache = tmp_path / "hf_cache"
    place_in_hf_cache(SHIPPED_CHECKPOINT, SHIPPED_REPO_ID, cache)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    return cache


def test_the_shipped_folder_is_a_hub_repo_with_the_projects_card():
    assert {path.name for path in SHIPPED_CHECKPOINT.iterdir()} == HUB_FILES
    size = sum(path.stat().st_size for path in SHIPPED_CHECKPOINT.iterdir())
    assert size < 25e6  # the repository's limit for a committed checkpoint
    config = json.loads((SHIPPED_CHECKPOINT / "config.json").read_text())
    assert config["type"] == "saivla" and config["repo_id"] == SHIPPED_REPO_ID
    assert "observation.environment_state" not in config["input_features"]  # no privileged pose: pixels, robot state,
    assert config["environment_state_estimator"]["image_key"] == "observation.images.main"  # the pose read from pixels
    assert config["output_features"]["action"]["shape"] == [EE_ACTION_DIM]  # end-effector mode
    assert config["cerebrum_cache"] is None  # runs the embedded Cerebrum live, on any machine
    card = (SHIPPED_CHECKPOINT / "README.md").read_text()
    metadata = yaml.safe_load(card.split("---")[1])
    assert metadata["library_name"] == "lerobot" and "saivla" in metadata["tags"]
    assert "## Evaluation" in card and "| put_in_pot/0 |" in card and "5 run(s) × 10 episodes per task" in card
    assert "--config_path=configs/policy/saivla_cpu_fast.json" in card and "saivla attach-estimator" in card
    assert "| Environment state | read from the main view (64x64) by a frozen StateEstimator" in card
    assert "--env.action_mode=end_effector" in card  # the lerobot-eval line it needs
    text = "".join(path.read_text() for path in SHIPPED_CHECKPOINT.glob("*.json")) + card
    assert "/work/" not in text and "/root/" not in text  # no machine paths shipped


def test_it_loads_by_repo_id_from_a_hub_cache_snapshot_and_decodes_finite_actions(hub_cache):
    os.environ.setdefault("MUJOCO_GL", "egl")
    by_id = SaiVLAPolicy.from_pretrained(SHIPPED_REPO_ID)
    folder = SaiVLAPolicy.from_pretrained(str(SHIPPED_CHECKPOINT))
    first, second = by_id.state_dict(), folder.state_dict()
    assert first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)
    assert all(value.dtype == torch.float32 for value in first.values() if value.is_floating_point())

    env_config = SaiVLABimanualEnvConfig(task="put_in_pot", task_ids=[0], observation_height=64,
                                         observation_width=64, action_mode="end_effector")  # fmt: skip
    eval_config = EvalConfig(policy_path=SHIPPED_REPO_ID, output_dir=Path("unused"))
    policy, *processors = load_policy(eval_config, env_config)  # as lerobot-eval loads it
    envs = env_config.create_envs(1)["put_in_pot"][0].envs
    steps = []
    run_episodes(envs, PolicyController(policy, processors), [0], max_steps=3, observers=[steps.append])
    for transition in steps:  # `saivla eval`'s controller: processors, select_action, the env's postprocessor
        assert transition.actions.shape == (1, EE_ACTION_DIM) and np.isfinite(transition.actions).all()
        assert not transition.infos[0]["action_rejected"]
    assert len(steps) == 3
    envs[0].close()


@pytest.mark.integration
def test_lerobot_eval_runs_it_by_repo_id(hub_cache, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "HF_HUB_CACHE": str(hub_cache)}
    result = subprocess.run(
        [str(BIN / "lerobot-eval"), f"--policy.path={SHIPPED_REPO_ID}", "--env.type=saivla_bimanual",
         "--env.task=put_in_pot", "--env.task_ids=[0]", "--env.observation_height=64", "--env.observation_width=64",
         "--env.action_mode=end_effector", "--env.episode_length=20", "--eval.n_episodes=1", "--eval.batch_size=1",
         "--policy.device=cpu", f"--output_dir={tmp_path / 'eval'}"],
        capture_output=True, text=True, timeout=900, env=env,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-4000:]
    info = json.loads(next((tmp_path / "eval").rglob("eval_info.json")).read_text())
    assert info["overall"]["n_episodes"] == 1


def test_the_publish_dry_run_stages_exactly_the_shipped_folder(tmp_path):
    stage = tmp_path / "stage"
    result = subprocess.run(
        [str(BIN / "saivla"), "publish", str(SHIPPED_CHECKPOINT), "--repo-id", SHIPPED_REPO_ID, "--eval-json",
         str(SHIPPED_CHECKPOINT / "eval_results.json"), "--stage-dir", str(stage)],
        capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"Staged {len(HUB_FILES)} files for {SHIPPED_REPO_ID}" in result.stdout
    assert {path.name for path in stage.iterdir()} == HUB_FILES
    for name in sorted(HUB_FILES - {"config.json", "eval_results.json"}):
        assert (stage / name).read_bytes() == (SHIPPED_CHECKPOINT / name).read_bytes(), name
    for name in ("config.json", "eval_results.json"):  # the same JSON (key order and spacing may differ)
        assert json.loads((stage / name).read_text()) == json.loads((SHIPPED_CHECKPOINT / name).read_text()), name
