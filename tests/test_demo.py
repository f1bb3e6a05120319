"""`saivla demo --quick` end to end (data → Stage-A cache → lerobot-train → evaluation → report), as CI runs it:
every artifact exists and parses, and a rerun resumes (skips every finished stage)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import pytest

from lerobot_saivla.demo import STAGES, DemoConfig, train_command
from tests.checkpoint_tree import checkpoint_tree

pytestmark = pytest.mark.integration

SAIVLA = str(Path(sys.executable).parent / "saivla")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "WANDB_MODE": "disabled"}


def test_quick_demo_writes_every_artifact_and_resumes(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from rerun.experimental import RrdReader

    from lerobot_saivla.cache.validate import validate_cache
    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    output = tmp_path / "demo"
    command = [SAIVLA, "demo", "--quick", "--output-dir", str(output)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=900, env=ENV)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for stage in STAGES:
        assert f"[{stage}]" in result.stdout  # progress of every stage
    assert "step 20/20  loss" in result.stdout

    report = json.loads((output / "report.json").read_text())
    assert (
        report["command"].startswith("saivla demo --quick")
        and report["profile"] == "quick"
        and set(report["stages"]) == {"data", "cache", "train", "eval", "pretrained"}
    )
    assert report["stages"]["data"]["episodes"] == 2 and report["stages"]["cache"]["calls"] > 0
    assert [step for step, _ in report["train_loss"]] == [5, 10, 15, 20]
    assert all(loss == loss and loss > 0 for _, loss in report["train_loss"])  # finite, positive CE
    task = report["tasks"]["put_in_pot/0"]
    assert task["success"]["n"] == 1 and 0.0 <= task["success"]["mean"] <= 1.0
    assert report["compute"]["flops_cere_per_fwd"] > 0 and report["compute"]["latency"]["cerebrum"]["calls"] > 0
    pretrained = report["stages"]["pretrained"]  # the shipped checkpoint on one unseen seed of put_in_pot 0
    assert pretrained["episodes"] == 1 and pretrained["seeds"] == [0] and pretrained["image_size"] == [64, 64]
    assert pretrained["tasks"] == {"put_in_pot/0": {"episodes": 1, "successes": pretrained["successes"]}}
    assert json.loads(Path(report["artifacts"]["pretrained"]).read_text())["tasks"]["put_in_pot/0"]
    if pretrained["successes"]:
        assert matplotlib.image.imread(report["artifacts"]["first_success"]).ndim == 3
    else:
        assert pretrained["first_success"] is None and report["artifacts"]["first_success"] is None
    markdown = (output / "report.md").read_text()
    assert "## The shipped pretrained checkpoint" in markdown
    assert f"**{pretrained['successes']} of 1 episodes succeeded**" in markdown
    assert (
        "| put_in_pot/0 |" in markdown and "lerobot-train --config_path=" in markdown and "random weights" in markdown
    )

    artifacts = report["artifacts"]
    for png in [artifacts["train_loss_png"], *artifacts["eval_pngs"]]:
        assert matplotlib.image.imread(png).ndim == 3, png
    dataset = LeRobotDataset("local/saivla_demo", root=artifacts["dataset"])
    assert dataset.meta.total_episodes == 2 and dataset.meta.features["observation.state"]["shape"] == (14,)
    saivla_meta = json.loads((Path(artifacts["dataset"]) / "meta" / "saivla.json").read_text())
    assert saivla_meta["action_mode"] == "end_effector"  # the shipped checkpoint's mode
    assert validate_cache(artifacts["cache"]) == []
    policy = SaiVLAPolicy.from_pretrained(artifacts["checkpoint"])
    assert policy.config.cerebrum_cache == artifacts["cache"] and int(policy.optimizer_step) == 20
    entities = set(RrdReader(artifacts["rerun"]).store().schema().entity_paths())
    assert any(path.endswith("/main") for path in entities) and any("/events/cerebrum" in p for p in entities)

    again = subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV)
    assert again.returncode == 0, again.stderr[-3000:]
    assert all(f"[{stage}] done earlier" in again.stdout for stage in ("data", "cache", "train", "eval", "pretrained"))
    other = subprocess.run([*command, "--steps", "40"], capture_output=True, text=True, timeout=600, env=ENV)
    assert other.returncode == 2 and "other settings" in other.stderr  # never mixes two runs in one folder


def test_an_interrupted_training_resumes_from_its_last_checkpoint(tmp_path):
    config = DemoConfig.quick_profile(tmp_path)
    fresh = train_command(config)
    assert fresh[1].startswith("--config_path=") and fresh[1].endswith("policy/saivla_cpu_fast.json")  # fast preset
    assert "--policy.cerebrum_cache=" + str(config.cache_dir) in fresh
    checkpoint_tree(config.train_dir, [75], last=None)
    (config.train_dir / "checkpoints" / "000075" / "training_state" / "training_step.json").unlink()
    assert train_command(config) == fresh  # killed during its first save: nothing to resume, starts over
    checkpoint_tree(config.train_dir, [150], last=None)  # killed between LeRobot's unlink and symlink of `last`
    resumed = config.train_dir / "checkpoints" / "000150" / "pretrained_model" / "train_config.json"
    assert train_command(config)[1:] == [f"--config_path={resumed}", "--resume=true"]


def test_the_report_shows_the_pretrained_checkpoints_first_success_or_says_none(tmp_path):
    from lerobot_saivla.demo import _pretrained_lines, shipped_checkpoint

    config = DemoConfig(output_dir=tmp_path)
    stage = {"checkpoint": shipped_checkpoint(), "seeds": [0, 1, 2], "image_size": [64, 64], "episodes": 6,
             "successes": 1, "tasks": {"put_in_pot/0": {"episodes": 3, "successes": 1},
                                       "put_in_pot/1": {"episodes": 3, "successes": 0}},
             "first_success": {"task": "put_in_pot/0", "seed": 2, "steps": 301,
                               "strip": str(tmp_path / "pretrained" / "first_success.png"),
                               "rerun": str(tmp_path / "pretrained" / "first_success.rrd")}}  # fmt: skip
    text = "\n".join(_pretrained_lines(config, stage))
    assert "## The shipped pretrained checkpoint" in text and "**1 of 6 episodes succeeded**" in text
    assert "| put_in_pot/0 | 1 / 3 |" in text and "| put_in_pot/1 | 0 / 3 |" in text
    assert "![first success](pretrained/first_success.png)" in text and "`rerun pretrained/first_success.rrd`" in text
    none = "\n".join(_pretrained_lines(config, {**stage, "successes": 0, "first_success": None}))
    assert "None of these episodes succeeded" in none and "![first success]" not in none
    other = "\n".join(_pretrained_lines(config, {**stage, "checkpoint": "someone/other"}))
    assert "## The pretrained checkpoint" in other and "`someone/other`" in other
    skipped = "\n".join(_pretrained_lines(config, {"skipped": True}))
    assert "Not evaluated" in skipped
