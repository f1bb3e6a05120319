"""End-effector datasets through LeRobot's tools: `saivla generate --action-mode end_effector` and `lerobot-record`
(`saivla_sim` + `saivla_expert`) write them; the real `lerobot-train` (saivla and ACT) trains on them and the real
`lerobot-eval` runs the saivla checkpoint in the end-effector sim."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset
from lerobot_saivla.recording.saivla_sim import motor_names
from lerobot_saivla.robot.model import EE_ACTION_DIM, EE_STATE_NAMES
from lerobot_saivla.utils.dataset import load_saivla_meta
from tests.tiny_models import TINY_POLICY_OVERRIDES

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
REPO_ID = "local/saivla_ee_tiny"


def _frames(root: Path) -> pd.DataFrame:
    return pd.concat(pd.read_parquet(path) for path in sorted((root / "data").glob("*/*.parquet")))


@pytest.fixture(scope="module")
def ee_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ee") / "dataset"
    config = GeneratorConfig(root=root, repo_id=REPO_ID, tasks={"move_by_distance": [0]}, episodes_per_task=2,
                             image_size=(32, 32), video=False, workers=1, action_mode="end_effector")  # fmt: skip
    generate_dataset(config)
    return root


def test_generate_writes_end_effector_states_and_actions(ee_dataset):
    info = json.loads((ee_dataset / "meta" / "info.json").read_text())
    names = motor_names("end_effector")
    assert info["features"]["action"]["names"] == info["features"]["observation.state"]["names"] == names
    assert [name.removesuffix(".pos") for name in names] == list(EE_STATE_NAMES)
    meta = load_saivla_meta(ee_dataset)
    assert meta["action_mode"] == "end_effector" and meta["state_names"] == names
    frames = _frames(ee_dataset)
    actions = np.stack(frames["action"].to_numpy())
    assert actions.shape[1] == EE_ACTION_DIM and info["total_episodes"] == 2
    for _, episode in frames.groupby("episode_index"):  # the expert moves within the grid: ≤ 5 mm, ≤ 1° per step
        change = np.abs(np.diff(np.stack(episode["action"].to_numpy()).astype(np.float64), axis=0))
        assert change[:, [0, 1, 2, 7, 8, 9]].max() <= 0.005 + 1e-6
        assert change[:, [3, 4, 5, 10, 11, 12]].max() <= np.radians(1.0) + 1e-6


def _train(args: list[str], output: Path) -> Path:
    result = subprocess.run([str(BIN / "lerobot-train"), *args, "--policy.push_to_hub=false",
                             f"--dataset.repo_id={REPO_ID}", f"--output_dir={output}", "--wandb.enable=false",
                             "--steps=2", "--save_freq=2", "--batch_size=2", "--num_workers=0"],
                            capture_output=True, text=True, timeout=900, env=ENV)  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-4000:]
    return output / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_and_eval_use_end_effector_datasets(ee_dataset, tmp_path):
    flags = [f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}"
             for k, v in TINY_POLICY_OVERRIDES.items()]  # fmt: skip
    saivla = _train(["--policy.type=saivla", f"--dataset.root={ee_dataset}", *flags], tmp_path / "saivla")
    calibration = json.loads((saivla / "config.json").read_text())["tokenizer_calibration"]
    # Positions on the 5 mm Cartesian grid, rotation vectors on the 1° angular grid, the hands on theirs.
    assert calibration["dim_kinds"] == (["cartesian"] * 3 + ["joint"] * 3 + ["gripper"]) * 2
    assert calibration["step"][0] == pytest.approx(0.005) and calibration["step"][3] == pytest.approx(np.radians(1))
    # Calibrated with them: the EMA α of Cartesian actions (the ternary oracle's 100 %; 0.8 loses grasps).
    assert json.loads((saivla / "config.json").read_text())["ema_alpha"] == 0.7
    act = _train(["--policy.type=act", "--policy.device=cpu", "--policy.pretrained_backbone_weights=null",
                  "--policy.dim_model=32", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
                  "--policy.dim_feedforward=64", "--policy.chunk_size=4", "--policy.n_action_steps=4",
                  f"--dataset.root={ee_dataset}"], tmp_path / "act")  # fmt: skip
    assert json.loads((act / "config.json").read_text())["output_features"]["action"]["shape"] == [EE_ACTION_DIM]
    evaluation = subprocess.run(
        [str(BIN / "lerobot-eval"), "--env.type=saivla_bimanual", "--env.task=move_by_distance", "--env.task_ids=[0]",
         "--env.action_mode=end_effector", "--env.observation_height=32", "--env.observation_width=32",
         "--env.episode_length=12", "--eval.n_episodes=1", "--eval.batch_size=1", f"--policy.path={saivla}",
         "--policy.device=cpu", f"--output_dir={tmp_path / 'eval'}"],
        capture_output=True, text=True, timeout=900, env=ENV,
    )  # fmt: skip
    assert evaluation.returncode == 0, evaluation.stdout[-3000:] + evaluation.stderr[-4000:]
    results = json.loads(next((tmp_path / "eval").rglob("eval_info.json")).read_text())
    assert results["overall"]["n_episodes"] == 1
    # `saivla eval` picks the checkpoint's action mode; jitter and jerk come from the accepted joint targets.
    from lerobot_saivla.eval.runner import EPISODES_FILE, EvalConfig, evaluate

    output = tmp_path / "saivla_eval"
    evaluate(EvalConfig(policy_path=str(saivla), output_dir=output, suites={"move_by_distance": [0]}, runs=1,
                        episodes=1, batch_size=1, image_size=(32, 32), episode_length=10), progress=False)  # fmt: skip
    (record,) = [json.loads(line) for line in (output / EPISODES_FILE).read_text().splitlines()]
    assert record["steps"] == 10 and np.isfinite(record["jitter"]) and np.isfinite(record["jerk"]["mean_abs"])


def test_lerobot_record_writes_an_end_effector_dataset(tmp_path):
    root = tmp_path / "recorded"
    result = subprocess.run(
        [str(BIN / "lerobot-record"), "--robot.type=saivla_sim", "--robot.suite=move_by_distance",
         "--robot.action_mode=end_effector", "--robot.image_height=32", "--robot.image_width=32",
         f"--robot.dataset_root={root}", "--teleop.type=saivla_expert", "--teleop.action_mode=end_effector",
         "--dataset.repo_id=local/saivla_ee_recorded", f"--dataset.root={root}", "--dataset.num_episodes=1",
         "--dataset.episode_time_s=1", "--dataset.reset_time_s=0", "--dataset.fps=20",
         "--dataset.single_task=move the red cube", "--dataset.push_to_hub=false", "--dataset.video=false",
         "--play_sounds=false"],
        capture_output=True, text=True, timeout=900, env=ENV,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-4000:]
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["action"]["names"] == motor_names("end_effector")
    frames = _frames(root)
    state, action = np.stack(frames["observation.state"].to_numpy()), np.stack(frames["action"].to_numpy())
    assert state.shape[1] == action.shape[1] == EE_ACTION_DIM and len(frames) >= 10
    assert load_saivla_meta(root)["teleoperation"]["action_mode"] == "end_effector"


def test_takeovers_record_the_experts_recovery_in_end_effector_mode(ee_dataset, tmp_path):
    """DAgger's labels in this mode: a checkpoint drives 30 steps unrecorded, the expert's pose commands from the
    state it left finish the task and are what gets recorded."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_saivla import SaiVLAConfig
    from lerobot_saivla.recording.generate import run_demonstration
    from tests.tiny_models import save_checkpoint

    meta = LeRobotDatasetMetadata(REPO_ID, root=ee_dataset)
    checkpoint = save_checkpoint(SaiVLAConfig(**TINY_POLICY_OVERRIDES), meta, tmp_path / "checkpoint", seed=3)
    job = ("move_by_distance", 0, 1_000_011, (32, 32), False, 16, None, (str(checkpoint), 30, 30), False,
           "end_effector")  # fmt: skip
    result = run_demonstration(job)
    assert result["takeover"] == {"policy_path": str(checkpoint), "policy_steps": 30, "policy_ended": False}
    assert result["success"]  # the expert finishes the task from the policy's state
    names = motor_names("end_effector")
    assert result["actions"].shape[1] == result["states"].shape[1] == len(names)
    assert np.isfinite(result["actions"]).all() and len(result["pixels"]) == len(result["actions"])
