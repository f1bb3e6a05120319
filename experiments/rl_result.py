"""Question: does Cerebellum-only RL (`saivla rl`) improve a behaviour-cloned `saivla` checkpoint, against spending
the same CPU on more behaviour cloning?

    python -m experiments.rl_result --bc-checkpoint pretrained/ladder-r1-scratch-goal-offset-anneal/pretrained_model \
        --dataset-root data/ee_64v_move150 --repo-id local/saivla_standard_ee --work-dir $RUNS/rl \
        --seeds 2000000 3000000 4000000 --iterations 8 --image-size 64 64 \
        --bc-override env_state_goal_offset=true optimizer_lr=3e-5

The protocol (paper Appendix, Cerebellum-only RL; issue 33): per seed, `saivla rl` from the BC checkpoint on the
suite's tasks (its CPU time measured: children's rusage), then the control, the same checkpoint trained on by
`lerobot-train` on its own dataset for the same CPU-minutes (`experiments.train_budget`, ``pretrained_path`` = the
checkpoint, ``--bc-override`` its policy settings). The start, every RL run's last checkpoint and every control's are
evaluated by `saivla eval` on the same seeds. Reports success, position error, jitter and jerk as mean ± std over the
seeds (the start: over its evaluation runs), the RL runs' KL to the BC policy and CPU, as
``rl_<suite>.{json,md}``, with the RL curves (rollout success, final error, KL per iteration, each seed) as PNG.

Resumable: `saivla rl` continues from its latest checkpoint, `train_budget` from its state, `saivla eval` keeps
finished episodes; the RL CPU already spent is kept in ``<work-dir>/state.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
from pathlib import Path

from benchmarks.report import BIN, EXPERIMENT_RESULTS, command_line, write_report
from lerobot_saivla.utils.io import atomic_savefig, atomic_write_json

os.environ.setdefault("MUJOCO_GL", "egl")
ARMS = ("BC (start)", "BC + RL", "BC continued (control)")
METRICS = ("success", "position_error_median", "jitter", "jerk")


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _run(command: list[str], log: Path) -> None:
    with open(log, "a") as file:
        subprocess.run(command, check=True, stdout=file, stderr=subprocess.STDOUT,
                       env={**os.environ, "HF_HUB_OFFLINE": "1", "SVT_LOG": "1"})  # fmt: skip


def _evaluate(args, checkpoint: Path, name: str) -> dict:
    output = args.work_dir / "eval" / name
    command = [str(BIN / "saivla"), "eval", "--policy-path", str(checkpoint), "--output-dir", str(output), "--tasks",
               f"{args.suite}:{','.join(map(str, args.task_ids))}", "--runs", str(args.runs), "--episodes",
               str(args.episodes), "--batch-size", str(args.eval_batch_size), "--image-size",
               *map(str, args.image_size)]  # fmt: skip
    _run(command, args.work_dir / f"eval_{name}.log")
    return json.loads((output / "results.json").read_text())


def _rl(args, seed: int, state: dict) -> tuple[Path, list[dict]]:
    """`saivla rl` for one seed (skipped when its last checkpoint exists); its CPU is added to ``state``."""
    output = args.work_dir / f"rl_seed{seed}"
    last = output / "checkpoints" / f"{args.iterations:06d}" / "pretrained_model"
    if not last.is_dir():
        command = [str(BIN / "saivla"), "rl", "--policy-path", str(args.bc_checkpoint), "--output-dir", str(output),
                   "--suite", args.suite, "--task-ids", *map(str, args.task_ids), "--iterations", str(args.iterations),
                   "--num-envs", str(args.num_envs), "--chunks", str(args.chunks), "--image-size",
                   *map(str, args.image_size), "--seed", str(seed), *args.rl_args.split()]  # fmt: skip
        before = _children_cpu_s()
        try:
            _run(command, args.work_dir / f"rl_seed{seed}.log")
        finally:  # an interrupted run's CPU counts too: the rerun resumes it
            state["rl_cpu_s"][str(seed)] = state["rl_cpu_s"].get(str(seed), 0.0) + _children_cpu_s() - before
            atomic_write_json(args.work_dir / "state.json", state)
    log = [json.loads(line) for line in (output / "rl_log.jsonl").read_text().splitlines() if line.strip()]
    return last, log


def _control(args, seed: int, cpu_s: float) -> Path:
    """The BC checkpoint trained on for ``cpu_s`` CPU-seconds (`train_budget`, resumable)."""
    work = args.work_dir / f"bc_seed{seed}"
    command = [sys.executable, "-m", "experiments.train_budget", "--dataset-root", str(args.dataset_root),
               "--repo-id", args.repo_id, "--work-dir", str(work), "--variants", "saivla_fast", "--seeds", str(seed),
               "--budget-cpu-min", f"{cpu_s / 60:.2f}", "--budget-grace-cpu-min", "0", "--save-freq",
               str(args.bc_save_freq), "--keep-every-cpu-min", f"{cpu_s / 60:.2f}", "--batch-size",
               str(args.bc_batch_size), "--parallel", "1", "--stages", "cache", "train", "--saivla-train-override",
               f"pretrained_path={args.bc_checkpoint}", *args.bc_override]  # fmt: skip
    _run(command, args.work_dir / f"bc_seed{seed}.log")
    last = work / "train" / f"saivla_fast_seed{seed}" / "checkpoints" / "last" / "pretrained_model"
    if not last.is_dir():
        raise RuntimeError(
            f"The control of seed {seed} saved no checkpoint within its {cpu_s / 60:.2f} CPU-min (the RL run's): "
            f"expected {last}. Give RL more iterations or lower --bc-save-freq ({args.bc_save_freq} steps)."
        )
    return last


def _task_mean(results: dict, metric: str) -> float:
    values = [task["summary"][metric]["mean"] for task in results["tasks"].values()]
    values = [v for v in values if v == v]
    return statistics.mean(values) if values else float("nan")


def _run_means(results: dict, metric: str) -> list[float]:
    """``metric`` per evaluation run, averaged over the tasks (one checkpoint's spread)."""
    runs = [task["runs"] for task in results["tasks"].values()]
    return [statistics.mean(task[run][metric] for task in runs) for run in sorted(runs[0], key=int)]


def _mean_std(values: list[float]) -> dict:
    return {"mean": statistics.mean(values), "std": statistics.stdev(values) if len(values) > 1 else 0.0,
            "n": len(values)}  # fmt: skip


def _plot(logs: dict[int, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = (("success", "rollout success"), ("final_error", "final error (m)"), ("kl", "KL to BC"),
               ("jitter", "jitter"), ("return", "return"))  # fmt: skip
    figure, axes = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics), 2.8))
    for axis, (metric, title) in zip(axes, metrics, strict=True):
        for seed, log in logs.items():
            by_iteration: dict[int, list[float]] = {}
            for entry in log:
                if entry.get(metric) is not None:
                    by_iteration.setdefault(entry["iteration"], []).append(entry[metric])
            points = sorted((i, statistics.mean(v)) for i, v in by_iteration.items())
            if points:
                axis.plot(*zip(*points, strict=True), marker="o", markersize=3, label=f"seed {seed}")
        axis.set_title(title)
        axis.set_xlabel("RL iteration")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=90)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bc-checkpoint", type=Path, required=True)
    parser.add_argument("--dataset-root", type=Path, required=True, help="The checkpoint's training set (control).")
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--work-dir", type=Path, required=True)
    parser.add_argument("--suite", default="move_by_distance")
    parser.add_argument("--seeds", type=int, nargs="+", default=[2_000_000, 3_000_000, 4_000_000])
    parser.add_argument("--task-ids", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument(
        "--chunks", type=int, default=18, help="Rollout length in chunks (move_by_distance: 360 steps)."
    )
    parser.add_argument("--image-size", type=int, nargs=2, default=[64, 64], metavar=("H", "W"))
    parser.add_argument("--rl-args", default="", help="More `saivla rl` flags, e.g. '--head-only --kl-coef 0.2'.")
    parser.add_argument("--bc-override", nargs="*", default=[], metavar="NAME=VALUE",
                        help="The control's policy settings, e.g. optimizer_lr=3e-5")  # fmt: skip
    parser.add_argument("--bc-batch-size", type=int, default=32)
    parser.add_argument("--bc-save-freq", type=int, default=50)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--eval-batch-size", type=int, default=5)
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    args = parser.parse_args()
    args.work_dir.mkdir(parents=True, exist_ok=True)
    args.bc_checkpoint = args.bc_checkpoint.resolve()
    state_path = args.work_dir / "state.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {"rl_cpu_s": {}}

    rows = [{"arm": ARMS[0], "seed": None, "cpu_s": 0.0, "results": _evaluate(args, args.bc_checkpoint, "bc")}]
    logs = {}
    for seed in args.seeds:
        last, logs[seed] = _rl(args, seed, state)
        cpu = state["rl_cpu_s"].get(str(seed))
        if cpu is None:
            raise RuntimeError(
                f"The RL run of seed {seed} is finished ({last}) but its CPU time is not in {state_path} (a run made "
                f'by another driver?): add it as rl_cpu_s["{seed}"] in seconds, or delete the run to redo it.'
            )
        kl = [entry["kl"] for entry in logs[seed] if entry["iteration"] == args.iterations - 1 and entry["kl"]]
        rows.append({"arm": ARMS[1], "seed": seed, "cpu_s": cpu, "kl": statistics.mean(kl) if kl else None,
                     "results": _evaluate(args, last, f"rl_{seed}")})  # fmt: skip
        control = _control(args, seed, cpu)
        rows.append({"arm": ARMS[2], "seed": seed, "cpu_s": cpu, "results": _evaluate(args, control, f"bc_{seed}")})

    summary = {}
    for arm in ARMS:
        mine = [row for row in rows if row["arm"] == arm]
        summary[arm] = {metric: _mean_std([_task_mean(row["results"], metric) for row in mine]) for metric in METRICS}
        if arm == ARMS[0]:  # one checkpoint: its spread is over the evaluation runs
            summary[arm] = {metric: _mean_std(_run_means(mine[0]["results"], metric)) for metric in METRICS}
        kls = [row["kl"] for row in mine if row.get("kl") is not None]
        summary[arm]["kl"] = _mean_std(kls) if kls else None
        summary[arm]["cpu_min"] = statistics.mean(row["cpu_s"] for row in mine) / 60
    plot = args.output_dir / f"rl_{args.suite}_curves.png"
    _plot(logs, plot)
    lines = [
        f"# Cerebellum-only RL on {args.suite}: BC vs BC + RL vs BC continued at the same CPU",
        "",
        f"Command: `{command_line()}`  ",
        f"Start: `{args.bc_checkpoint.name}` of `{args.bc_checkpoint.parent.name}`. RL: {args.iterations} iterations "
        f"× {args.num_envs} episodes × tasks {args.task_ids} ({args.chunks} chunks each at most), seeds {args.seeds}; "
        f"the control trains on `{args.dataset_root.name}` for the same CPU-minutes (batch {args.bc_batch_size}, "
        f"{' '.join(args.bc_override) or 'the preset'}). Evaluation: {args.runs} runs × {args.episodes} episodes per "
        f"task, {args.image_size[0]}², the same seeds for every row; means over tasks, mean ± std over the RL / "
        f"training seeds (the start: over its evaluation runs). Curves: `{plot.name}`.",
        "",
        "| policy | success % | position error cm (median) | jitter | jerk (rad/s³) | KL to BC | CPU-min |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for arm, values in summary.items():
        s, e, j, k = (values[m] for m in METRICS)
        kl = f"{values['kl']['mean']:.4f} ± {values['kl']['std']:.4f}" if values["kl"] else "–"
        lines.append(f"| {arm} | {100 * s['mean']:.1f} ± {100 * s['std']:.1f} | {100 * e['mean']:.2f} ± "
                     f"{100 * e['std']:.2f} | {j['mean']:.4f} ± {j['std']:.4f} | {k['mean']:.1f} ± {k['std']:.1f} | "
                     f"{kl} | {values['cpu_min']:.1f} |")  # fmt: skip
    payload = {"command": command_line(), "summary": summary,
               "runs": [{k: v for k, v in row.items() if k != "results"} for row in rows]}  # fmt: skip
    write_report(args.output_dir, f"rl_{args.suite}", payload, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
