"""Bad input is refused with a message that names the value or file, what was expected and how to fix it, before
anything is written (issue: crash safety, item 4)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lerobot_saivla.utils.dataset import SAIVLA_META_FILE, load_saivla_meta, load_sim_meta

SAIVLA = str(Path(sys.executable).parent / "saivla")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


def test_an_evaluation_of_zero_steps_is_refused():
    from lerobot_saivla.eval.runner import EvalConfig

    with pytest.raises(ValueError, match=r"episode_length must be ≥ 1 step, got 0; leave it unset"):
        EvalConfig(policy_path="unused", output_dir=Path("unused"), episode_length=0)


def test_generate_refuses_an_empty_image_before_creating_the_folder(tmp_path):
    from lerobot_saivla.recording.generate import GeneratorConfig

    with pytest.raises(ValueError, match=r"--image-size: the main view size .* 16\.\.1028 .* got \(0, 0\)"):
        GeneratorConfig(root=tmp_path / "data", image_size=(0, 0))
    root = tmp_path / "cli"
    result = subprocess.run([SAIVLA, "generate", "--root", str(root), "--image-size", "0", "0"],
                            capture_output=True, text=True, env=ENV, timeout=300)  # fmt: skip
    assert result.returncode != 0 and "got (0, 0)" in result.stderr
    assert not root.exists()  # nothing to delete by hand


def test_stepping_before_reset_says_to_reset():
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv

    env = SaiVLABimanualEnv("put_in_pot", 0, 32, 32)
    try:
        with pytest.raises(RuntimeError, match=r"step\(\) was called before reset\(\)"):
            env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        observation, _ = env.reset(seed=0)
        assert np.isfinite(env.step(observation["agent_pos"])[0]["agent_pos"]).all()  # after reset: steps
    finally:
        env.close()


def test_a_cache_build_on_a_missing_dataset_folder_names_the_folder(tmp_path):
    from lerobot_saivla.cache.build import build_cache

    with pytest.raises(FileNotFoundError, match=r"no_such_dataset is not a LeRobotDataset folder \(no meta/info"):
        build_cache(None, tmp_path / "no_such_dataset", tmp_path / "cache")


def test_a_damaged_meta_file_is_named(tmp_path):
    meta = tmp_path / SAIVLA_META_FILE
    meta.parent.mkdir(parents=True)
    meta.write_text('{"version": 1, "tasks": {"put')  # cut short by a killed writer
    with pytest.raises(ValueError, match=r"saivla\.json is not valid JSON .*saivla meta rebuild"):
        load_saivla_meta(tmp_path)
    meta.unlink()
    (tmp_path / "meta" / "info.json").write_text('{"robot_type": "saivla_s')
    with pytest.raises(ValueError, match=r"info\.json is not valid JSON"):
        load_sim_meta(tmp_path)


def test_lerobot_train_shows_why_the_saivla_config_is_invalid(tmp_path):
    """draccus reports "Couldn't instantiate class SaiVLAConfig" only; the config's own check is logged above it."""
    from benchmarks.robot_units import make_family_dataset

    root = make_family_dataset(tmp_path / "so", "so101", "degrees", num_episodes=1, episode_length=20).root
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=saivla", "--policy.image_size=[30,30]",
         "--policy.push_to_hub=false", "--dataset.repo_id=local/so", f"--dataset.root={root}",
         f"--output_dir={tmp_path / 'out'}", "--steps=1"],
        capture_output=True, text=True, env={**ENV, "WANDB_MODE": "disabled"}, timeout=600,
    )  # fmt: skip
    assert result.returncode != 0
    assert "Invalid saivla policy config: `image_size` must be a multiple of `patch_size`" in result.stderr
