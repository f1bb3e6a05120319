"""The committed campaign checkpoints: `pretrained/ladder-r1-scratch-goal-offset/` (R1 trained from step 0 with the
goal offset, docs/experiments.md "R1 from the start with the goal offset, on the move-heavy set") and the balanced-set
run in progress, whole `lerobot-train` checkpoints a fresh machine can continue (optimizer, scheduler and RNG state,
no machine paths), the first driving the sim; and its annealed copy (weights only)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.test_readme import MACHINE_PATH  # the project's one definition of a machine path

os.environ.setdefault("MUJOCO_GL", "egl")

CHECKPOINT = Path("pretrained/ladder-r1-scratch-goal-offset")
STEP = 7250


BALANCED = Path("pretrained/ladder-r1-scratch-balanced-query-conditioning")  # the run in progress (docs/experiments.md
# "R1 from the start on the balanced set, the queries reading the state"), committed so another machine continues it
RESUMABLE = [(CHECKPOINT, STEP, "data/ee_64v_move150", False), (BALANCED, 12500, "data/ee_64v_bal150", True)]


@pytest.mark.parametrize(("checkpoint", "step", "dataset_root", "query_state_conditioning"), RESUMABLE)
def test_the_checkpoint_is_a_whole_training_state_without_machine_paths(
    checkpoint, step, dataset_root, query_state_conditioning
):
    from safetensors.torch import load_file

    model_dir, state_dir = checkpoint / "pretrained_model", checkpoint / "training_state"
    size = sum(path.stat().st_size for path in checkpoint.rglob("*") if path.is_file())
    assert size <= 25e6, f"{size / 1e6:.1f} MB: committed checkpoints stay <= 25 MB"
    config = json.loads((model_dir / "config.json").read_text())
    assert config["use_environment_state"] and config["env_state_goal_offset"]
    assert config.get("query_state_conditioning", False) == query_state_conditioning
    assert config["cerebrum_cache"] is None
    train = json.loads((model_dir / "train_config.json").read_text())
    assert train["dataset"]["root"] == dataset_root and not (train["output_dir"] or "").startswith("/")
    for path in checkpoint.rglob("*.json"):
        assert not MACHINE_PATH.search(path.read_text()), path

    assert json.loads((state_dir / "training_step.json").read_text())["step"] == step
    assert json.loads((state_dir / "scheduler_state.json").read_text())["last_epoch"] == step
    weights = load_file(str(model_dir / "model.safetensors"))
    optimizer = load_file(str(state_dir / "optimizer_state.safetensors"))
    moments = {key.split("/")[1] for key in optimizer if key.endswith("/exp_avg")}
    trainable = [key for key in weights if key.startswith(("pons.", "cerebellum."))]  # the Cerebrum is not saved
    assert len(moments) == len(trainable) > 0  # one AdamW moment pair per trained tensor: the run can resume
    assert all(np.isfinite(tensor.float().numpy()).all() for tensor in optimizer.values())


ANNEALED = Path("pretrained/ladder-r1-scratch-goal-offset-anneal")
ANNEALED_BALANCED = Path("pretrained/ladder-r1-scratch-goal-offset-anneal-balanced")  # its stage, balanced set
BALANCED_ANNEALED = Path("pretrained/ladder-r1-scratch-balanced-query-conditioning-anneal")  # the balanced run's


@pytest.mark.parametrize(("annealed", "start", "dataset_root"), [
    (ANNEALED, CHECKPOINT, "data/ee_64v_move150"),
    (ANNEALED_BALANCED, CHECKPOINT, "data/ee_64v_bal150"),
    (BALANCED_ANNEALED, BALANCED, "data/ee_64v_bal150"),
])  # fmt: skip
def test_the_annealed_checkpoint_is_the_committed_one_annealed_without_machine_paths(annealed, start, dataset_root):
    """A committed run's step annealed (batch 128, 800 steps to a zero learning rate) — the goal-offset run's 7 250 on
    the move-heavy set it was trained on or on the balanced set, the balanced run's 12 500 on its own — exported by
    `saivla export-checkpoint --weights-only`: its schedule is spent, so no training state; it names the committed
    checkpoint it started from."""
    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    model_dir = annealed / "pretrained_model"
    assert sorted(p.name for p in annealed.iterdir()) == ["pretrained_model"]
    train = json.loads((model_dir / "train_config.json").read_text())
    assert train["policy"]["pretrained_path"] == str(start / "pretrained_model")
    assert (train["steps"], train["batch_size"], train["scheduler"]["num_decay_steps"]) == (800, 128, 800)
    assert train["dataset"]["root"] == dataset_root
    for path in annealed.rglob("*.json"):
        assert not MACHINE_PATH.search(path.read_text()), path
    policy = SaiVLAPolicy.from_pretrained(model_dir)
    assert policy.config.env_state_goal_offset and policy.config.cerebrum_cache is None
    assert all(torch.isfinite(p).all() for p in policy.parameters())


@pytest.mark.integration
def test_the_checkpoint_drives_the_sim_told_the_pose():
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.eval.runner import PolicyDriver

    driver = PolicyDriver(CHECKPOINT / "pretrained_model", "move_by_distance", (64, 64))
    env = SaiVLABimanualEnv("move_by_distance", 0, 64, 64, environment_state=True, action_mode="end_effector")
    observation, _ = env.reset(seed=1)
    driver.reset()
    start = observation["agent_pos"].copy()
    actions = []
    for _ in range(25):  # two chunks (K = 20)
        action = driver.act(env, observation)
        actions.append(action)
        observation, *_ = env.step(action)
    env.close()
    actions = np.stack(actions)
    assert actions.shape == (25, env.action_space.shape[0]) and np.isfinite(actions).all()
    assert np.abs(observation["agent_pos"] - start).max() > 1e-3  # it moves the arms
