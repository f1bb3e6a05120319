"""Question: does one DAgger iteration with the scripted expert as the labeller (expert takeovers from the policy's own
closed-loop states) close the closed-loop gap that behaviour cloning leaves, against the same fine-tuning budget on the
data without them?

Result: one round helps a lot on move_by_distance (closest approach 11.2 vs 29.3 cm for the control, dagger / control
0.38; the first `saivla` policy that touches the cube), less on put_in_pot (27.8 vs 35.5 cm), success 0 %
(`saivla_dagger.md`). Later rounds are within the noise (`saivla_dagger2.md`, `saivla_dagger3.md`,
`saivla_dagger_continue.md`); round 2's control (more training on round 1's aggregate) gave the first success, 1 of
150 move_by_distance episodes at the full protocol (`saivla_dagger2_control_eval.md`). All in experiments/results/.

    python -m experiments.dagger --dataset-root $RUNS/standard_256 --repo-id local/saivla_standard \
        --policy-path $RUNS/start_2050_sd --work-dir $RUNS/dagger --aggregate-root $RUNS/dagger_256 \
        --takeover-episodes 25 --takeover-steps 20 200 --budget-cpu-min 30 --fine-tune-override optimizer_lr=1e-4 \
        scheduler_warmup_steps=50 scheduler_decay_steps=1000 temperature_anneal_steps=2200 --runs 2 --episodes 5

(each round's exact command is in its report). One DAgger iteration against the same fine-tuning budget on the
original data (README: "Why neither policy reaches the cube").

Stages (each resumable; rerunning skips what is done):

1. ``aggregate``: copy ``--dataset-root`` to ``--aggregate-root`` and add ``--takeover-episodes`` per task of expert
   takeovers from ``--policy-path`` (`saivla generate --takeover-policy`: the policy drives for ``--takeover-steps``,
   unrecorded, then the expert's recovery is recorded). Pushes recorded in the base dataset's meta are repeated.
2. ``train``: two fine-tunings from ``--policy-path`` with the same seed, settings and CPU budget
   (`experiments.train_budget`, ``pretrained_path=<policy-path>`` plus ``--fine-tune-override``): ``control`` on the
   original dataset, ``dagger`` on the aggregated one, side by side (one core each). The start checkpoint must have
   the architecture of ``--variant`` (train_budget's ``saivla``, the CPU preset, by default): its weights are loaded
   into that model. Takeovers are recorded as the base dataset was (image size, video, action mode, environment
   state), and the checkpoints are evaluated at its image size.
3. ``eval``: the starting checkpoint and both fine-tunings through `saivla eval` with the same seeds.
4. ``report``: ``<name>.{json,md,png}``: per suite success, closest hand–object approach, object moved and
   jitter, the DAgger / control ratio of the closest approach, and what each arm cost (fine-tuning CPU-minutes; the
   takeover episodes' generation wall time).

Round k + 1: ``--dataset-root`` = round k's aggregate, ``--policy-path`` = round k's dagger checkpoint
(``<work-dir>/dagger/train/<variant>_seed<seed>/checkpoints/last/pretrained_model``); ``--arms dagger`` skips the
control fine-tuning. `experiments.dagger_rounds` puts a chain of rounds' reports in one table and plot.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from benchmarks.report import BIN, EXPERIMENT_RESULTS, command_line, write_report
from experiments.side_by_side import pooled
from experiments.train_budget import run_all
from lerobot_saivla.utils.io import atomic_savefig

os.environ.setdefault("MUJOCO_GL", "egl")
ARMS = ("start", "control", "dagger")  # the starting checkpoint, fine-tuned on the original / aggregated data
FINE_TUNED = ARMS[1:]
COLORS = {"start": "0.6", "control": "C0", "dagger": "C1"}
METRICS = ("success", "closest_approach_median", "object_moved_median", "position_error_median", "jitter")


def aggregate_command(args) -> list[str]:
    """`saivla generate` adding the takeover episodes to the copy (the base's pushes repeated, if any)."""
    from lerobot_saivla.utils.dataset import load_saivla_meta

    base = load_saivla_meta(args.dataset_root)
    features = dataset_features(args.dataset_root)
    command = [str(BIN / "saivla"), "generate", "--root", str(args.aggregate_root), "--repo-id", args.repo_id,
               "--resume", "--tasks", *(f"{spec}@{args.takeover_episodes}" for spec in args.tasks),
               "--image-size", *map(str, image_size_of(features)), "--workers", str(args.workers),
               "--takeover-policy", str(args.policy_path), "--takeover-steps", *(str(n) for n in args.takeover_steps),
               "--action-mode", base.get("action_mode", "joint")]  # fmt: skip
    # The takeovers are recorded as the base was (generate --resume refuses other features).
    if features["observation.images.main"]["dtype"] != "video":
        command.append("--no-video")
    if "observation.environment_state" in features:
        command.append("--environment-state")
    pushes = base.get("generator", {}).get("perturbation")
    if pushes:
        command += ["--push-deg", str(pushes["push_deg"]), "--push-every", str(pushes["push_every"]),
                    "--push-steps", str(pushes["push_steps"])]  # fmt: skip
    return command


def dataset_features(root: Path) -> dict:
    """The LeRobot features of the dataset at ``root`` (meta/info.json)."""
    return json.loads((root / "meta" / "info.json").read_text())["features"]


def image_size_of(features: dict) -> tuple[int, int]:
    """(H, W) of a dataset's main view: what its takeovers are recorded and its checkpoints evaluated at."""
    height, width = features["observation.images.main"]["shape"][:2]  # (H, W, 3)
    return int(height), int(width)


def build_aggregate(args) -> None:
    if not args.aggregate_root.exists():  # copy atomically: a half copy would look like a dataset
        partial = args.aggregate_root.with_name(args.aggregate_root.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        shutil.copytree(args.dataset_root, partial)
        partial.rename(args.aggregate_root)
    subprocess.run(aggregate_command(args), check=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})


def train_command(args, arm: str) -> list[str]:
    """`experiments.train_budget` fine-tuning ``--policy-path`` on the arm's dataset (its own work dir and Stage-A
    cache)."""
    dataset = args.dataset_root if arm == "control" else args.aggregate_root
    return [sys.executable, "-m", "experiments.train_budget", "--dataset-root", str(dataset),
            "--repo-id", args.repo_id, "--work-dir", str(args.work_dir / arm), "--variants", args.variant, "--seeds",
            str(args.seed), "--budget-cpu-min", str(args.budget_cpu_min), "--save-freq", str(args.save_freq),
            "--keep-every-cpu-min", str(args.budget_cpu_min), "--max-steps", str(args.max_steps), "--batch-size",
            str(args.batch_size), "--parallel", "1", "--stages", "cache", "train",
            "--saivla-train-override", f"pretrained_path={args.policy_path}", *args.fine_tune_override]  # fmt: skip


def checkpoint(args, arm: str) -> Path:
    if arm == "start":
        return args.policy_path
    run = args.work_dir / arm / "train" / f"{args.variant}_seed{args.seed}"
    return run / "checkpoints" / "last" / "pretrained_model"


def eval_command(args, arm: str) -> list[str]:
    command = [str(BIN / "saivla"), "eval", "--policy-path", str(checkpoint(args, arm)), "--output-dir",
               str(args.work_dir / "eval" / arm), "--tasks", *args.tasks, "--runs", str(args.runs), "--episodes",
               str(args.episodes), "--batch-size", str(args.eval_batch_size),
               "--image-size", *map(str, image_size_of(dataset_features(args.dataset_root)))]  # fmt: skip
    return command + (["--episode-length", str(args.episode_length)] if args.episode_length else [])


def suite_rows(results: dict[str, dict]) -> list[dict]:
    """Per (suite, arm): each metric pooled over the suite's (task, run) pairs of that arm's `saivla eval`."""
    rows = []
    suites = dict.fromkeys(task["suite"] for result in results.values() for task in result["tasks"].values())
    for suite in suites:
        for arm, result in results.items():
            runs = [run for task in result["tasks"].values() if task["suite"] == suite for run in task["runs"].values()]
            row = {"suite": suite, "arm": arm}
            for metric in METRICS:
                row[metric] = pooled([run[metric] for run in runs if run.get(metric) is not None])
            rows.append(row)
    return rows


def ratios(rows: list[dict], metric: str = "closest_approach_median") -> dict[str, float]:
    """Per suite: the DAgger arm's mean ``metric`` over the control arm's (< 1: DAgger's hand came closer); empty
    without a control arm."""
    by = {(row["suite"], row["arm"]): row[metric]["mean"] for row in rows}
    return {suite: by[suite, "dagger"] / by[suite, "control"] for suite, arm in by if arm == "control"}


def report(args) -> None:
    from lerobot_saivla.eval.runner import format_mean_std
    from lerobot_saivla.utils.dataset import load_saivla_meta

    arms = ("start", *args.arms)
    results = {arm: json.loads((args.work_dir / "eval" / arm / "results.json").read_text()) for arm in arms}
    rows = suite_rows(results)
    states = {arm: json.loads((args.work_dir / arm / "state.json").read_text()) for arm in args.arms}
    trained = {arm: next(iter(state["runs"].values())) for arm, state in states.items()}
    meta = load_saivla_meta(args.aggregate_root)
    taken = [e for e in meta["episodes"] if e.get("takeover", {}).get("policy_path") == str(args.policy_path)]
    generator = meta["generator"]
    added_s = generator["wall_s"] - load_saivla_meta(args.dataset_root)["generator"]["wall_s"]  # the takeovers' share
    closer = ratios(rows)
    lines = [
        f"# {args.name}: one DAgger iteration (expert takeovers) vs the same fine-tuning on the data without them",
        "",
        f"Command: `{command_line()}`  ",
        f"Start: `{args.policy_path}`. {'Both arms fine-tune' if len(args.arms) == 2 else 'The dagger arm fine-tunes'} "
        f"it with seed {args.seed} for {args.budget_cpu_min:g} "
        f"CPU-minutes (one thread; overrides: {' '.join(args.fine_tune_override) or 'none'}): "
        + (f"**control** on `{args.dataset_root}`, " if "control" in args.arms else "(no control arm) ")
        + f"**dagger** on `{args.aggregate_root}` = the same episodes + {len(taken)} expert "
        f"takeovers from the start checkpoint (policy steps {args.takeover_steps[0]}–{args.takeover_steps[1]}, mean "
        f"{sum(e['takeover']['policy_steps'] for e in taken) / max(len(taken), 1):.0f}; their generation "
        f"{added_s / 60:.0f} min wall; the aggregate's {generator['attempts']} attempts had {generator['failures']} "
        f"expert failures). Evaluation: `saivla eval`, {args.runs} run(s) × {args.episodes} "
        f"episodes per task of {' '.join(args.tasks)}, 256² main view, the same seeds for every arm; mean ± std over "
        "the suite's (task, run) pairs.",
        "",
        "| suite | arm | fine-tune CPU-min | success % | closest approach cm | object moved cm | position error cm "
        "| jitter |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        cpu = f"{trained[row['arm']]['cpu_s'] / 60:.1f}" if row["arm"] in trained else "0"
        lines.append(
            f"| {row['suite']} | {row['arm']} | {cpu} | {format_mean_std(row['success'], 100, 0)} | "
            f"{format_mean_std(row['closest_approach_median'], 100, 1)} | "
            f"{format_mean_std(row['object_moved_median'], 100, 1)} | "
            f"{format_mean_std(row['position_error_median'], 100, 1)} | {format_mean_std(row['jitter'], 1, 3)} |"
        )
    if closer:
        closer_text = ", ".join(f"{suite} {ratio:.2f}" for suite, ratio in closer.items())
        lines += ["", f"Closest approach, dagger / control: {closer_text} (< 1: DAgger's hand came closer)."]
    write_report(args.output_dir, args.name,
                 {"command": command_line(), "rows": rows, "closest_approach_ratio": closer, "training": trained,
                  "checkpoints": {arm: str(checkpoint(args, arm).resolve()) for arm in arms},  # last -> its step
                  "takeover_episodes": len(taken), "takeover_generation_wall_s": added_s,
                  "generator": generator}, "\n".join(lines) + "\n")  # fmt: skip
    plot(args.output_dir / f"{args.name}.png", rows)


def plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = list(dict.fromkeys(row["suite"] for row in rows))
    figure, axes = plt.subplots(1, len(suites), figsize=(4 * len(suites), 3.2), squeeze=False)
    for axis, suite in zip(axes[0], suites, strict=True):
        mine = [row for row in rows if row["suite"] == suite]
        approach = [row["closest_approach_median"] for row in mine]
        axis.bar([row["arm"] for row in mine], [100 * a["mean"] for a in approach],
                 yerr=[100 * a["std"] for a in approach], color=[COLORS[row["arm"]] for row in mine])  # fmt: skip
        axis.set_title(suite)
        axis.set_ylabel("closest approach, cm (lower: nearer)")
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=100)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, required=True, help="The start checkpoint's training set.")
    parser.add_argument("--repo-id", default="local/saivla_standard")
    parser.add_argument("--policy-path", type=Path, required=True, help="The saivla checkpoint to improve.")
    parser.add_argument("--work-dir", type=Path, required=True)
    parser.add_argument("--aggregate-root", type=Path, default=None, help="Default: <work-dir>/dataset.")
    parser.add_argument("--tasks", nargs="+", default=["put_in_pot:0,1,2", "move_by_distance:0,1,2"])
    parser.add_argument("--takeover-episodes", type=int, default=25, help="Takeover episodes per task.")
    parser.add_argument("--takeover-steps", type=int, nargs=2, default=(20, 200), metavar=("LO", "HI"))
    parser.add_argument("--workers", type=int, default=1, help="Generator processes.")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--variant", default="saivla",
                        help="The train_budget variant the start checkpoint was trained as.")  # fmt: skip
    parser.add_argument("--budget-cpu-min", type=float, default=30.0, help="Fine-tuning CPU-minutes per arm.")
    parser.add_argument("--save-freq", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=100_000, help="lerobot-train --steps (the budget stops it).")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--fine-tune-override", nargs="+", default=[], metavar="NAME=VALUE",
                        help="Policy settings of both fine-tunings (e.g. optimizer_lr=1e-4).")  # fmt: skip
    parser.add_argument("--arms", nargs="+", default=list(FINE_TUNED), choices=FINE_TUNED,
                        help="Fine-tuned arms (the start is always evaluated); `dagger` alone: no control")  # fmt: skip
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--eval-batch-size", type=int, default=5)
    parser.add_argument("--episode-length", type=int, default=None, help="Evaluation horizon override (smoke runs).")
    parser.add_argument("--parallel", type=int, default=2, help="Trainings / evaluations at a time.")
    parser.add_argument("--stages", nargs="+", default=["aggregate", "train", "eval", "report"],
                        choices=["aggregate", "train", "eval", "report"])  # fmt: skip
    parser.add_argument("--name", default="saivla_dagger")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    args = parser.parse_args()
    if "dagger" not in args.arms:
        parser.error(f"--arms must include dagger (the arm this experiment measures); got {' '.join(args.arms)}.")
    args.arms = [arm for arm in FINE_TUNED if arm in args.arms]  # fixed order, no repeats
    args.policy_path = args.policy_path.resolve()
    args.aggregate_root = args.aggregate_root or args.work_dir / "dataset"
    args.work_dir.mkdir(parents=True, exist_ok=True)
    if "aggregate" in args.stages:
        build_aggregate(args)
    if "train" in args.stages:
        run_all(args, [(f"train_{arm}", train_command(args, arm)) for arm in args.arms])
    if "eval" in args.stages:
        run_all(args, [(f"eval_{arm}", eval_command(args, arm)) for arm in ("start", *args.arms)])
    if "report" in args.stages:
        report(args)


if __name__ == "__main__":
    main()
