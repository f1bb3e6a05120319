"""`saivla attach-estimator`: a pose-given checkpoint (the committed R1) + a trained environment-state estimator (the
committed one) → a checkpoint that runs from pixels: in the sim, without the privileged state, it acts exactly as R1
told the estimator's reading (experiments/pose_probe.py's ``estimated`` lie, where its success was measured)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent
R1 = Path("pretrained/ladder-r1-pose-ee-anneal/pretrained_model")
ESTIMATOR = Path("pretrained/pose-estimator-ee-64v-reach/estimator.safetensors")
OTHER_ESTIMATOR = Path("pretrained/pose-estimator-ee-64v/estimator.safetensors")  # another training (no reach frames)
SHIPPED = Path("pretrained/saivla-bimanual-sim")  # R1 + the long-trained estimator (goal held, object tracked)


def test_the_attached_checkpoint_acts_as_r1_told_the_estimate_without_the_state(tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.utils.constants import OBS_ENV_STATE
    from safetensors.torch import load_file

    from experiments.pose_probe import PoseEstimate
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.eval.runner import PolicyDriver
    from lerobot_saivla.model_card import render_model_card

    out = tmp_path / "attached"
    result = subprocess.run([str(BIN / "saivla"), "attach-estimator", str(R1), "--estimator", str(ESTIMATOR),
                             "--output-dir", str(out)], capture_output=True, text=True, timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    config = json.loads((out / "config.json").read_text())
    assert OBS_ENV_STATE not in config["input_features"] and config["use_environment_state"] is True
    assert config["environment_state_estimator"]["image_key"] == "observation.images.main"
    assert config["environment_state_estimator"]["unit_quaternion"] == [3, 7]
    for name in ("policy_preprocessor.json", "policy_postprocessor.json", "train_config.json"):
        assert (out / name).read_bytes() == (R1 / name).read_bytes()
    weights, r1, estimator = (load_file(str(p)) for p in (out / "model.safetensors", R1 / "model.safetensors",
                                                         ESTIMATOR))  # fmt: skip
    assert all(torch.equal(weights[k], v) for k, v in r1.items())  # R1's own weights, unchanged
    assert all(torch.equal(weights[f"state_estimator.{k}"], v) for k, v in estimator.items() if "target" not in k
               and k != "image_size")  # fmt: skip
    torch.testing.assert_close(weights["estimator_mean"], estimator["target_mean"])
    card = render_model_card(PreTrainedConfig.from_pretrained(out), None, training_command="lerobot-train ...")
    assert "| Environment state | read from the main view (64x64) by a frozen StateEstimator (146 k" in card.content
    assert "saivla attach-estimator" in card.content and "--env.environment_state" not in card.content

    estimate = PoseEstimate(ESTIMATOR)
    told, attached, truth = (PolicyDriver(path, "put_in_pot", (64, 64)) for path in (R1, out, R1))
    env = SaiVLABimanualEnv("put_in_pot", 1, 64, 64, environment_state=True, action_mode="end_effector")
    observation, _ = env.reset(seed=3)
    for driver in (told, attached, truth):
        driver.reset()
    gaps, truth_gaps = [], []
    for _ in range(45):  # three chunks (K = 20): decodes from the estimate at steps 0, 20 and 40
        action = told.act(env, {**observation, "environment_state": estimate(observation["pixels"]["main"])})
        pixels_only = {k: v for k, v in observation.items() if k != "environment_state"}
        gaps.append(np.abs(attached.act(env, pixels_only) - action).max())
        truth_gaps.append(np.abs(truth.act(env, observation) - action).max())
        observation, *_ = env.step(action)
    env.close()
    assert max(gaps) < 1e-5  # the same policy, told the same state
    assert max(truth_gaps) > 1e-3  # and that state is the estimate, not the truth


def test_attaching_two_estimators_reads_their_mean_estimate(tmp_path):
    """`--estimator A B`: the checkpoint holds both (an `EstimatorEnsemble`), and its environment state, in physical
    units, is the mean of the two estimators' readings of the same view (its object quaternion made a unit one)."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.estimator import to_batch
    from lerobot_saivla.model_card import render_model_card
    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    out = tmp_path / "ensemble"
    result = subprocess.run([str(BIN / "saivla"), "attach-estimator", str(R1), "--estimator", str(ESTIMATOR),
                             str(OTHER_ESTIMATOR), "--output-dir", str(out)], capture_output=True, text=True,
                            timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads((out / "config.json").read_text())["environment_state_estimator"]["members"] == 2
    card = render_model_card(PreTrainedConfig.from_pretrained(out), None, training_command="lerobot-train ...")
    assert "by an ensemble of 2 frozen StateEstimators (292 k parameters" in card.content

    env = SaiVLABimanualEnv("put_in_pot", 0, 64, 64, environment_state=True, action_mode="end_effector")
    observation, _ = env.reset(seed=5)
    env.close()
    view = to_batch(observation["pixels"]["main"][None])  # (1, 3, 64, 64)
    readings = [_reading(file, view) for file in (ESTIMATOR, OTHER_ESTIMATOR)]  # (1, 10) each, physical units
    expected = (readings[0] + readings[1]) / 2
    quaternion = expected[:, 3:7]
    expected[:, 3:7] = quaternion / quaternion.norm(dim=-1, keepdim=True)
    policy = SaiVLAPolicy.from_pretrained(out)
    estimate = policy.estimated_env_state({"observation.images.main": view}, normalized=False)
    torch.testing.assert_close(estimate, expected, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(readings[0], readings[1], atol=1e-3)  # two different estimators


def _reading(file: Path, view: torch.Tensor) -> torch.Tensor:
    from lerobot_saivla.estimator import load_estimator, physical_estimate

    model, mean, std = load_estimator(file)
    return physical_estimate(model, view, mean, std, None)


def test_attach_refuses_what_it_cannot_attach(tmp_path):
    from lerobot_saivla.attach import attach_estimator

    pixels = "pretrained/ladder-r2-pixels-ee/pretrained_model"  # a pixel-only checkpoint: no state to estimate
    with pytest.raises(ValueError, match=r"does not read 'observation\.environment_state'"):
        attach_estimator(pixels, ESTIMATOR, tmp_path / "a")
    with pytest.raises(FileNotFoundError, match="No estimator file"):
        attach_estimator(R1, tmp_path / "missing.safetensors", tmp_path / "b")
    with pytest.raises(ValueError, match="is not a camera"):
        attach_estimator(R1, ESTIMATOR, tmp_path / "c", image_key="observation.images.left")
    with pytest.raises(ValueError, match=r"goal_hold_chunks is a number of chunks \(>= 0; 0: the goal read on every "
                       r"chunk\), got -1"):  # fmt: skip
        attach_estimator(R1, ESTIMATOR, tmp_path / "c", goal_hold_chunks=-1)
    with pytest.raises(ValueError, match=r"`decoding` must be one of \['hysteresis', 'sigma_delta'\].*got 'argmax'"):
        attach_estimator(R1, ESTIMATOR, tmp_path / "c", decoding="argmax")
    assert not (tmp_path / "c").exists()  # nothing written for a refused attach


def test_attach_sets_the_decoding_it_is_given_and_keeps_the_checkpoints_otherwise(tmp_path):
    from lerobot_saivla.attach import attach_estimator
    from lerobot_saivla.cli import build_parser

    args = build_parser().parse_args(["attach-estimator", str(R1), "--estimator", str(ESTIMATOR), "--output-dir",
                                      str(tmp_path / "h"), "--decoding", "hysteresis"])  # fmt: skip
    assert args.decoding == "hysteresis"
    assert build_parser().parse_args(["attach-estimator", str(R1), "--estimator", str(ESTIMATOR), "--output-dir",
                                      str(tmp_path / "k")]).decoding is None  # fmt: skip
    own = json.loads((R1 / "config.json").read_text())["decoding"]
    for decoding, expected in ((None, own), ("hysteresis", "hysteresis")):
        folder = attach_estimator(R1, ESTIMATOR, tmp_path / str(decoding), decoding=decoding)
        assert json.loads((folder / "config.json").read_text())["decoding"] == expected
    assert own == "sigma_delta"  # so the second attach changed it


def test_the_shipped_checkpoint_is_the_attach_command_with_its_inference_options(tmp_path):
    """`saivla attach-estimator R1 --estimator <the long estimator> --goal-hold-chunks 1 --track-object-in-hand`
    reproduces the shipped folder: the same weights and processors, the same config but for the repo id `saivla
    publish` sets."""
    from safetensors.torch import load_file

    out = tmp_path / "attached"
    result = subprocess.run([str(BIN / "saivla"), "attach-estimator", str(R1), "--estimator",
                             "pretrained/pose-estimator-ee-64v-reach-long/estimator.safetensors", "--output-dir",
                             str(out), "--goal-hold-chunks", "1", "--track-object-in-hand"],
                            capture_output=True, text=True, timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    attached, shipped = (json.loads((folder / "config.json").read_text()) for folder in (out, SHIPPED))
    assert attached["estimator_goal_hold_chunks"] == 1 and attached["estimator_track_object_in_hand"] is True
    assert {k: v for k, v in attached.items() if k != "repo_id"} == {k: v for k, v in shipped.items() if k != "repo_id"}
    weights, shipped_weights = (load_file(str(folder / "model.safetensors")) for folder in (out, SHIPPED))
    assert weights.keys() == shipped_weights.keys()
    assert all(torch.equal(weights[k], shipped_weights[k]) for k in weights)
    for name in ("policy_preprocessor.json", "policy_postprocessor.json", "train_config.json"):
        assert (out / name).read_bytes() == (SHIPPED / name).read_bytes(), name


@pytest.mark.parametrize("hold_chunks", [1, 2])
def test_the_goal_is_read_on_the_first_chunks_and_held_while_the_object_is_read_every_chunk(hold_chunks):
    """`estimator_goal_hold_chunks=n`: in a sim episode driven by `select_action`, the goal the environment-state
    token reads is the mean of the estimator's goal on the episode's first n chunks, held to the end, while the
    object's pose is each chunk's own reading; `reset()` starts a new reading; a second forward of the same chunk
    (the evaluation's FLOP count runs one) reads nothing; training-style forwards read every view."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.eval.runner import PolicyDriver
    from lerobot_saivla.modeling_saivla import GOAL_POSITION, OBJECT_POSITION

    driver = PolicyDriver(SHIPPED, "move_by_distance", (64, 64),
                          policy_overrides={"estimator_goal_hold_chunks": hold_chunks,
                                            "estimator_track_object_in_hand": False})  # the object as read  # fmt: skip
    policy = driver.policy
    inputs, readings = [], []
    original = policy._env_state_input

    def recording(batch, running_episode=False):
        readings.append(policy.estimated_env_state(batch, normalized=False))  # (1, 10) m, this chunk's view
        value = original(batch, running_episode)
        if running_episode:
            original(batch, running_episode)  # a second forward of the same chunk
        inputs.append(value * policy.env_state_scale + policy.env_state_shift)  # back to metres
        return value

    policy._env_state_input = recording
    env = SaiVLABimanualEnv("move_by_distance", 0, 64, 64, action_mode="end_effector")
    for seed in (0, 1):
        observation, _ = env.reset(seed=seed)
        driver.reset()
        inputs.clear()
        readings.clear()
        for _ in range(65):  # four chunks: decoded at steps 0, 20, 40 and 60
            observation, *_ = env.step(driver.act(env, observation))
        assert len(inputs) == 4
        goals = torch.stack([r[:, GOAL_POSITION] for r in readings])  # (chunks, 1, 3)
        held = goals[:hold_chunks].mean(dim=0)
        for chunk, (told, read) in enumerate(zip(inputs, readings, strict=True)):
            so_far = goals[: min(chunk + 1, hold_chunks)].mean(dim=0)  # the running mean, then held
            torch.testing.assert_close(told[:, GOAL_POSITION], so_far, atol=1e-5, rtol=0)
            torch.testing.assert_close(told[:, OBJECT_POSITION], read[:, OBJECT_POSITION], atol=1e-5, rtol=0)
        assert (goals[hold_chunks:] - held).abs().max() > 1e-4  # the later views read other goals, which are not used
    env.close()
    assert policy._goal_readings == hold_chunks
    view = {policy.config.environment_state_estimator["image_key"]: torch.rand(2, 3, 64, 64)}
    per_view = policy._env_state_input(view)  # not a running-episode chunk: the view's own reading
    torch.testing.assert_close(per_view, policy.estimated_env_state(view))
    with pytest.raises(ValueError, match="held goal is for a batch of 1 environments; this chunk has 2"):
        policy._env_state_input(view, running_episode=True)


def test_a_goal_hold_without_an_estimator_is_refused():
    from lerobot.configs.policies import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(R1)
    config.estimator_goal_hold_chunks = 1
    with pytest.raises(ValueError, match="holds the goal an `environment_state_estimator` reads; got 1 with estimator "
                       "none"):  # fmt: skip
        config.__post_init__()
    config.estimator_goal_hold_chunks = -1
    with pytest.raises(ValueError, match=r"n >= 0"):
        config.__post_init__()


def test_an_object_carried_by_the_expert_is_told_where_the_hand_holds_it():
    """`estimator_track_object_in_hand`: the scripted expert grasps, carries and sets down the object while the
    shipped checkpoint (R1 + estimator) reads every step through `select_action`. Before the grasp the object it is
    told is the view's reading; while carried, the grasp centre (the robot state) plus one fixed offset, within a
    centimetre of the true object, where the view alone reads it further off (it lags behind the hand)."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.eval.runner import PolicyDriver
    from lerobot_saivla.modeling_saivla import OBJECT_POSITION
    from lerobot_saivla.robot.model import EE_POSITION_SLICES

    driver = PolicyDriver(SHIPPED, "move_by_distance", (64, 64),
                          policy_overrides={"estimator_track_object_in_hand": True})  # fmt: skip
    policy = driver.policy
    chunks = []  # per decoded chunk: told object, the view's reading, the true object, the task hand (m)
    original = policy._env_state_input

    def recording(batch, running_episode=False):
        value = original(batch, running_episode)
        told = (value * policy.env_state_scale + policy.env_state_shift)[0, OBJECT_POSITION]
        chunks.append((told, policy.estimated_env_state(batch, normalized=False)[0, OBJECT_POSITION]))
        return value

    policy._env_state_input = recording
    env = SaiVLABimanualEnv("move_by_distance", 2, 64, 64, environment_state=True, action_mode="end_effector")
    observation, _ = env.reset(seed=4)
    expert = ScriptedExpert(env)
    expert.reset()
    driver.reset()
    truths, hands, holding = [], [], []
    for step in range(env.spec_task.max_steps):
        shown = {key: value for key, value in observation.items() if key != "environment_state"}
        driver.act(env, shown)  # the policy reads the step (its action is not played)
        if step % 20 == 0:  # a chunk was decoded on this step
            truths.append(torch.as_tensor(observation["environment_state"][:3]))
            hands.append(torch.as_tensor(observation["agent_pos"][EE_POSITION_SLICES[env.spec_task.arm]]))
            holding.append(bool(policy._object_tracker.holder[0] >= 0))
        observation, _, terminated, _, info = env.step(expert.act())
        if terminated:
            break
    env.close()
    assert info["is_success"]
    assert len(chunks) == len(truths)
    carried = [i for i, held in enumerate(holding) if held]
    assert len(carried) >= 3 and not holding[0]  # picked up after the start, carried over several chunks
    offsets = torch.stack([chunks[i][0] - hands[i] for i in carried])
    torch.testing.assert_close(offsets, offsets[:1].expand_as(offsets))  # one offset to the hand for the whole carry
    told_error = torch.stack([(chunks[i][0] - truths[i])[:2].norm() for i in carried])
    view_error = torch.stack([(chunks[i][1] - truths[i])[:2].norm() for i in carried])
    assert told_error.max() < 0.01 and told_error.mean() < view_error.mean()
    for i, held in enumerate(holding):
        if not held:
            torch.testing.assert_close(chunks[i][0], chunks[i][1])  # no hold: the view's reading


def test_tracking_the_object_in_hand_needs_an_estimator_and_the_end_effector_state():
    from lerobot.configs.policies import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(R1)
    config.estimator_track_object_in_hand = True
    with pytest.raises(ValueError, match="this config has no estimator"):
        config.__post_init__()
