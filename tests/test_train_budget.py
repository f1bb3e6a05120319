"""benchmarks/train_budget.py end to end on a tiny dataset: the Stage-A cache, saivla and ACT trained by the real
`lerobot-train`, both evaluated by `saivla eval` (saivla with an inference override) and one report."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.tiny_dataset import make_sim_dataset

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


def test_train_budget_trains_evaluates_and_reports_saivla_and_act(tmp_path):
    root, work, results = tmp_path / "dataset", tmp_path / "work", tmp_path / "results"
    make_sim_dataset(root, suite="move_by_distance", task_id=1, num_episodes=1, episode_length=24)
    command = [sys.executable, str(REPO / "benchmarks" / "train_budget.py"), "--dataset-root", str(root),
               "--repo-id", "local/saivla_sim_tiny", "--work-dir", str(work), "--variants", "saivla", "act",
               "--budget-cpu-min", "30", "--max-steps", "2", "--save-freq", "1", "--batch-size", "2",
               "--tasks", "move_by_distance:1", "--runs", "1", "--episodes", "1", "--eval-batch-size", "1",
               "--episode-length", "4", "--saivla-eval-override", "reanchor_steps=0", "--name", "tiny",
               "--output-dir", str(results)]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=1200, env=ENV)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]

    state = json.loads((work / "state.json").read_text())
    assert state["cache"] is not None and (work / "cache").is_dir()
    for name in ("saivla_seed1000", "act_seed1000"):  # each reached --max-steps: trained, last checkpoint found
        run = state["runs"][name]
        assert run["trained"] and run["checkpoint_step"] == 2 and run["cpu_s"] > 0 and run["launches"] == 1
    overrides = {name: json.loads((work / "eval" / name / "results.json").read_text())["policy_overrides"]
                 for name in ("saivla_seed1000", "act_seed1000")}  # fmt: skip
    assert overrides == {"saivla_seed1000": {"reanchor_steps": 0}, "act_seed1000": {}}  # the override is saivla's
    report = json.loads((results / "tiny.json").read_text())
    assert [(row["task"], row["variant"]) for row in report["rows"]] == [
        ("move_by_distance/1", "saivla"),
        ("move_by_distance/1", "act"),
    ]
    assert all(row["success"]["n"] == 1 and row["train_steps"] == [2] for row in report["rows"])
    assert "reanchor_steps=0" in (results / "tiny.md").read_text()

    # Rerun: every run is trained and every episode evaluated, so nothing runs again; the reports are rewritten with
    # the FLOPs and latency measured the first time (nothing is measured now).
    compute = json.loads((work / "eval" / "saivla_seed1000" / "results.json").read_text())["compute"]
    again = subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert json.loads((work / "state.json").read_text())["runs"] == state["runs"]
    rewritten = json.loads((work / "eval" / "saivla_seed1000" / "results.json").read_text())
    assert rewritten["compute"] == compute and rewritten["compute"]["C_flops_per_s"] > 0
