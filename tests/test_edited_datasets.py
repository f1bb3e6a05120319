"""Datasets edited by LeRobot's own tools (`lerobot-edit-dataset`): when the edit drops what saivla needs from
`meta/`, calibration warns with the command that rebuilds it from the data (`saivla meta rebuild`), and a Stage-A
cache built before the edit is refused by its dataset fingerprint instead of serving other episodes' features
(issue: other robots' datasets, item 4)."""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.cache.build import build_cache
from lerobot_saivla.cache.store import read_manifest
from lerobot_saivla.calibration import calibrate_from_meta
from lerobot_saivla.recording.meta import rebuild_sim_meta
from lerobot_saivla.utils.dataset import (
    SAIVLA_META_FILE,
    dataset_fingerprint,
    fingerprint_differences,
    load_saivla_meta,
    load_sim_meta,
)
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES

REPO_ID = "local/saivla_sim_tiny"
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}


@pytest.fixture(scope="module")
def original_and_edited(tmp_path_factory):
    """A 3-episode sim dataset and the real `lerobot-edit-dataset` copy without its episode 0."""
    base = tmp_path_factory.mktemp("edited")
    original, edited = base / "original", base / "edited"
    make_sim_dataset(original, suite="move_by_distance", task_id=2, num_episodes=3, episode_length=20)
    result = subprocess.run(
        [str(BIN / "lerobot-edit-dataset"), f"--repo_id={REPO_ID}", f"--root={original}",
         "--new_repo_id=local/saivla_sim_tiny_edited", f"--new_root={edited}", "--operation.type=delete_episodes",
         "--operation.episode_indices=[0]"],
        capture_output=True, text=True, timeout=600, env=ENV,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    return original, edited


def _config(**overrides) -> SaiVLAConfig:
    return SaiVLAConfig(**{**TINY_POLICY_OVERRIDES, **overrides})  # wrist ROIs on (the default)


def test_the_edit_drops_the_meta_and_saivla_meta_rebuild_restores_it_from_the_data(original_and_edited, caplog):
    original, edited = original_and_edited
    assert LeRobotDatasetMetadata("local/e", root=edited).total_episodes == 2
    assert not (edited / SAIVLA_META_FILE).exists()  # LeRobot writes its own meta files only
    # Calibration says so and names the command: ROIs off and default prompts until the meta is rebuilt.
    with caplog.at_level(logging.WARNING):
        lost = calibrate_from_meta(_config(), edited, "observation.images.main")
    assert "has no meta/saivla.json" in caplog.text and f"saivla meta rebuild {edited}" in caplog.text
    assert lost.prompt_fields is None and lost.roi_calibration is None

    recorded, rebuilt = load_saivla_meta(original), rebuild_sim_meta(edited)
    for key in ("robot_model_id", "state_names", "fps", "camera_calibration", "tasks"):
        assert rebuilt[key] == recorded[key], key
    assert "episodes" not in rebuilt and "splits" not in rebuilt  # seeds and splits are not recoverable

    # `saivla meta rebuild` writes it (once; --force replaces); the policy then calibrates as on the original.
    command = [str(BIN / "saivla"), "meta", "rebuild", str(edited)]
    written = subprocess.run(command, capture_output=True, text=True, timeout=300, env=ENV)
    assert written.returncode == 0, written.stderr[-2000:]
    assert load_saivla_meta(edited)["camera_calibration"] == recorded["camera_calibration"]
    from_original = calibrate_from_meta(_config(), original, "observation.images.main")
    from_edited = calibrate_from_meta(_config(), edited, "observation.images.main")
    assert from_edited.prompt_fields == from_original.prompt_fields and from_original.prompt_fields
    assert from_edited.roi_calibration == from_original.roi_calibration and from_original.roi_calibration is not None
    again = subprocess.run(command, capture_output=True, text=True, timeout=300, env=ENV)
    assert again.returncode == 1 and "--force" in again.stderr
    (edited / SAIVLA_META_FILE).unlink()  # leave the copy as LeRobot wrote it


def test_a_dataset_the_sim_did_not_record_gets_no_rebuilt_meta(tmp_path):
    from tests.tiny_dataset import make_tiny_dataset

    root = tmp_path / "other"
    make_tiny_dataset(root)
    assert rebuild_sim_meta(root) is None and load_sim_meta(root) is None
    result = subprocess.run([str(BIN / "saivla"), "meta", "rebuild", str(root)], capture_output=True, text=True,
                            timeout=300, env=ENV)  # fmt: skip
    assert result.returncode == 1 and "not a dataset the sim recorded" in result.stderr


def test_the_fingerprint_follows_every_episode_and_old_caches_compare_on_totals(original_and_edited):
    original, edited = original_and_edited
    before = dataset_fingerprint(LeRobotDatasetMetadata("local/o", root=original))
    after = dataset_fingerprint(LeRobotDatasetMetadata("local/e", root=edited))
    assert before["total_episodes"] == 3 and after["total_episodes"] == 2
    differences = fingerprint_differences(before, after)
    assert any(d.startswith("episodes_sha256") for d in differences) and any("total_frames" in d for d in differences)
    assert fingerprint_differences(before, dict(before)) == []
    old_style = {key: before[key] for key in ("total_episodes", "total_frames", "fps")}  # caches before the hash
    assert fingerprint_differences(old_style, before) == []
    assert [d.split(":")[0] for d in fingerprint_differences(old_style, after)] == ["total_episodes", "total_frames"]


def _train(root: Path, cache: Path, output: Path, repo_id: str) -> subprocess.CompletedProcess:
    flags = [
        f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}" for k, v in TINY_POLICY_OVERRIDES.items()
    ]
    return subprocess.run(
        [str(BIN / "lerobot-train"), "--policy.type=saivla", "--policy.push_to_hub=false",
         f"--policy.cerebrum_cache={cache}", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
         f"--output_dir={output}", "--wandb.enable=false", "--steps=2", "--batch_size=2", "--num_workers=0",
         "--log_freq=1", "--save_checkpoint=false", *flags],
        capture_output=True, text=True, timeout=900, env=ENV,
    )  # fmt: skip


@pytest.mark.integration
def test_a_cache_built_before_the_edit_is_refused_and_a_rebuilt_one_trains(original_and_edited, tmp_path):
    original, edited = original_and_edited
    stale = tmp_path / "cache_original"
    build_cache(_config(), original, stale, repo_id=REPO_ID, variants=0, progress=False)
    assert read_manifest(stale / "manifest.json")["dataset_fingerprint"]["episodes_sha256"]

    refused = _train(edited, stale, tmp_path / "train_stale", "local/saivla_sim_tiny_edited")
    assert refused.returncode != 0
    message = refused.stdout + refused.stderr
    assert "built on another version of the dataset" in message and str(edited) in message
    assert "episodes_sha256" in message and "saivla cache build --dataset-root" in message

    fresh = tmp_path / "cache_edited"
    build_cache(_config(), edited, fresh, repo_id="local/saivla_sim_tiny_edited", variants=0,
                progress=False)  # fmt: skip
    trained = _train(edited, fresh, tmp_path / "train_fresh", "local/saivla_sim_tiny_edited")
    assert trained.returncode == 0, trained.stdout[-2000:] + trained.stderr[-3000:]
    assert "step:2" in trained.stdout + trained.stderr
