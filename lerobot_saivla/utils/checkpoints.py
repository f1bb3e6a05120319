"""Which checkpoint of a `lerobot-train` run to resume from after a kill (issue: crash safety, item 5).

LeRobot's checkpoint save is not atomic: it writes ``checkpoints/<step>/`` file by file, then moves the
``checkpoints/last`` link (unlink, then symlink). A kill mid-save leaves a partial ``<step>`` folder with ``last``
still on the previous one; a kill between the unlink and the symlink leaves complete checkpoints and no ``last``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

logger = logging.getLogger(__name__)

CHECKPOINT_FILES = (
    "pretrained_model/config.json",
    "pretrained_model/train_config.json",
    "pretrained_model/model.safetensors",
    "training_state/training_step.json",
    "training_state/optimizer_state.safetensors",
    "training_state/optimizer_param_groups.json",
    "training_state/rng_state.safetensors",
)
"""What `lerobot.common.train_utils.save_checkpoint` writes for every policy (processors and scheduler vary)."""


def is_complete_checkpoint(checkpoint: Path) -> bool:
    """Whether ``checkpoint`` (a ``checkpoints/<step>`` folder) holds every file LeRobot writes, its step file says
    its step and its safetensors files have a readable header (a file cut by a kill does not)."""
    from safetensors import SafetensorError, safe_open

    if not all((checkpoint / name).is_file() for name in CHECKPOINT_FILES):
        return False
    try:
        step = json.loads((checkpoint / "training_state" / "training_step.json").read_text())["step"]
        for name in CHECKPOINT_FILES:
            if name.endswith(".safetensors"):
                with safe_open(checkpoint / name, framework="pt") as file:
                    file.keys()
    except (OSError, ValueError, KeyError, SafetensorError) as error:
        logger.warning("Checkpoint %s is damaged (%s): not resumed from.", checkpoint, error)
        return False
    return checkpoint.name.isdigit() and int(checkpoint.name) == step


def last_complete_checkpoint(output_dir: str | Path) -> Path | None:
    """The ``checkpoints/<step>`` folder of the run in ``output_dir`` to resume from: the one ``checkpoints/last``
    names when it is complete, else the newest complete one (logged), else None (nothing to resume: start over)."""
    checkpoints = Path(output_dir) / "checkpoints"
    last = checkpoints / "last"
    if last.exists() and is_complete_checkpoint(last.resolve()):
        return last.resolve()
    steps = sorted((p for p in checkpoints.glob("[0-9]*") if p.is_dir() and p.name.isdigit()),
                   key=lambda p: int(p.name), reverse=True) if checkpoints.is_dir() else []  # fmt: skip
    for checkpoint in steps:
        if is_complete_checkpoint(checkpoint):
            logger.warning("%s does not name a complete checkpoint (a kill during a save); resuming from %s.",
                           last, checkpoint)  # fmt: skip
            return checkpoint
    return None


WEIGHT_DTYPES = ("float32", "bfloat16", "float16")
"""What `export_checkpoint` may store the policy's floating-point weights as (they load back as float32)."""


class ExportError(ValueError):
    """A checkpoint that cannot be exported as asked (not a complete checkpoint, or a destination that exists)."""


def _portable(value, base: Path, cleared: list[str], key: str = ""):
    """``value`` (parsed JSON) with machine-specific paths made portable: ``cerebrum_cache`` (the Stage-A cache is
    never part of a checkpoint) and absolute paths outside ``base`` become null (noted in ``cleared``), absolute
    paths inside ``base`` become relative to it."""
    if isinstance(value, dict):
        return {k: _portable(v, base, cleared, f"{key}.{k}".lstrip(".")) for k, v in value.items()}
    if isinstance(value, list):
        return [_portable(v, base, cleared, f"{key}[{i}]") for i, v in enumerate(value)]
    if key.rsplit(".", 1)[-1] == "cerebrum_cache" and value is not None:
        cleared.append(key)
        return None
    if isinstance(value, str) and value.startswith("/"):
        path = Path(value)
        if path.is_relative_to(base):
            return str(path.relative_to(base))
        cleared.append(key)
        return None
    return value


def export_checkpoint(checkpoint: str | Path, destination: str | Path, base: str | Path = ".",
                      training_state: bool = True, weights_dtype: str = "float32") -> list[str]:  # fmt: skip
    """Copy the ``checkpoints/<step>`` folder ``checkpoint`` of a `lerobot-train` run to ``destination`` so it can
    be committed and continued on another machine (issue 29, item 1): ``pretrained_model/`` and (with
    ``training_state``) ``training_state/`` unchanged but for their JSON, where paths under ``base`` become relative
    to it and other machine paths and the Stage-A cache path become null (set them when resuming:
    ``--policy.cerebrum_cache``, ``--output_dir``); the policy's floating-point weights optionally in bf16 / fp16 to
    halve the size (``weights_dtype``; they load back as float32). Written to a temp folder, then renamed: a kill
    leaves no half checkpoint. Returns the JSON keys that were cleared, ``file:key`` each."""
    import shutil
    import tempfile

    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    checkpoint, destination, base = Path(checkpoint), Path(destination), Path(base).resolve()
    if checkpoint.name == "last":
        checkpoint = checkpoint.resolve()
    if not is_complete_checkpoint(checkpoint):
        raise ExportError(
            f"{checkpoint} is not a complete lerobot-train checkpoint (expected a checkpoints/<step> folder holding "
            f"{', '.join(CHECKPOINT_FILES)}). Pass one of the run's checkpoints/<step> folders, e.g. the one "
            "`saivla resume-train OUTPUT_DIR` names."
        )
    if weights_dtype not in WEIGHT_DTYPES:
        raise ExportError(f"weights_dtype must be one of {', '.join(WEIGHT_DTYPES)}, got {weights_dtype!r}.")
    if destination.exists():
        raise ExportError(f"{destination} exists: remove it first (an export never overwrites a checkpoint).")
    destination.parent.mkdir(parents=True, exist_ok=True)
    temp = Path(tempfile.mkdtemp(dir=destination.parent, prefix=f".{destination.name}.", suffix=".tmp"))
    cleared: list[str] = []
    try:
        for part in ("pretrained_model", "training_state") if training_state else ("pretrained_model",):
            shutil.copytree(checkpoint / part, temp / part)
            for path in sorted((temp / part).glob("*.json")):
                keys: list[str] = []
                original = json.loads(path.read_text())
                portable = _portable(original, base, keys)
                if portable != original:  # files without machine paths stay byte for byte
                    path.write_text(json.dumps(portable, indent=4) + "\n")
                cleared += [f"{part}/{path.name}:{key}" for key in keys]
        if weights_dtype != "float32":
            weights = temp / "pretrained_model" / "model.safetensors"
            dtype = getattr(torch, weights_dtype)
            with safe_open(weights, framework="pt") as file:
                metadata = file.metadata()
            tensors = {k: v.to(dtype) if v.is_floating_point() else v for k, v in load_file(str(weights)).items()}
            save_file(tensors, str(weights), metadata=metadata)
        temp.rename(destination)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    return cleared
