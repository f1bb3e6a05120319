"""`saivla export-checkpoint` (issue 29, item 1): a `lerobot-train` checkpoint copied for committing — its training
state byte for byte, its JSON without machine paths, its weights optionally halved to bf16 and loading back as
float32 — from the committed campaign checkpoint placed as a run on some machine would leave it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_saivla.cli import main
from lerobot_saivla.utils.checkpoints import ExportError, export_checkpoint
from tests.checkpoint_tree import write_checkpoint
from tests.test_readme import MACHINE_PATH

CAMPAIGN = Path("pretrained/ladder-r1-scratch-goal-offset")


def _run_on_a_machine(machine: Path) -> Path:
    """The committed checkpoint as ``machine/run/checkpoints/007250``, its paths as that run wrote them."""
    checkpoint = shutil.copytree(CAMPAIGN, machine / "run" / "checkpoints" / "007250")
    config = checkpoint / "pretrained_model" / "config.json"
    train_config = checkpoint / "pretrained_model" / "train_config.json"
    policy = json.loads(config.read_text()) | {"cerebrum_cache": str(machine / "run" / "cache")}
    config.write_text(json.dumps(policy))
    train = json.loads(train_config.read_text())
    train["dataset"]["root"] = str(machine / "data" / "ee_64v_move150")
    train["output_dir"] = str(machine / "run")
    train["policy"] = policy | {"pretrained_path": "/opt/elsewhere/warm_start"}  # outside the run's folder
    train_config.write_text(json.dumps(train))
    return checkpoint


def test_the_export_keeps_the_training_state_and_drops_machine_paths(tmp_path):
    checkpoint = _run_on_a_machine(tmp_path / "machine")
    exported = tmp_path / "repo" / "pretrained" / "campaign"
    cleared = export_checkpoint(checkpoint, exported, base=tmp_path / "machine")

    assert sorted(cleared) == ["pretrained_model/config.json:cerebrum_cache",
                               "pretrained_model/train_config.json:policy.cerebrum_cache",
                               "pretrained_model/train_config.json:policy.pretrained_path"]  # fmt: skip
    train = json.loads((exported / "pretrained_model" / "train_config.json").read_text())
    assert train["dataset"]["root"] == "data/ee_64v_move150" and train["output_dir"] == "run"
    assert json.loads((exported / "pretrained_model" / "config.json").read_text())["cerebrum_cache"] is None
    for path in exported.rglob("*.json"):
        assert not MACHINE_PATH.search(path.read_text()), path
    for path in (checkpoint / "training_state").iterdir():  # resumable: optimizer, scheduler, RNG, step unchanged
        assert (exported / "training_state" / path.name).read_bytes() == path.read_bytes(), path.name
    assert (exported / "pretrained_model" / "model.safetensors").read_bytes() == (
        checkpoint / "pretrained_model" / "model.safetensors"
    ).read_bytes()
    assert [p.name for p in exported.parent.iterdir()] == ["campaign"]  # no temp folder left


def test_bf16_weights_halve_the_file_and_load_back_as_float32(tmp_path, capsys):
    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    checkpoint = _run_on_a_machine(tmp_path / "machine")
    exported = tmp_path / "bf16"
    code = main(["export-checkpoint", str(checkpoint), str(exported), "--base", str(tmp_path / "machine"),
                 "--weights-only", "--weights-dtype", "bfloat16"])  # fmt: skip
    assert code == 0 and "Cleared (machine paths; set them when resuming)" in capsys.readouterr().out
    assert not (exported / "training_state").exists()
    original = load_file(str(checkpoint / "pretrained_model" / "model.safetensors"))
    halved = load_file(str(exported / "pretrained_model" / "model.safetensors"))
    assert {v.dtype for v in halved.values() if v.is_floating_point()} == {torch.bfloat16}
    size = (exported / "pretrained_model" / "model.safetensors").stat().st_size
    assert size < 0.6 * (checkpoint / "pretrained_model" / "model.safetensors").stat().st_size

    policy = SaiVLAPolicy.from_pretrained(exported / "pretrained_model")
    parameters = dict(policy.named_parameters())
    trained = [key for key in original if key in parameters]
    assert len(trained) > 100
    for key in trained:  # every trained weight: float32 again, the bf16 rounding of the original
        assert parameters[key].dtype == torch.float32
        assert torch.equal(parameters[key].detach(), original[key].to(torch.bfloat16).float()), key


def test_bad_input_says_what_was_expected(tmp_path):
    partial = write_checkpoint(tmp_path / "run" / "checkpoints" / "000004", 4)
    (partial / "training_state" / "rng_state.safetensors").unlink()  # killed mid-save
    with pytest.raises(ExportError, match="not a complete lerobot-train checkpoint"):
        export_checkpoint(partial, tmp_path / "out")
    complete = write_checkpoint(tmp_path / "run" / "checkpoints" / "000002", 2)
    (tmp_path / "out").mkdir()
    with pytest.raises(ExportError, match="exists: remove it first"):
        export_checkpoint(complete, tmp_path / "out")
    with pytest.raises(ExportError, match="weights_dtype must be one of"):
        export_checkpoint(complete, tmp_path / "other", weights_dtype="int8")
    assert main(["export-checkpoint", str(partial), str(tmp_path / "cli")]) != 0 and not (tmp_path / "cli").exists()
