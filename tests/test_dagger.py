"""experiments/dagger.py end to end on a tiny dataset: expert takeovers from a start checkpoint aggregated into a copy
of its dataset, two fine-tunings of that checkpoint by the real `lerobot-train` (the original data vs the aggregated
data), all three evaluated by `saivla eval`, one report."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import dagger, dagger_rounds
from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


def _start_checkpoint(dataset_root: Path, directory: Path, optimizer_step: int) -> Path:
    """A CPU-preset saivla checkpoint for the dataset (untrained, as if ``optimizer_step`` steps had been taken)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_saivla import SaiVLAConfig
    from tests.tiny_models import save_checkpoint

    preset = json.loads((REPO / "configs" / "policy" / "saivla_cpu.json").read_text())["policy"]
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in preset.items() if k != "type"}
    config = SaiVLAConfig(**fields)
    save_checkpoint(config, LeRobotDatasetMetadata("local/saivla_sim_tiny", root=dataset_root), directory)
    from safetensors.torch import load_file, save_file

    weights = load_file(directory / "model.safetensors")
    weights["optimizer_step"].fill_(optimizer_step)
    save_file(weights, directory / "model.safetensors")
    return directory


def test_ratio_is_dagger_over_control_per_suite():
    rows = [{"suite": s, "arm": arm, "closest_approach_median": {"mean": value}}
            for s, values in (("a", (0.3, 0.2, 0.1)), ("b", (0.3, 0.1, 0.3)))
            for arm, value in zip(dagger.ARMS, values, strict=True)]  # fmt: skip
    assert dagger.ratios(rows) == pytest.approx({"a": 0.5, "b": 3.0})


def test_ratio_is_empty_without_a_control_arm():
    rows = [{"suite": "a", "arm": arm, "closest_approach_median": {"mean": 0.2}} for arm in ("start", "dagger")]
    assert dagger.ratios(rows) == {}


def test_arms_without_dagger_are_refused(tmp_path):
    command = [sys.executable, "-m", "experiments.dagger", "--dataset-root", str(tmp_path), "--policy-path",
               str(tmp_path), "--work-dir", str(tmp_path / "work"), "--arms", "control"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, env=ENV, cwd=REPO)
    assert result.returncode == 2 and "--arms must include dagger" in result.stderr
    assert not (tmp_path / "work").exists()  # refused before anything was made


def _round_report(closest: dict[str, float], takeovers: int, cpu_s: float, start: str, dagger_path: str) -> dict:
    stats = lambda mean: {"mean": mean, "std": 0.0, "n": 2}  # noqa: E731
    rows = [{"suite": "move_by_distance", "arm": arm, "success": stats(0.0), "closest_approach_median": stats(value),
             "object_moved_median": stats(0.0), "jitter": stats(0.01)} for arm, value in closest.items()]  # fmt: skip
    training = {arm: {"cpu_s": cpu_s} for arm in closest if arm != "start"}
    generator = {"attempts": 450, "failures": 2, "takeover": {"policy_steps": [20, 300]}}
    return {"rows": rows, "training": training, "takeover_episodes": takeovers, "takeover_generation_wall_s": 600.0,
            "generator": generator, "checkpoints": {"start": start, "dagger": dagger_path}}  # fmt: skip


def test_rounds_chain_counts_takeovers_and_fine_tuning_cumulatively():
    first = _round_report({"start": 0.34, "control": 0.29, "dagger": 0.11}, 150, 1800, "/r0", "/r1")
    second = _round_report({"start": 0.11, "dagger": 0.05}, 150, 1200, "/r1", "/r2")  # no control this round
    rows = {(r["round"], r["arm"]): r for r in dagger_rounds.round_rows([first, second])}
    assert sorted(rows) == [(0, "start"), (1, "control"), (1, "dagger"), (2, "dagger")]
    assert [rows[k]["takeovers"] for k in sorted(rows)] == [0, 0, 150, 300]
    assert [rows[k]["fine_tune_cpu_min"] for k in sorted(rows)] == [0, 30, 30, 50]
    assert rows[2, "dagger"]["closest_approach_median"]["mean"] == 0.05
    assert dagger_rounds.check_chain([first, second]) == []
    assert dagger_rounds.round_summaries([first])[0] == (
        "- round 1: 150 takeovers (policy steps 20–300, generation 10 min wall); the aggregate's 450 attempts so far "
        "had 2 expert failures"
    )
    # Round 2's start is round 1's dagger checkpoint on the same seeds: 0.11 both times.
    assert dagger_rounds.start_consistency([first, second]) == [
        "- round 2's start vs round 1's dagger arm (same checkpoint and seeds): identical"
    ]
    drifted = _round_report({"start": 0.12, "dagger": 0.05}, 150, 1200, "/r1", "/r2")
    assert dagger_rounds.start_consistency([first, drifted])[0].endswith(
        "differs in move_by_distance closest_approach_median"
    )
    broken = _round_report({"start": 0.2, "dagger": 0.1}, 150, 1200, "/elsewhere", "/r2")
    assert dagger_rounds.check_chain([first, broken]) == ["round 2 starts from /elsewhere, not round 1's dagger /r1"]
    with pytest.raises(ValueError, match="expected 'start' and 'dagger'"):
        dagger_rounds.round_rows([_round_report({"start": 0.3, "control": 0.2}, 0, 60, "/a", "/b")])


@pytest.mark.integration
def test_dagger_aggregates_takeovers_fine_tunes_both_arms_and_reports(tmp_path):
    from lerobot_saivla.utils.dataset import load_saivla_meta

    root, work, results = tmp_path / "dataset", tmp_path / "work", tmp_path / "results"
    generate_dataset(GeneratorConfig(root=root, repo_id="local/saivla_sim_tiny", tasks={"move_by_distance": [1]},
                                     episodes_per_task=1, image_size=(32, 32), video=False))  # fmt: skip
    start = _start_checkpoint(root, tmp_path / "start", optimizer_step=100)
    command = [sys.executable, "-m", "experiments.dagger", "--dataset-root", str(root), "--repo-id",
               "local/saivla_sim_tiny", "--policy-path", str(start), "--work-dir", str(work), "--tasks",
               "move_by_distance:1", "--takeover-episodes", "1", "--takeover-steps", "3", "3", "--budget-cpu-min", "30",
               "--max-steps", "2", "--save-freq", "1", "--batch-size", "2", "--fine-tune-override",
               "temperature_anneal_steps=7", "--runs", "1", "--episodes", "1", "--eval-batch-size", "1",
               "--episode-length", "4", "--name", "tiny_dagger", "--output-dir", str(results)]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=1500, env=ENV, cwd=REPO)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]

    meta = load_saivla_meta(work / "dataset")  # the copy: the plain episode + one takeover from the start checkpoint
    assert [e.get("takeover", {}).get("policy_steps") for e in meta["episodes"]] == [None, 3]
    assert meta["episodes"][1]["takeover"]["policy_path"] == str(start) and meta["episodes"][1]["success"]
    assert len(load_saivla_meta(root)["episodes"]) == 1  # the original is untouched
    for arm, dataset in (("control", root), ("dagger", work / "dataset")):
        saved = work / arm / "train" / "saivla_seed1000" / "checkpoints" / "last" / "pretrained_model"
        train_config = json.loads((saved / "train_config.json").read_text())
        assert Path(train_config["dataset"]["root"]) == dataset
        assert Path(train_config["policy"]["pretrained_path"]) == start  # fine-tuned from the start checkpoint
        from safetensors.torch import load_file

        assert int(load_file(saved / "model.safetensors")["optimizer_step"]) == 102  # its weights: 100 + 2 steps
    report = json.loads((results / "tiny_dagger.json").read_text())
    assert [row["arm"] for row in report["rows"]] == list(dagger.ARMS)
    assert all(row["closest_approach_median"]["n"] == 1 for row in report["rows"])
    assert set(report["closest_approach_ratio"]) == {"move_by_distance"} and report["takeover_episodes"] == 1
    assert report["checkpoints"]["start"] == str(start) and Path(report["checkpoints"]["dagger"]).is_dir()
    assert report["takeover_generation_wall_s"] > 0  # the aggregate's generation time beyond the base dataset's
    assert "| move_by_distance | dagger |" in (results / "tiny_dagger.md").read_text()
    assert (results / "tiny_dagger.png").stat().st_size > 0

    # Rerun: the copy, both fine-tunings and the evaluations are done, so nothing runs again.
    states = {arm: (work / arm / "state.json").read_text() for arm in ("control", "dagger")}
    again = subprocess.run(command, capture_output=True, text=True, timeout=900, env=ENV, cwd=REPO)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert {arm: (work / arm / "state.json").read_text() for arm in ("control", "dagger")} == states
    assert len(load_saivla_meta(work / "dataset")["episodes"]) == 2


def test_takeovers_are_recorded_as_the_base_dataset_was(tmp_path):
    """An end-effector base with the object's pose (R1's data): the aggregate command records the takeovers in that
    mode, with the pose and the base's storage, so `saivla generate --resume` accepts it; evaluation at its size."""
    import argparse

    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from lerobot_saivla import SaiVLAConfig
    from lerobot_saivla.utils.dataset import load_saivla_meta
    from tests.tiny_models import TINY_POLICY_OVERRIDES, save_checkpoint

    root = tmp_path / "base"
    generate_dataset(GeneratorConfig(root=root, repo_id="local/saivla_ee_tiny", tasks={"put_in_pot": [0]},
                                     episodes_per_task=1, image_size=(16, 16), video=False, environment_state=True,
                                     action_mode="end_effector"))  # fmt: skip
    meta = LeRobotDatasetMetadata("local/saivla_ee_tiny", root=root)
    start = save_checkpoint(SaiVLAConfig(**TINY_POLICY_OVERRIDES), meta, tmp_path / "start", seed=3)
    args = argparse.Namespace(dataset_root=root, aggregate_root=tmp_path / "aggregate", repo_id="local/saivla_ee_tiny",
                              tasks=["put_in_pot:0"], takeover_episodes=2, workers=1, policy_path=start,
                              takeover_steps=(5, 5), work_dir=tmp_path / "work", runs=1, episodes=1,
                              eval_batch_size=1, episode_length=None, variant="saivla_fast", seed=1000)  # fmt: skip
    command = dagger.aggregate_command(args)
    assert command[command.index("--action-mode") + 1] == "end_effector"
    assert "--environment-state" in command and "--no-video" in command
    assert command[command.index("--image-size") + 1 : command.index("--image-size") + 3] == ["16", "16"]
    evaluation = dagger.eval_command(args, "dagger")
    assert evaluation[evaluation.index("--image-size") + 1 :][:2] == ["16", "16"]
    assert "saivla_fast_seed1000" in evaluation[evaluation.index("--policy-path") + 1]

    dagger.build_aggregate(args)  # the real generator, resuming the copy with those flags
    episodes = load_saivla_meta(args.aggregate_root)["episodes"]
    assert [e.get("takeover", {}).get("policy_steps") for e in episodes] == [None, 5, 5]
    aggregate = LeRobotDataset("local/saivla_ee_tiny", root=args.aggregate_root)
    assert aggregate.num_episodes == 3 and aggregate.meta.features["action"]["shape"] == (14,)
    assert "observation.environment_state" in aggregate.meta.features
