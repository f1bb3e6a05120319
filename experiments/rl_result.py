"""Question: does Cerebellum-only RL (`saivla rl`) improve a behaviour-cloned `saivla` checkpoint on
move_by_distance?

Result: none yet — no behaviour-cloned checkpoint worth refining exists (no trained policy succeeds, see
experiments/README.md), so this protocol has not been run; it was smoke-tested end to end when written.

    python -m experiments.rl_result --bc-checkpoint <run>/checkpoints/last/pretrained_model --work-dir $RUNS/rl \
        --seeds 2000000 3000000 4000000 --iterations 30

The protocol: a behaviour-cloned checkpoint vs the same checkpoint after `saivla rl` on `move_by_distance`, over
several RL seeds, at a stated CPU budget, all evaluated by `saivla eval` (same tasks, runs, episodes and evaluation
seeds). Reports success, position error and jitter as mean ± std over the RL seeds (the BC row: over evaluation runs),
with each RL run's CPU time, as ``rl_move_by_distance.{json,md}``.

Resumable: `saivla rl` continues from its latest checkpoint and `saivla eval` keeps finished episodes.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
from pathlib import Path

from benchmarks.report import BIN, EXPERIMENT_RESULTS, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")


def _run(command: list[str], log: Path) -> float:
    """Run to completion; returns the CPU seconds it used (children's rusage)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with open(log, "a") as file:
        subprocess.run(command, check=True, stdout=file, stderr=subprocess.STDOUT,
                       env={**os.environ, "HF_HUB_OFFLINE": "1", "SVT_LOG": "1"})  # fmt: skip
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _evaluate(args, checkpoint: Path, name: str) -> dict:
    output = args.work_dir / "eval" / name
    command = [str(BIN / "saivla"), "eval", "--policy-path", str(checkpoint), "--output-dir", str(output), "--tasks",
               f"move_by_distance:{','.join(map(str, args.task_ids))}", "--runs", str(args.runs), "--episodes",
               str(args.episodes), "--batch-size", str(args.eval_batch_size)]  # fmt: skip
    _run(command, args.work_dir / f"eval_{name}.log")
    return json.loads((output / "results.json").read_text())


def _task_means(results: dict, metric: str) -> float:
    values = [task["summary"][metric]["mean"] for task in results["tasks"].values()]
    values = [v for v in values if v == v]
    return statistics.mean(values) if values else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bc-checkpoint", type=Path, required=True)
    parser.add_argument("--work-dir", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[2_000_000, 3_000_000, 4_000_000])
    parser.add_argument("--task-ids", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--chunks", type=int, default=12)
    parser.add_argument("--rl-args", default="", help="More `saivla rl` flags, e.g. '--head-only --kl-coef 0.2'.")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--eval-batch-size", type=int, default=5)
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    args = parser.parse_args()
    args.work_dir.mkdir(parents=True, exist_ok=True)

    rows = [{"policy": "BC", "seed": None, "cpu_s": 0.0, "results": _evaluate(args, args.bc_checkpoint, "bc")}]
    for seed in args.seeds:
        output = args.work_dir / f"rl_seed{seed}"
        command = [str(BIN / "saivla"), "rl", "--policy-path", str(args.bc_checkpoint), "--output-dir", str(output),
                   "--suite", "move_by_distance", "--task-ids", *map(str, args.task_ids), "--iterations",
                   str(args.iterations), "--num-envs", str(args.num_envs), "--chunks", str(args.chunks), "--seed",
                   str(seed), *args.rl_args.split()]  # fmt: skip
        cpu = _run(command, args.work_dir / f"rl_seed{seed}.log")
        last = output / "checkpoints" / f"{args.iterations:06d}" / "pretrained_model"
        rows.append({"policy": "BC + RL", "seed": seed, "cpu_s": cpu, "results": _evaluate(args, last, f"rl_{seed}")})

    metrics = ("success", "position_error_median", "jitter")
    summary = {}
    for policy in ("BC", "BC + RL"):
        mine = [row for row in rows if row["policy"] == policy]
        summary[policy] = {}
        for metric in metrics:
            values = [_task_means(row["results"], metric) for row in mine]
            spread = statistics.pstdev(values) if len(values) > 1 else 0.0
            summary[policy][metric] = {"mean": statistics.mean(values), "std": spread, "n": len(values)}
    rl_cpu = [row["cpu_s"] for row in rows if row["policy"] == "BC + RL"]
    lines = [
        "# Cerebellum-only RL on move_by_distance: BC vs BC + RL",
        "",
        f"Command: `{command_line()}`  ",
        f"RL: {args.iterations} iterations × {args.num_envs} episodes × tasks {args.task_ids}, seeds {args.seeds}; "
        f"CPU per RL run {statistics.mean(rl_cpu) / 60:.1f} min (mean). Evaluation: {args.runs} runs × "
        f"{args.episodes} episodes per task; values are means over tasks, mean ± std over RL seeds.",
        "",
        "| policy | success % | position error cm (median) | jitter |",
        "| --- | --- | --- | --- |",
    ]
    for policy, values in summary.items():
        s, e, j = (values[m] for m in metrics)
        lines.append(f"| {policy} | {100 * s['mean']:.1f} ± {100 * s['std']:.1f} | {100 * e['mean']:.2f} ± "
                     f"{100 * e['std']:.2f} | {j['mean']:.4f} ± {j['std']:.4f} |")  # fmt: skip
    payload = {"command": command_line(), "summary": summary,
               "runs": [{k: v for k, v in row.items() if k != "results"} for row in rows]}  # fmt: skip
    write_report(args.output_dir, "rl_move_by_distance", payload, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
