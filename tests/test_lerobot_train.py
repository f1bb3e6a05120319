"""The real `lerobot-train` trains, checkpoints and resumes `saivla`; the checkpoint loads the way
`lerobot-eval` loads one and predicts actions."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tests.tiny_dataset import make_tiny_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES

pytestmark = pytest.mark.integration

LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")


def _policy_flags() -> list[str]:
    flags = []
    for key, value in TINY_POLICY_OVERRIDES.items():
        if isinstance(value, tuple):
            value = json.dumps(list(value))
        flags.append(f"--policy.{key}={value}")
    return flags


def _run(args: list[str], cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run([LEROBOT_TRAIN, *args], capture_output=True, text=True, timeout=900, env=env, cwd=cwd)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    base = tmp_path_factory.mktemp("train")
    make_tiny_dataset(base / "dataset", num_episodes=2, episode_length=20)
    output = base / "outputs"
    _run(
        [
            "--policy.type=saivla",
            "--policy.push_to_hub=false",
            "--dataset.repo_id=local/saivla_tiny",
            f"--dataset.root={base / 'dataset'}",
            f"--output_dir={output}",
            "--wandb.enable=false",
            "--steps=4",
            "--save_freq=2",
            "--log_freq=1",
            "--batch_size=4",
            "--num_workers=0",
            *_policy_flags(),
        ]
    )
    return base, output


def _optimizer_step(checkpoint: Path) -> int:
    return int(load_file(checkpoint / "pretrained_model" / "model.safetensors")["optimizer_step"])


def test_train_writes_checkpoints_with_calibration_and_processors(trained):
    _, output = trained
    checkpoints = output / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000002", "000004", "last"]
    model_dir = checkpoints / "000004" / "pretrained_model"
    config = json.loads((model_dir / "config.json").read_text())
    assert config["type"] == "saivla"
    assert len(config["tokenizer_calibration"]["step"]) == 4
    assert config["cerebrum_hidden_size"] == 64
    assert (model_dir / "policy_preprocessor.json").is_file() and (model_dir / "policy_postprocessor.json").is_file()
    assert _optimizer_step(checkpoints / "000004") == 4  # the temperature schedule follows optimizer steps
    weights = load_file(model_dir / "model.safetensors")
    assert not any(".vlm." in key or "text_encoder" in key for key in weights)  # frozen modules are not saved


def test_resume_continues_from_the_checkpoint(trained):
    _, output = trained
    config_path = output / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    result = _run([f"--config_path={config_path}", "--resume=true", "--steps=6"])
    assert "Resuming" in result.stdout + result.stderr
    assert (output / "checkpoints" / "000006").is_dir()
    assert _optimizer_step(output / "checkpoints" / "000006") == 6


def test_an_exported_checkpoint_resumes_on_another_machine(trained, tmp_path):
    """`saivla export-checkpoint` → a folder without the first machine's paths that `lerobot-train --resume`
    continues elsewhere: the dataset at the same relative path, a new output folder, the optimizer's step kept."""
    import shutil

    from lerobot_saivla.utils.checkpoints import export_checkpoint

    base, output = trained
    other = tmp_path / "other_machine"
    shutil.copytree(base / "dataset", other / "dataset")
    export_checkpoint(output / "checkpoints" / "000004", other / "pretrained" / "run", base=base)
    train_config = other / "pretrained" / "run" / "pretrained_model" / "train_config.json"
    assert json.loads(train_config.read_text())["dataset"]["root"] == "dataset"
    config_path = train_config.relative_to(other)
    result = _run([f"--config_path={config_path}", "--resume=true", "--output_dir=run", "--steps=6"], cwd=other)
    assert "Resuming" in result.stdout + result.stderr
    assert _optimizer_step(other / "run" / "checkpoints" / "000006") == 6


def _load_like_lerobot_eval(model_dir: Path, dataset_root: Path):
    """config, policy, (preprocessor, postprocessor), dataset frame 3 and its observation as a batch of one, loaded
    as `lerobot-eval` loads a checkpoint."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # as lerobot-eval does before it parses the checkpoint's config
    config = PreTrainedConfig.from_pretrained(model_dir)
    config.pretrained_path = model_dir
    dataset = LeRobotDataset("local/saivla_tiny", root=dataset_root)
    policy = make_policy(config, ds_meta=dataset.meta)
    frame = dataset[3]
    observation = {k: v[None] for k, v in frame.items() if k.startswith("observation.")}
    observation["task"] = [frame["task"]]
    return config, policy, make_pre_post_processors(config, pretrained_path=str(model_dir)), frame, observation


def test_checkpoint_loads_like_lerobot_eval_and_predicts_actions(trained):
    base, output = trained
    config, policy, (preprocessor, postprocessor), frame, observation = _load_like_lerobot_eval(
        output / "checkpoints" / "000004" / "pretrained_model", base / "dataset"
    )
    policy.reset()
    actions = []
    for _ in range(6):
        action = postprocessor(policy.select_action(preprocessor(dict(observation))))
        actions.append(action)
    assert all(a.shape == (1, 4) and torch.isfinite(a).all() for a in actions)
    # Targets stay within one ternary step per control step of the measured state.
    step = torch.tensor(config.tokenizer_calibration["step"])
    assert ((actions[0][0] - frame["observation.state"]).abs() <= step + 1e-6).all()


def test_bf16_autocast_training_and_evaluation_on_cpu(tmp_path):
    """`--policy.use_amp=true` trains saivla under bf16 autocast on the CPU (Accelerate's mixed precision, as
    `train_budget.py --amp` runs it); the checkpoint keeps the setting and `saivla eval`'s inference context turns
    autocast on for it, as `lerobot-eval` does, with float32 ParaCAT logits and actions."""
    import re

    from lerobot_saivla.eval.runner import inference_context

    make_tiny_dataset(tmp_path / "dataset", num_episodes=1, episode_length=12)
    result = _run(
        [
            "--policy.type=saivla", "--policy.push_to_hub=false", "--policy.use_amp=true",
            "--dataset.repo_id=local/saivla_tiny", f"--dataset.root={tmp_path / 'dataset'}",
            f"--output_dir={tmp_path / 'out'}", "--wandb.enable=false", "--steps=2", "--save_freq=2", "--log_freq=1",
            "--batch_size=2", "--num_workers=0", *_policy_flags(),
        ]
    )  # fmt: skip
    losses = [float(value) for value in re.findall(r" loss:([0-9.e+-]+)", result.stdout + result.stderr)]
    assert len(losses) == 2 and all(0 < loss < 10 for loss in losses)
    config, policy, (preprocessor, postprocessor), _, observation = _load_like_lerobot_eval(
        tmp_path / "out" / "checkpoints" / "000002" / "pretrained_model", tmp_path / "dataset"
    )
    assert config.use_amp
    policy.reset()
    with inference_context(policy):
        assert torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
        batch = preprocessor(dict(observation))
        logits = policy.chunk_logits(batch, policy.context_tokens(batch))  # (1, K, D, 3)
        chunk = policy.predict_action_chunk(batch)
        action = postprocessor(policy.select_action(batch))
    assert not torch.is_autocast_enabled("cpu")
    assert logits.dtype == torch.float32 and torch.isfinite(logits).all()
    assert chunk.dtype == torch.float32 and torch.isfinite(chunk).all()
    assert action.dtype == torch.float32 and action.shape == (1, 4) and torch.isfinite(action).all()
