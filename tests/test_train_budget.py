"""experiments/train_budget.py end to end on a tiny dataset: the Stage-A cache, saivla and ACT trained by the real
`lerobot-train`, both evaluated by `saivla eval` (saivla with an inference override) and one report."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import train_budget
from tests.checkpoint_tree import checkpoint_tree
from tests.tiny_dataset import make_sim_dataset

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


def test_pruning_keeps_the_last_checkpoint_and_the_first_after_each_cpu_mark(tmp_path):
    checkpoint_tree(tmp_path, [50, 100, 150, 200, 250, 300], last=300)
    cpu = {"50": 40.0, "100": 80.0, "150": 125.0, "200": 170.0, "250": 240.0, "300": 280.0}
    deleted = train_budget.prune_checkpoints(tmp_path, cpu, keep_every_s=120.0)
    # marks 0, 120, 240 s → 50, 150, 250 kept (model only); 300 is the last (resumable: its optimizer state stays)
    assert deleted == [100, 200]
    folders = train_budget._checkpoints(tmp_path)
    assert sorted(folders) == [50, 150, 250, 300]
    assert [(folders[s] / "training_state").exists() for s in (50, 150, 250, 300)] == [False, False, False, True]
    assert all((folders[s] / "pretrained_model" / "config.json").is_file() for s in folders)

    # A checkpoint without a recorded CPU time (saved before the driver recorded them) is left alone.
    checkpoint_tree(tmp_path / "old", [50, 100], last=100)
    assert train_budget.prune_checkpoints(tmp_path / "old", {"100": 90.0}, keep_every_s=0) == []
    assert sorted(train_budget._checkpoints(tmp_path / "old")) == [50, 100]


def test_learning_curve_points_use_recorded_cpu_and_estimate_older_checkpoints(tmp_path):
    checkpoint_tree(tmp_path, [50, 100, 150, 200], last=200)
    record = {"cpu_s": 400.0, "checkpoint_step": 200, "checkpoint_cpu_s": {"150": 330.0, "200": 400.0}}
    points = train_budget.curve_points(tmp_path, record, every_s=150.0)
    # 50 and 100 estimated from the step (2 CPU-s per step); marks 0, 150, 300 s → 50, 100, 150; and the last one
    assert points == [
        {"step": 50, "cpu_s": 100.0, "estimated": True},
        {"step": 100, "cpu_s": 200.0, "estimated": True},
        {"step": 150, "cpu_s": 330.0, "estimated": False},
        {"step": 200, "cpu_s": 400.0, "estimated": False},
    ]


def test_curve_steps_pick_exactly_the_equal_sample_checkpoints(tmp_path):
    checkpoint_tree(tmp_path, [50, 100, 150, 200], last=200)
    record = {"cpu_s": 400.0, "checkpoint_step": 200, "checkpoint_cpu_s": {"150": 330.0, "200": 400.0}}
    points = train_budget.curve_points(tmp_path, record, every_s=150.0, steps=[100, 150])
    # neither the first checkpoint after CPU 0 nor the last one: the screening's steps only
    assert points == [
        {"step": 100, "cpu_s": 200.0, "estimated": True},
        {"step": 150, "cpu_s": 330.0, "estimated": False},
    ]
    with pytest.raises(ValueError, match=r"--curve-steps \[120\] have no checkpoint"):
        train_budget.curve_points(tmp_path, record, every_s=150.0, steps=[100, 120])


def test_a_raised_budget_continues_a_trained_run_and_keeps_its_earlier_evaluation(tmp_path):
    record = {"variant": "act", "seed": 1000, "cpu_s": 600.0, "trained": True, "checkpoint_step": 300}
    (tmp_path / "eval" / "act_seed1000").mkdir(parents=True)
    assert not train_budget.needs_training(dict(record), budget_s=600.0, work_dir=tmp_path)
    assert not train_budget.needs_training({**record, "reached_max_steps": True}, budget_s=1200.0, work_dir=tmp_path)
    assert (tmp_path / "eval" / "act_seed1000").is_dir()  # nothing moved while the run is done

    raised = dict(record)
    assert train_budget.needs_training(raised, budget_s=1200.0, work_dir=tmp_path)
    assert not raised["trained"]
    assert not (tmp_path / "eval" / "act_seed1000").exists() and (tmp_path / "eval" / "act_seed1000@300").is_dir()
    assert train_budget.needs_training(None, budget_s=1200.0, work_dir=tmp_path)


def test_a_run_past_its_budget_trains_on_to_its_next_checkpoint_within_the_grace():
    grace = argparse.Namespace(budget_grace_cpu_min=15.0)
    # Budget 600 CPU-s reached with checkpoint 1500 saved: no new checkpoint yet, within the grace → keep training.
    assert not train_budget.budget_stop_now(grace, cpu_s=700.0, budget_s=600.0, step_at_budget=1500, step=1500)
    # Checkpoint 1750 appeared after the budget: stop now (its steps are saved, none is thrown away).
    assert train_budget.budget_stop_now(grace, cpu_s=900.0, budget_s=600.0, step_at_budget=1500, step=1750)
    # A first checkpoint after a budget reached before any save also stops it.
    assert train_budget.budget_stop_now(grace, cpu_s=650.0, budget_s=600.0, step_at_budget=None, step=250)
    # No checkpoint within 15 CPU-minutes past the budget: stop at the grace's end.
    assert train_budget.budget_stop_now(grace, cpu_s=600.0 + 900.0, budget_s=600.0, step_at_budget=1500, step=1500)
    # Grace 0: stop at the budget, as before.
    exact = argparse.Namespace(budget_grace_cpu_min=0.0)
    assert train_budget.budget_stop_now(exact, cpu_s=600.0, budget_s=600.0, step_at_budget=1500, step=1500)


def test_the_report_quotes_the_evaluated_checkpoints_own_cpu():
    record = {"cpu_s": 3001.0, "checkpoint_step": 1500, "checkpoint_cpu_s": {"1000": 1359.45, "1500": 2145.76}}
    assert train_budget._checkpoint_cpu_min(record) == "36"
    assert train_budget._checkpoint_cpu_min({"cpu_s": 10.0, "checkpoint_step": 5}) == "?"  # saved before recording


def test_training_overrides_must_be_name_value_pairs():
    assert train_budget._pairs(["scheduler_decay_steps=20000", "a=b=c"]) == [("scheduler_decay_steps", "20000"),
                                                                            ("a", "b=c")]  # fmt: skip
    with pytest.raises(SystemExit, match="NAME=VALUE"):
        train_budget._pairs(["scheduler_decay_steps"])


@pytest.mark.integration
def test_train_budget_trains_evaluates_and_reports_saivla_and_act(tmp_path):
    root, work, results = tmp_path / "dataset", tmp_path / "work", tmp_path / "results"
    make_sim_dataset(root, suite="move_by_distance", task_id=1, num_episodes=1, episode_length=24)
    command = [sys.executable, "-m", "experiments.train_budget", "--dataset-root", str(root),
               "--repo-id", "local/saivla_sim_tiny", "--work-dir", str(work), "--variants", "saivla", "act",
               "--budget-cpu-min", "30", "--max-steps", "2", "--save-freq", "1", "--batch-size", "2",
               "--tasks", "move_by_distance:1", "--runs", "1", "--episodes", "1", "--eval-batch-size", "1",
               "--episode-length", "4", "--saivla-eval-override", "reanchor_steps=0", "--name", "tiny",
               "--saivla-train-override", "temperature_anneal_steps=7",
               "--output-dir", str(results)]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=1200, env=ENV, cwd=REPO)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]

    state = json.loads((work / "state.json").read_text())
    assert state["cache"] is not None and (work / "cache").is_dir()
    for name in ("saivla_seed1000", "act_seed1000"):  # each reached --max-steps: trained, last checkpoint found
        run = state["runs"][name]
        assert run["trained"] and run["checkpoint_step"] == 2 and run["cpu_s"] > 0 and run["launches"] == 1
        assert run["reached_max_steps"] and "2" in run["checkpoint_cpu_s"]
    saved = json.loads((work / "train" / "saivla_seed1000" / "checkpoints" / "last" / "pretrained_model" /
                        "config.json").read_text())  # fmt: skip
    assert saved["temperature_anneal_steps"] == 7  # the training override reached saivla's first launch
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
    # Progress short of success pooled like the other metrics: one value per (seed, run), in cm in the table.
    assert all(row["closest_approach_median"]["n"] == 1 and row["closest_approach_median"]["mean"] > 0
               for row in report["rows"])  # fmt: skip
    progress = (results / "tiny.md").read_text().split("Progress short of success")[1]
    assert "| move_by_distance/1 | saivla | " in progress and "| move_by_distance/1 | act | " in progress

    # Rerun: every run is trained and every episode evaluated, so nothing runs again; the reports are rewritten with
    # the FLOPs and latency measured the first time (nothing is measured now).
    compute = json.loads((work / "eval" / "saivla_seed1000" / "results.json").read_text())["compute"]
    again = subprocess.run(command, capture_output=True, text=True, timeout=600, env=ENV, cwd=REPO)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert json.loads((work / "state.json").read_text())["runs"] == state["runs"]
    rewritten = json.loads((work / "eval" / "saivla_seed1000" / "results.json").read_text())
    assert rewritten["compute"] == compute and rewritten["compute"]["C_flops_per_s"] > 0

    # The learning curve: both checkpoints of each run (the first after CPU mark 0 and the last) evaluated cheaply.
    curve = subprocess.run(
        [*command, "--stages", "curve"], capture_output=True, text=True, timeout=900, env=ENV, cwd=REPO
    )
    assert curve.returncode == 0, curve.stdout[-3000:] + curve.stderr[-3000:]
    rows = json.loads((results / "tiny_curve.json").read_text())["rows"]
    assert sorted((row["variant"], row["step"]) for row in rows) == [
        ("act", 1),
        ("act", 2),
        ("saivla", 1),
        ("saivla", 2),
    ]
    assert all(row["suite"] == "move_by_distance" and row["success"]["n"] == 1 for row in rows)
    assert all(row["closest_approach_median"]["n"] == 1 and row["closest_approach_median"]["mean"] > 0 for row in rows)
    assert all(row["cpu_min"] > 0 for row in rows) and (results / "tiny_curve.png").stat().st_size > 0
    assert "| move_by_distance | saivla | 1000 | 2 |" in (results / "tiny_curve.md").read_text()

    # The same saivla checkpoints under another decoding (--eval-tag), on one plot with the first curve's rows.
    untagged = (work / "eval_curve" / "saivla_seed1000" / "2" / "results.json").read_text()
    tagged = [*command[: command.index("--variants") + 1], "saivla", *command[command.index("--budget-cpu-min") :]]
    tagged[tagged.index("reanchor_steps=0")] = "decoding=sigma_delta"
    tagged[tagged.index("tiny")] = "tiny_sd"
    tagged += ["--stages", "curve", "--eval-tag", "sd", "--curve-include", str(results / "tiny_curve.json"),
               "--curve-include-variants", "act"]  # fmt: skip
    curve = subprocess.run(tagged, capture_output=True, text=True, timeout=900, env=ENV, cwd=REPO)
    assert curve.returncode == 0, curve.stdout[-3000:] + curve.stderr[-3000:]
    report = json.loads((results / "tiny_sd_curve.json").read_text())
    assert sorted((row["variant"], row["step"]) for row in report["rows"]) == [("saivla@sd", 1), ("saivla@sd", 2)]
    assert sorted((row["variant"], row["step"]) for row in report["included_rows"]) == [
        ("act (tiny)", 1),
        ("act (tiny)", 2),
    ]  # only the variants asked for
    sigma_delta = json.loads((work / "eval_curve@sd" / "saivla_seed1000" / "2" / "results.json").read_text())
    assert sigma_delta["policy_overrides"] == {"decoding": "sigma_delta"}
    assert (work / "eval_curve" / "saivla_seed1000" / "2" / "results.json").read_text() == untagged  # untouched
    table = (results / "tiny_sd_curve.md").read_text()
    assert (
        "| move_by_distance | saivla@sd | 1000 | 2 |" in table
        and "| move_by_distance | act (tiny) | 1000 | 2 |" in table
    )


def test_a_stopped_runs_curve_ends_at_its_latest_checkpoint(tmp_path):
    # SIGTERM stops a run before its budget: no checkpoint_step is recorded, its latest checkpoint is its last point.
    for step in (50, 600, 1200, 1550):
        (tmp_path / "checkpoints" / f"{step:06d}" / "pretrained_model").mkdir(parents=True)
        (tmp_path / "checkpoints" / f"{step:06d}" / "pretrained_model" / "config.json").write_text("{}")
    record = {"cpu_s": 3114.0, "trained": False,
              "checkpoint_cpu_s": {"50": 120.0, "600": 1260.0, "1200": 2460.0, "1550": 3114.0}}  # fmt: skip
    points = train_budget.curve_points(tmp_path, record, 1200.0)
    assert [point["step"] for point in points] == [50, 600, 1200, 1550]
    assert points[-1]["cpu_s"] == 3114.0 and not points[-1]["estimated"]


def test_sigterm_stops_the_training_at_a_checkpoint_and_the_driver_before_its_evaluation(tmp_path):
    import signal
    import time

    root, work = tmp_path / "dataset", tmp_path / "work"
    make_sim_dataset(root, suite="move_by_distance", task_id=1, num_episodes=1, episode_length=24)
    command = [sys.executable, "-m", "experiments.train_budget", "--dataset-root", str(root),
               "--repo-id", "local/saivla_sim_tiny", "--work-dir", str(work), "--variants", "act",
               "--budget-cpu-min", "30", "--max-steps", "100000", "--save-freq", "2", "--batch-size", "2",
               "--tasks", "move_by_distance:1", "--runs", "1", "--episodes", "1", "--name", "stop",
               "--output-dir", str(tmp_path / "results")]  # fmt: skip
    driver = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, cwd=REPO)
    last = work / "train" / "act_seed1000" / "checkpoints" / "last"
    deadline = time.monotonic() + 600
    while not last.exists() and time.monotonic() < deadline and driver.poll() is None:
        time.sleep(1)
    assert last.exists(), "no checkpoint within 10 minutes"
    driver.send_signal(signal.SIGTERM)
    output, _ = driver.communicate(timeout=600)
    assert driver.returncode == 0, output[-3000:]
    assert "stopped; rerun the same command to resume" in output and "[eval]" not in output
    run = json.loads((work / "state.json").read_text())["runs"]["act_seed1000"]
    assert not run["trained"] and run["checkpoint_cpu_s"]  # resumable, its checkpoints' CPU recorded
    assert not (work / "eval").exists()
