"""`lerobot-train`'s checkpoint layout written by hand (tiny files of the right formats), for the tests of which
checkpoint a run resumes from and which ones a long run prunes."""

import json
from pathlib import Path

import torch
from safetensors.torch import save_file


def write_checkpoint(folder: Path, step: int) -> Path:
    """``folder`` (``checkpoints/<step>``) with every file `lerobot.common.train_utils.save_checkpoint` writes."""
    model, state = folder / "pretrained_model", folder / "training_state"
    model.mkdir(parents=True)
    state.mkdir(parents=True)
    for path in (model / "config.json", model / "train_config.json", state / "optimizer_param_groups.json"):
        path.write_text("{}")
    for path in (model / "model.safetensors", state / "optimizer_state.safetensors", state / "rng_state.safetensors"):
        save_file({"weight": torch.full((2,), float(step))}, path)
    (state / "training_step.json").write_text(json.dumps({"step": step}))
    return folder


def checkpoint_tree(output: Path, steps: list[int], last: int | None) -> Path:
    """``output/checkpoints/<step>`` for each of ``steps`` and a ``last`` link to ``last`` (None: no link)."""
    for step in steps:
        write_checkpoint(output / "checkpoints" / f"{step:06d}", step)
    if last is not None:
        (output / "checkpoints" / "last").symlink_to(f"{last:06d}")
    return output
