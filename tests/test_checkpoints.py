"""Which checkpoint a killed `lerobot-train` run resumes from (issue: crash safety, item 5): LeRobot writes a
checkpoint file by file and moves ``checkpoints/last`` afterwards (unlink, symlink), so a kill leaves a partial
newest folder or no ``last`` link."""

import logging
import shlex
from pathlib import Path

from lerobot_saivla.cli import main
from lerobot_saivla.utils.checkpoints import is_complete_checkpoint, last_complete_checkpoint
from tests.checkpoint_tree import checkpoint_tree


def test_last_names_the_checkpoint_and_a_partial_newer_folder_is_ignored(tmp_path):
    checkpoint_tree(tmp_path, [2, 4, 6], last=4)
    (tmp_path / "checkpoints" / "000006" / "training_state" / "rng_state.safetensors").unlink()  # killed mid-save
    assert not is_complete_checkpoint(tmp_path / "checkpoints" / "000006")
    assert last_complete_checkpoint(tmp_path) == tmp_path / "checkpoints" / "000004"


def test_without_the_last_link_the_newest_complete_checkpoint_is_chosen_and_logged(tmp_path, caplog):
    checkpoint_tree(tmp_path, [2, 4], last=None)  # killed between LeRobot's unlink and symlink
    with caplog.at_level(logging.WARNING):
        assert last_complete_checkpoint(tmp_path) == tmp_path / "checkpoints" / "000004"
    assert "does not name a complete checkpoint" in caplog.text


def test_a_cut_weights_file_or_a_wrong_step_file_is_not_complete(tmp_path):
    checkpoint_tree(tmp_path, [2, 4], last=4)
    weights = tmp_path / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:10])  # cut by a kill
    assert not is_complete_checkpoint(tmp_path / "checkpoints" / "000004")
    assert last_complete_checkpoint(tmp_path) == tmp_path / "checkpoints" / "000002"
    (tmp_path / "checkpoints" / "000002" / "training_state" / "training_step.json").write_text('{"step": 3}')
    assert last_complete_checkpoint(tmp_path) is None  # nothing to resume from: the run starts over
    assert last_complete_checkpoint(tmp_path / "never_trained") is None


def test_saivla_resume_train_prints_the_resume_command_or_says_what_to_do(tmp_path, capsys):
    checkpoint_tree(tmp_path / "run", [2, 4], last=None)
    assert main(["resume-train", str(tmp_path / "run")]) == 0
    command = shlex.split(capsys.readouterr().out)
    config = tmp_path / "run" / "checkpoints" / "000004" / "pretrained_model" / "train_config.json"
    assert Path(command[0]).name == "lerobot-train" and command[1:] == [f"--config_path={config}", "--resume=true"]

    checkpoint_tree(tmp_path / "killed", [2], last=2)
    (tmp_path / "killed" / "checkpoints" / "000002" / "training_state" / "training_step.json").unlink()
    assert main(["resume-train", str(tmp_path / "killed")]) == 2
    error = capsys.readouterr().err
    assert "holds no complete checkpoint" in error and f"Delete {tmp_path / 'killed'}" in error
    assert main(["resume-train", str(tmp_path / "absent")]) == 2
    assert "does not exist: no run to resume" in capsys.readouterr().err
