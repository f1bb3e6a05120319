"""Publishing a `saivla` checkpoint to the Hugging Face Hub: `saivla publish` stages the checkpoint's files (see
`lerobot_saivla.checkpoint`), attaches a `saivla eval` evaluation and renders the model card
(`lerobot_saivla.model_card`) with its results table, then pushes it all in one commit."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from lerobot_saivla.checkpoint import (
    CONFIG_FILE,
    PUBLISHED_PATTERNS,
    RL_CONFIG_FILE,
    TRAIN_CONFIG_FILE,
    CheckpointError,
    check_checkpoint,
    pickled_files,
    read_json,
    required_files,
)
from lerobot_saivla.eval.runner import format_mean_std
from lerobot_saivla.model_card import render_model_card, train_command_from_config
from lerobot_saivla.utils.io import atomic_write_json

CARD_FILE = "README.md"
EVALUATION_FILE = "eval_results.json"


def evaluation_rows(results: dict) -> list[dict[str, str]]:
    """Model-card table rows from a `saivla eval` results dict: success % (mean ± std over runs), jitter, jerk,
    latency Cerebrum / Cerebellum (median ms per call) and SR_cn per task."""
    try:
        tasks, latency = results["tasks"], results["compute"]["latency"]
    except (KeyError, TypeError) as error:
        raise ValueError(
            f"Expected a `saivla eval` results.json (with 'tasks' and 'compute.latency'), got keys "
            f"{sorted(results) if isinstance(results, dict) else type(results).__name__}."
        ) from error

    def ms(role: str) -> str:
        value = (latency.get(role) or {}).get("median_ms_per_call")
        return "–" if value is None else f"{value:.1f}"

    return [
        {
            "task": name,
            "success": format_mean_std(task["summary"]["success"], 100, 1),
            "jitter": format_mean_std(task["summary"]["jitter"], 1, 3),
            "jerk": format_mean_std(task["summary"]["jerk"], 1, 1),
            "latency": f"{ms('cerebrum')} / {ms('cerebellum')}",
            "sr_cn": format_mean_std(task["summary"]["sr_cn"], 1, 3),
        }
        for name, task in tasks.items()
    ]


def evaluation_protocol(results: dict) -> str | None:
    """How a `saivla eval` results dict was produced, in words for the card (None when it does not say)."""
    config = results.get("config") or {}
    if not {"runs", "episodes", "seed", "image_size"} <= set(config):
        return None
    height, width = config["image_size"]
    return (f"{config['runs']} run(s) × {config['episodes']} episodes per task, seeds from {config['seed']} "
            f"(run r, episode e: {config['seed']} + 1000 r + e), {height}×{width} main view")  # fmt: skip


def rl_command_from_config(settings: dict) -> str:
    """A `saivla rl` command line that reproduces a checkpoint's `rl_config.json` (`rl.rl_settings`): the BC
    checkpoint, suite, tasks, length and seed, then every other setting that differs from `RLConfig`'s default."""
    from dataclasses import MISSING, fields

    from lerobot_saivla.rl import RLConfig

    def flag(name: str) -> str:
        return "--" + name.replace("_", "-")

    def words(value) -> list[str]:
        return [str(v) for v in value] if isinstance(value, list | tuple) else [str(value)]

    always = ("policy_path", "suite", "task_ids", "iterations", "num_envs", "chunks", "image_size", "seed")
    parts = ["saivla rl", *(f"{flag(k)} {' '.join(words(settings[k]))}" for k in always if k in settings)]
    parts.append("--output-dir <folder>")
    for spec in fields(RLConfig):
        name, value = spec.name, settings.get(spec.name)
        if name in always or name == "output_dir" or name not in settings:
            continue
        default = spec.default if spec.default is not MISSING else spec.default_factory()  # type: ignore[misc]
        if value == (list(default) if isinstance(default, tuple) else default):
            continue
        parts.append(flag(name) if value is True else f"{flag(name)} {' '.join(words(value))}")
    return " ".join(parts)


def stage_checkpoint(
    checkpoint: str | Path,
    stage_dir: str | Path,
    repo_id: str,
    evaluation: dict | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
) -> list[str]:
    """Copy what a Hub repo of ``checkpoint`` needs into ``stage_dir`` (config with ``repo_id``, safetensors, the
    processors, `train_config.json` and `rl_config.json` when present, the evaluation as `eval_results.json`) and
    render the card into it as README.md; returns the staged file names. Pickled files are refused, other files
    left out."""
    from lerobot.configs.policies import PreTrainedConfig

    checkpoint, stage_dir = check_checkpoint(checkpoint), Path(stage_dir)
    pickles = pickled_files(checkpoint)
    if pickles:
        raise CheckpointError(
            f"{checkpoint} holds pickled files ({', '.join(pickles)}); saivla publishes safetensors only. Remove "
            "them (the policy's weights are in model.safetensors)."
        )
    import lerobot_saivla  # noqa: F401  (registers the `saivla` config type)

    config = PreTrainedConfig.from_pretrained(checkpoint)
    if config.type != "saivla":
        raise CheckpointError(f"{checkpoint} holds a {config.type!r} policy; `saivla publish` publishes saivla ones.")
    config.repo_id = repo_id
    stage_dir.mkdir(parents=True, exist_ok=True)
    names = [n for n in required_files(checkpoint) if n != CONFIG_FILE]
    names += [name for name in (TRAIN_CONFIG_FILE, RL_CONFIG_FILE) if (checkpoint / name).is_file()]
    for name in names:
        shutil.copy2(checkpoint / name, stage_dir / name)
    config._save_pretrained(stage_dir)
    train = read_json(checkpoint / TRAIN_CONFIG_FILE) if TRAIN_CONFIG_FILE in names else {}
    dataset_repo_id = (train.get("dataset") or {}).get("repo_id")
    if evaluation is not None:
        atomic_write_json(stage_dir / EVALUATION_FILE, evaluation)
    card = render_model_card(
        config,
        dataset_repo_id,
        license=license or getattr(config, "license", None),
        tags=tags or getattr(config, "tags", None),
        training_command=train_command_from_config(train) if train else None,
        rl_command=rl_command_from_config(read_json(checkpoint / RL_CONFIG_FILE)) if RL_CONFIG_FILE in names else None,
        evaluation=evaluation_rows(evaluation) if evaluation is not None else None,
        evaluation_protocol=evaluation_protocol(evaluation) if evaluation is not None else None,
    )
    card.save(str(stage_dir / CARD_FILE))
    return sorted(p.name for p in stage_dir.iterdir() if p.is_file())


def publish_checkpoint(
    checkpoint: str | Path,
    repo_id: str,
    evaluation: dict | None = None,
    *,
    branch: str | None = None,
    private: bool | None = None,
    token: str | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
) -> str:
    """Push a checkpoint folder to the Hub as ``repo_id`` in one commit (files of `stage_checkpoint`); returns the
    commit URL."""
    from huggingface_hub import HfApi

    with tempfile.TemporaryDirectory(prefix="saivla-publish-") as tmp:
        stage_checkpoint(checkpoint, tmp, repo_id, evaluation, license=license, tags=tags)
        api = HfApi(token=token)
        repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
        if branch:
            api.create_branch(repo_id=repo_id, branch=branch, exist_ok=True)
        commit = api.upload_folder(
            repo_id=repo_id,
            repo_type="model",
            folder_path=tmp,
            revision=branch,
            commit_message="Upload saivla policy, processors, evaluation and model card",
            allow_patterns=list(PUBLISHED_PATTERNS),
        )
    return str(getattr(commit, "commit_url", commit))
