"""Keeping the first successful episode of an evaluation (`eval.showcase`, `saivla eval --first-success-dir`): the
recorder on the real sim with the scripted expert (which succeeds), the strip and Rerun recording it writes, and the
evaluation runner keeping the first success of its own episodes (the shipped checkpoint)."""

from __future__ import annotations

import json
import os

import matplotlib.image
import numpy as np
import pytest

from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
from lerobot_saivla.envs.expert import ScriptedExpert
from lerobot_saivla.eval.showcase import (
    FIRST_SUCCESS_FILE,
    STRIP_FRAMES,
    EpisodeRecorder,
    save_first_success,
    save_image_strip,
)
from lerobot_saivla.robot.model import EE_ACTION_DIM
from lerobot_saivla.rollout import PerEnvController, run_episodes

os.environ.setdefault("MUJOCO_GL", "egl")


def _expert_controller():
    experts = {}

    def reset(env):
        experts[id(env)] = ScriptedExpert(env)
        experts[id(env)].reset()

    return PerEnvController(lambda env, observation, step: experts[id(env)].act(), reset)


def test_an_expert_success_is_kept_as_a_strip_and_a_rerun_recording(tmp_path):
    from rerun.experimental import RrdReader

    env = SaiVLABimanualEnv("put_in_pot", 0, 32, 32, action_mode="end_effector")
    recorder = EpisodeRecorder(1)
    (episode,) = run_episodes([env], _expert_controller(), [1_000_000], max_steps=env.spec_task.max_steps,
                              observers=[recorder])  # fmt: skip
    assert episode.terminated and episode.info["is_success"]
    recorded = recorder.episode(0)
    assert len(recorded["pixels"]) == episode.steps and recorded["pixels"][0]["main"].shape == (32, 32, 3)
    assert recorded["states"].shape == recorded["actions"].shape == (episode.steps, EE_ACTION_DIM)
    np.testing.assert_array_equal(recorded["pixels"][0]["main"], recorder.pixels[0][0]["main"])
    assert recorder.calibrations[0]["main"]["width"] == 32

    record = {"suite": "put_in_pot", "task_id": 0, "run": 0, "episode": 0, "seed": 1_000_000,
              "steps": episode.steps, "success": True}  # fmt: skip
    summary = save_first_success(tmp_path, record, recorded, recorder.calibrations[0])
    assert json.loads((tmp_path / FIRST_SUCCESS_FILE).read_text()) == summary
    assert summary["task"] == "put_in_pot/0" and summary["seed"] == 1_000_000 and summary["steps"] == episode.steps
    strip = matplotlib.image.imread(summary["strip"])
    assert strip.ndim == 3 and strip.shape[1] > 4 * strip.shape[0]  # frames side by side
    store = RrdReader(summary["rerun"]).store()
    entities = set(store.schema().entity_paths())
    assert {"/cameras/main", "/cameras/main/rois", "/state/left_x", "/action/right_gripper"} <= entities


def test_a_strip_spaces_its_frames_over_the_episode_and_refuses_none(tmp_path):
    frames = [np.full((8, 8, 3), t, dtype=np.uint8) for t in range(100)]
    path = save_image_strip(frames, tmp_path / "strip.png", "title")
    assert matplotlib.image.imread(path).shape[1] >= STRIP_FRAMES * 100  # 8 panels of ≥ 100 px
    save_image_strip(frames[:3], tmp_path / "short.png", "three frames")  # fewer frames than panels: each once
    with pytest.raises(ValueError, match="at least one frame"):
        save_image_strip([], tmp_path / "none.png", "empty")
    with pytest.raises(ValueError, match="took no step"):
        EpisodeRecorder(2).episode(1)


@pytest.mark.integration
def test_the_evaluation_keeps_the_first_success_of_its_episodes(tmp_path):
    from lerobot_saivla.demo import SHIPPED_CHECKPOINT
    from lerobot_saivla.eval.runner import EvalConfig, evaluate, read_episodes

    show = tmp_path / "show"
    config = EvalConfig(policy_path=str(SHIPPED_CHECKPOINT), output_dir=tmp_path / "eval",
                        suites={"put_in_pot": [0]}, runs=1, episodes=2, batch_size=2, image_size=(64, 64), seed=5,
                        first_success_dir=show)  # fmt: skip
    results = evaluate(config, progress=False)
    records = read_episodes(tmp_path / "eval" / "episodes.jsonl")
    assert [r["seed"] for r in records] == [5, 6]
    successes = [r for r in records if r["success"]]
    first = results["first_success"]
    if successes:  # the shipped checkpoint of this writing succeeds on seed 6 of put_in_pot 0 (a later one may not)
        assert first["seed"] == successes[0]["seed"] and first["steps"] == successes[0]["steps"]
        assert json.loads((show / FIRST_SUCCESS_FILE).read_text()) == first
        assert matplotlib.image.imread(first["strip"]).ndim == 3
    else:
        assert first is None and not show.exists()
    again = evaluate(config, progress=False)  # resumed: nothing left to run, the kept success stays
    assert again["first_success"] == first
