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
