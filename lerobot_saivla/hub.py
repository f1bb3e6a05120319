"""Hugging Face Hub: the `saivla` model card, checkpoint checks, loading by repo id and publishing.

The card template lives in `hub_cards/` (shipped as package data as `lerobot_saivla.hub_cards`).
`SaiVLAPolicy.generate_model_card` renders it when LeRobot pushes a policy (`lerobot-train
--policy.push_to_hub=true`); `saivla publish` pushes an existing checkpoint folder with an evaluation attached.
Unlike LeRobot's default card path it does not call `card.validate()` (a Hub request): the metadata is built from
`huggingface_hub.ModelCardData`, so it is valid by construction, and rendering works offline.

A checkpoint is safetensors + JSON only: `config.json`, `model.safetensors`, the two processor pipelines
(`policy_preprocessor.json` / `policy_postprocessor.json` and the `.safetensors` state files they name), an
optional `train_config.json` and the card `README.md`. Nothing is ever unpickled.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from importlib.resources import files
from pathlib import Path

from lerobot_saivla.cerebrum.embedded import EMBEDDED_CEREBRUM_ID

TEMPLATE = "saivla_model_card.md"
CARD_TAGS = ("lerobot", "saivla", "robotics", "vision-language-action")
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
TRAIN_CONFIG_FILE = "train_config.json"
CARD_FILE = "README.md"
EVALUATION_FILE = "eval_results.json"
PUBLISHED_PATTERNS = ("*.safetensors", "*.json", "*.md")
"""What a `saivla` Hub repo holds (LeRobot's own push also allows *.yaml; we write none)."""
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".npy", ".npz")
HUB_DOWNLOAD_KWARGS = ("cache_dir", "force_download", "token", "local_files_only")
"""The `from_pretrained` keyword arguments that reach the download (`resolve_checkpoint`)."""


class CheckpointError(FileNotFoundError):
    """A checkpoint folder or Hub repo lacks a file the policy needs, or holds one it must not load."""


# Model card.


def render_model_card(
    config,
    dataset_repo_id: str | None,
    *,
    license: str | None = None,
    tags: list[str] | None = None,
    training_command: str | None = None,
    evaluation: list[dict[str, str]] | dict | None = None,
    cache_hash: str | None = None,
):
    """A `huggingface_hub.ModelCard` for a `SaiVLAConfig`. ``evaluation`` is a `saivla eval` results dict
    (`results.json`) or table rows ({task, success, jitter, jerk, latency, sr_cn}); the table is left out without
    it. ``cache_hash`` defaults to the version hash of the config's Stage-A cache when its manifest is readable."""
    from huggingface_hub import ModelCard, ModelCardData

    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []).union(CARD_TAGS)),
        model_name="saivla",
        datasets=dataset_repo_id,
    )
    if isinstance(evaluation, dict):
        evaluation = evaluation_rows(evaluation)
    layers = config.cerebrum_layer_indices or [f"{f:g} of depth" for f in config.cerebrum_layer_fractions]
    action = config.action_feature
    cache = cache_summary(config)
    context = {
        "cerebrum_id": config.cerebrum_model_id,
        "cerebrum_revision": config.cerebrum_revision or "default",
        "cerebrum_layers": layers,
        "cerebrum_hidden_size": config.cerebrum_hidden_size,
        "nc": config.pons_num_context_tokens,
        "d": config.dim_model,
        "n_layers": config.n_layers,
        "n_heads": config.n_heads,
        "patch_size": config.patch_size,
        "image_size": "x".join(map(str, config.image_size)),
        "cameras": ", ".join(key.split(".")[-1] for key in config.image_features) or "none",
        "rois": "on (two wrist ROIs, cross-attention fusion)" if config.roi_calibration else "off",
        "K": config.chunk_size,
        "D": action.shape[0] if action is not None else "?",
        "N": config.cerebrum_interval,
        "ema_alpha": config.ema_alpha,
        "temperature": config.temperature_end,
        "entropy_cap": config.entropy_cap,
        "text_encoder_id": config.text_encoder_id,
        "text_frozen": config.freeze_text_encoder,
        "cache_hash": cache_hash or cache.get("version_hash"),
        "cache_dataset": cache.get("dataset_id"),
        "dataset_repo_id": dataset_repo_id or "unknown",
        "training_command": training_command,
        "evaluation": evaluation,
        "repo_id": config.repo_id,
        "license": license or "apache-2.0",
        "embedded_cerebrum": config.cerebrum_model_id == EMBEDDED_CEREBRUM_ID,
    }
    template = files("lerobot_saivla.hub_cards").joinpath(TEMPLATE).read_text(encoding="utf-8")
    return ModelCard.from_template(card_data, template_str=template, **context)


def cache_summary(config) -> dict:
    """Version hash and dataset of the Stage-A cache the policy was trained on ({} when none or unreadable)."""
    if not config.cerebrum_cache:
        return {}
    from lerobot_saivla.cache.store import MANIFEST, CacheError, read_manifest

    try:
        manifest = read_manifest(Path(config.cerebrum_cache) / MANIFEST)
    except CacheError:
        return {}
    return {key: manifest.get(key) for key in ("version_hash", "dataset_id")}


def evaluation_rows(results: dict) -> list[dict[str, str]]:
    """Model-card table rows from a `saivla eval` results dict: success % (mean ± std over runs), jitter, jerk,
    latency Cerebrum / Cerebellum (median ms per call) and SR_cn per task."""
    from lerobot_saivla.eval.runner import format_mean_std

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


# Checkpoint files.


def required_files(folder: Path, processors: bool = True) -> list[str]:
    """The files a checkpoint in ``folder`` needs: config, weights and (with ``processors``) both processor
    pipelines plus the state files they name."""
    names = [CONFIG_FILE, WEIGHTS_FILE]
    if processors:
        names += list(PROCESSOR_FILES)
        for name in PROCESSOR_FILES:
            path = folder / name
            if path.is_file():
                names += [step["state_file"] for step in _read_json(path).get("steps", []) if step.get("state_file")]
    return names


def pickled_files(folder: Path) -> list[str]:
    """Names of the files in ``folder`` that would need unpickling (never loaded, never published)."""
    return sorted(p.name for p in Path(folder).iterdir() if p.suffix in PICKLE_SUFFIXES)


def check_checkpoint(folder: str | Path, source: str | None = None, processors: bool = True) -> Path:
    """``folder`` if it holds every `required_files` entry, else a `CheckpointError` naming what is missing."""
    folder = Path(folder)
    source = source or str(folder)
    missing = [name for name in required_files(folder, processors) if not (folder / name).is_file()]
    if missing:
        pickles = pickled_files(folder)
        hint = (
            f" It holds pickled files ({', '.join(pickles)}), which saivla never loads: re-save the policy with "
            "`save_pretrained` (safetensors)."
            if pickles
            else ""
        )
        raise CheckpointError(
            f"The saivla checkpoint {source!r} lacks {', '.join(missing)}.{hint} A checkpoint is the "
            "`pretrained_model` folder that lerobot-train writes (config.json, model.safetensors, "
            "policy_preprocessor.json, policy_postprocessor.json and their .safetensors state files)."
        )
    return folder


def resolve_checkpoint(
    name_or_path: str | Path,
    revision: str | None = None,
    processors: bool = True,
    **hub_kwargs,
) -> Path:
    """The local folder of a checkpoint given as a folder or a Hub repo id (downloaded into, or read offline from,
    the Hugging Face cache; only safetensors / JSON / Markdown files), checked by `check_checkpoint`."""
    if Path(name_or_path).is_dir():
        return check_checkpoint(name_or_path, processors=processors)
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    repo_id = str(name_or_path)
    at = f"{repo_id}@{revision}" if revision else repo_id
    kwargs = {k: v for k, v in hub_kwargs.items() if k in HUB_DOWNLOAD_KWARGS}
    try:
        folder = snapshot_download(repo_id, revision=revision, allow_patterns=list(PUBLISHED_PATTERNS), **kwargs)
    except LocalEntryNotFoundError as error:
        raise CheckpointError(
            f"The checkpoint {at!r} is neither a local folder nor in the Hugging Face cache, and the Hub cannot be "
            "reached (HF_HUB_OFFLINE=1 or no network). Download it once with network access "
            f"(`huggingface-cli download {repo_id}`) or pass the checkpoint folder."
        ) from error
    except HfHubHTTPError as error:
        raise CheckpointError(f"Could not fetch the checkpoint {at!r} from the Hub: {error}") from error
    return check_checkpoint(folder, source=at, processors=processors)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path} is not valid JSON ({error}); the checkpoint is damaged.") from error


# Publishing.


def stage_checkpoint(
    checkpoint: str | Path,
    stage_dir: str | Path,
    repo_id: str,
    evaluation: dict | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
) -> list[str]:
    """Copy what a Hub repo of ``checkpoint`` needs into ``stage_dir`` (config with ``repo_id``, safetensors, the
    processors, `train_config.json` when present, the evaluation as `eval_results.json`) and render the card into
    it as README.md; returns the staged file names. Pickled files are refused, other files left out."""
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
    if (checkpoint / TRAIN_CONFIG_FILE).is_file():
        names.append(TRAIN_CONFIG_FILE)
    for name in names:
        shutil.copy2(checkpoint / name, stage_dir / name)
    config._save_pretrained(stage_dir)
    train = _read_json(checkpoint / TRAIN_CONFIG_FILE) if TRAIN_CONFIG_FILE in names else {}
    dataset_repo_id = (train.get("dataset") or {}).get("repo_id")
    if evaluation is not None:
        from lerobot_saivla.recording.meta import atomic_write_json

        atomic_write_json(stage_dir / EVALUATION_FILE, evaluation)
    card = render_model_card(
        config,
        dataset_repo_id,
        license=license or getattr(config, "license", None),
        tags=tags or getattr(config, "tags", None),
        training_command=train_command_from_config(train) if train else None,
        evaluation=evaluation,
    )
    card.save(str(stage_dir / CARD_FILE))
    return sorted(p.name for p in stage_dir.iterdir() if p.is_file())


def train_command_from_config(train: dict) -> str:
    """A `lerobot-train` command line that reproduces the main settings of a saved `train_config.json`."""
    dataset = train.get("dataset") or {}
    parts = ["lerobot-train", "--policy.type=saivla", f"--dataset.repo_id={dataset.get('repo_id')}"]
    parts += [f"--{key}={train[key]}" for key in ("steps", "batch_size", "seed") if train.get(key) is not None]
    return " ".join(parts)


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
