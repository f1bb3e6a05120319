"""A `saivla` checkpoint on disk or on the Hub: which files it holds, and finding it (a folder, the Hugging Face
cache or a download) with errors that say what is missing.

A checkpoint is safetensors + JSON only: `config.json`, `model.safetensors`, the two processor pipelines
(`policy_preprocessor.json` / `policy_postprocessor.json` and the `.safetensors` state files they name), an
optional `train_config.json` and the card `README.md`. Nothing is ever unpickled.
"""

from __future__ import annotations

import json
from pathlib import Path

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
TRAIN_CONFIG_FILE = "train_config.json"
RL_CONFIG_FILE = "rl_config.json"  # `saivla rl`'s settings, in the checkpoints it writes (the card's RL command)
PUBLISHED_PATTERNS = ("*.safetensors", "*.json", "*.md")
"""What a `saivla` Hub repo holds (LeRobot's own push also allows *.yaml; we write none)."""
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".npy", ".npz")
HUB_DOWNLOAD_KWARGS = ("cache_dir", "force_download", "token", "local_files_only")
"""The `from_pretrained` keyword arguments that reach the download (`resolve_checkpoint`)."""


class CheckpointError(FileNotFoundError):
    """A checkpoint folder or Hub repo lacks a file the policy needs, or holds one it must not load."""


def required_files(folder: Path, processors: bool = True) -> list[str]:
    """The files a checkpoint in ``folder`` needs: config, weights and (with ``processors``) both processor
    pipelines plus the state files they name."""
    names = [CONFIG_FILE, WEIGHTS_FILE]
    if processors:
        names += list(PROCESSOR_FILES)
        for name in PROCESSOR_FILES:
            path = folder / name
            if path.is_file():
                names += [step["state_file"] for step in read_json(path).get("steps", []) if step.get("state_file")]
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


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path} is not valid JSON ({error}); the checkpoint is damaged.") from error
