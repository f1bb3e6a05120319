"""Question: does averaging the weights of a run's last checkpoints (a uniform "SWA" over its tail) give a steadier
closed-loop policy than any one of them, when consecutive checkpoints of the same run succeed at very different
rates (ladder R1: put_in_pot 45 % at step 8 750, 27 % at step 11 000)?

    python -m experiments.average_checkpoints --checkpoints <step A>/pretrained_model <step B>/pretrained_model \
        --output $RUNS/r1/average/pretrained_model

Writes a `pretrained_model` folder: the floating-point tensors of ``model.safetensors`` averaged uniformly (the
integer buffers, e.g. the optimizer-step counter, and every other file are the last checkpoint's), loadable by
`saivla eval` / `lerobot-eval` like any checkpoint. The checkpoints must share one architecture.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save

from lerobot_saivla.utils.io import atomic_write, atomic_write_json


def average_checkpoints(checkpoints: list[Path], output: Path) -> dict:
    """Average ``checkpoints`` (pretrained_model folders) into ``output``; returns what was averaged."""
    if len(checkpoints) < 2:
        raise ValueError(f"Pass at least two checkpoints to average, got {len(checkpoints)}.")
    states = [load_file(str(Path(folder) / "model.safetensors")) for folder in checkpoints]
    keys = set(states[0])
    for folder, state in zip(checkpoints[1:], states[1:], strict=True):
        if set(state) != keys or any(state[key].shape != states[0][key].shape for key in keys):
            raise ValueError(f"{folder} does not have the architecture of {checkpoints[0]}: cannot average them.")
    last = states[-1]
    averaged = {
        key: torch.stack([state[key].float() for state in states]).mean(0).to(last[key].dtype)
        if last[key].is_floating_point()
        else last[key]
        for key in sorted(keys)
    }
    output.mkdir(parents=True, exist_ok=True)
    for path in Path(checkpoints[-1]).iterdir():
        if path.is_file() and path.name != "model.safetensors":
            shutil.copy2(path, output / path.name)
    weights = save(averaged, metadata={"format": "pt"})
    atomic_write(output / "model.safetensors", lambda file: file.write(weights), binary=True)
    record = {"averaged": [str(folder) for folder in checkpoints], "tensors": len(averaged)}
    atomic_write_json(output / "averaged_from.json", record)
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoints", type=Path, nargs="+", required=True, help="pretrained_model folders.")
    parser.add_argument("--output", type=Path, required=True, help="The averaged pretrained_model folder.")
    args = parser.parse_args(argv)
    print(json.dumps(average_checkpoints(args.checkpoints, args.output), indent=2))


if __name__ == "__main__":
    main()
