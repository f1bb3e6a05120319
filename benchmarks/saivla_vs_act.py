"""Trained results: `saivla` (CPU preset, Stage B on its Stage-A cache) vs LeRobot ACT (no pretrained backbone) on
the same expert dataset, the same wall-clock training budget on the same machine, evaluated by the same harness
(`saivla eval`: R runs × E episodes per task at the 256² main view).

Fairness: the two trainings run at the same time, one CPU thread each (OMP_NUM_THREADS=1, no dataloader workers),
so they share whatever else the machine does; each is stopped when its wall clock (start-up included) reaches the
budget, and its last checkpoint (saved every --save-freq steps) is evaluated. The Stage-A cache is built first and
its cost reported separately. Every stage is resumable: the state (training seconds used, finished stages) is in
``<work-dir>/state.json``; a killed training continues from its last checkpoint with the rest of its budget, and
the evaluation keeps finished episodes.

    saivla generate --root /work/runs/standard_256 --repo-id local/saivla_standard --set standard --image-size 256 256
    python benchmarks/saivla_vs_act.py --dataset-root /work/runs/standard_256 --work-dir /work/runs/compare \
        --budget-min 90 --output-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from _report import command_line, write_report  # benchmarks/_report.py (the script's directory)

os.environ.setdefault("MUJOCO_GL", "egl")
BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
POLICIES = ("saivla", "act")
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}


def _load_state(work_dir: Path) -> dict:
    path = work_dir / "state.json"
    return json.loads(path.read_text()) if path.is_file() else {"train": {}, "cache": None}


def _save_state(work_dir: Path, state: dict) -> None:
    tmp = work_dir / "state.json.tmp"
    tmp.write_text(json.dumps(state, indent=2))
    tmp.replace(work_dir / "state.json")


def build_cache(args, state: dict) -> None:
    if state["cache"] is not None:
        return
    start = time.perf_counter()
    subprocess.run(
        [str(BIN / "saivla"), "cache", "build", "--dataset-root", str(args.dataset_root), "--repo-id", args.repo_id,
         "--output", str(args.work_dir / "cache"), "--config", str(REPO / "configs/policy/saivla_cpu.json")],
        check=True, env={**os.environ, **ONE_THREAD, "OMP_NUM_THREADS": "2"},
    )  # fmt: skip
    state["cache"] = {"wall_s": time.perf_counter() - start, "dir": str(args.work_dir / "cache")}
    _save_state(args.work_dir, state)


def train_command(args, policy: str) -> list[str]:
    output = args.work_dir / "train" / policy
    last = output / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if last.is_file():
        return [str(BIN / "lerobot-train"), f"--config_path={last}", "--resume=true"]
    common = [f"--dataset.repo_id={args.repo_id}", f"--dataset.root={args.dataset_root}", f"--output_dir={output}",
              f"--steps={args.max_steps}", f"--batch_size={args.batch_size}", "--num_workers=0",
              f"--save_freq={args.save_freq}", "--log_freq=50", f"--seed={args.seed}", "--wandb.enable=false",
              f"--job_name={policy}"]  # fmt: skip
    if policy == "saivla":
        return [str(BIN / "lerobot-train"), f"--config_path={REPO / 'configs/policy/saivla_cpu.json'}", *common,
                f"--policy.cerebrum_cache={args.work_dir / 'cache'}"]  # fmt: skip
    return [str(BIN / "lerobot-train"), "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null", *common]  # fmt: skip


def train(args, state: dict) -> None:
    """Both trainings at once, one thread each, until each has used the budget (resumable)."""
    budget = 60 * args.budget_min
    running: dict[str, tuple[subprocess.Popen, float, float]] = {}
    for policy in POLICIES:
        record = state["train"].setdefault(policy, {"wall_s": 0.0, "done": False, "launches": 0})
        if record["done"]:
            continue
        log = open(args.work_dir / f"train_{policy}.log", "a")
        process = subprocess.Popen(train_command(args, policy), stdout=log, stderr=subprocess.STDOUT,
                                   env={**os.environ, **ONE_THREAD})  # fmt: skip
        record["launches"] += 1
        running[policy] = (process, time.perf_counter(), record["wall_s"])
    try:
        while running:
            time.sleep(5)
            for policy, (process, started, used) in list(running.items()):
                record = state["train"][policy]
                record["wall_s"] = used + time.perf_counter() - started
                if process.poll() is not None or record["wall_s"] >= budget:
                    if process.poll() is None:
                        process.send_signal(signal.SIGINT)
                        process.wait(timeout=120)
                    record["done"] = True
                    record["checkpoint_step"] = _last_step(args.work_dir / "train" / policy)
                    del running[policy]
                    print(f"{policy}: trained {record['wall_s'] / 60:.1f} min, last checkpoint at step "
                          f"{record['checkpoint_step']}", flush=True)  # fmt: skip
            _save_state(args.work_dir, state)
    finally:
        for process, _, _ in running.values():
            process.send_signal(signal.SIGINT)
        _save_state(args.work_dir, state)


def _last_step(output: Path) -> int | None:
    steps = [int(p.name) for p in (output / "checkpoints").glob("[0-9]*")]
    return max(steps) if steps else None


def evaluate(args, state: dict) -> None:
    """Both evaluations at once, one thread each (resumable through `saivla eval`'s episodes.jsonl)."""
    processes = []
    for policy in POLICIES:
        checkpoint = args.work_dir / "train" / policy / "checkpoints" / "last" / "pretrained_model"
        command = [str(BIN / "saivla"), "eval", "--policy-path", str(checkpoint), "--output-dir",
                   str(args.work_dir / "eval" / policy), "--tasks", *args.tasks, "--runs", str(args.runs),
                   "--episodes", str(args.episodes), "--batch-size", str(args.eval_batch_size)]  # fmt: skip
        if args.episode_length:
            command += ["--episode-length", str(args.episode_length)]
        log = open(args.work_dir / f"eval_{policy}.log", "a")
        processes.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                          env={**os.environ, **ONE_THREAD}))  # fmt: skip
    for process in processes:
        if process.wait() != 0:
            raise RuntimeError(f"An evaluation failed; see {args.work_dir}/eval_*.log")


def report(args, state: dict) -> None:
    sys.path.insert(0, str(REPO))
    from lerobot_saivla.eval.runner import format_mean_std

    results = {p: json.loads((args.work_dir / "eval" / p / "results.json").read_text()) for p in POLICIES}
    rows = []
    for task in results["saivla"]["tasks"]:
        for policy in POLICIES:
            s = results[policy]["tasks"][task]["summary"]
            compute = results[policy]["compute"]
            rows.append({"task": task, "policy": policy, "success": s["success"],
                         "position_error_median": s["position_error_median"], "jitter": s["jitter"],
                         "jerk": s["jerk"], "sr_cn": s["sr_cn"], "f_fwd": compute["f_fwd"], "f_eff": compute["f_eff"],
                         "latency": compute["latency"]})  # fmt: skip
    lines = [
        "# `saivla` vs LeRobot ACT: same data, same wall-clock budget, same evaluation",
        "",
        f"Command: `{command_line()}`  ",
        f"Training budget {args.budget_min} min of wall clock per policy, one CPU thread each, run at the same time "
        f"(saivla: {state['train']['saivla']['checkpoint_step']} steps; ACT: {state['train']['act']['checkpoint_step']}"
        f" steps; batch {args.batch_size}); Stage-A cache built once in {state['cache']['wall_s'] / 60:.1f} min. "
        f"Evaluation: {args.runs} runs × {args.episodes} episodes per task, 256² main view; mean ± std over runs.",
        "",
        "| task | policy | success % | position error cm | jitter | jerk rad/s³ | f_fwd Hz | f_eff Hz | SR_cn |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['task']} | {row['policy']} | {format_mean_std(row['success'], 100, 1)} | "
            f"{format_mean_std(row['position_error_median'], 100, 2)} | {format_mean_std(row['jitter'], 1, 3)} | "
            f"{format_mean_std(row['jerk'], 1, 1)} | {row['f_fwd']:.2f} | {row['f_eff']:.1f} | "
            f"{format_mean_std(row['sr_cn'], 1, 3)} |"
        )
    payload = {"command": command_line(), "budget_min": args.budget_min, "state": state, "rows": rows}
    write_report(args.output_dir, "saivla_vs_act", payload, "\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, required=True)
    parser.add_argument("--repo-id", default="local/saivla_standard")
    parser.add_argument("--work-dir", type=Path, required=True, help="Checkpoints, caches, logs, state.json.")
    parser.add_argument("--budget-min", type=float, default=90.0, help="Training wall clock per policy (minutes).")
    parser.add_argument("--max-steps", type=int, default=100_000, help="lerobot-train --steps (the budget stops it).")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--save-freq", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--tasks", nargs="+", default=["put_in_pot:0,1,2", "move_by_distance:0,1,2"])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--eval-batch-size", type=int, default=5)
    parser.add_argument("--episode-length", type=int, default=None, help="Evaluation horizon override (smoke runs).")
    parser.add_argument("--stages", nargs="+", default=["cache", "train", "eval", "report"])
    parser.add_argument("--output-dir", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args()
    args.work_dir.mkdir(parents=True, exist_ok=True)
    state = _load_state(args.work_dir)
    for stage, run in (("cache", build_cache), ("train", train), ("eval", evaluate), ("report", report)):
        if stage in args.stages:
            print(f"[{stage}]", flush=True)
            run(args, state)


if __name__ == "__main__":
    main()
