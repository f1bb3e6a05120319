"""Scripted-expert success on every task of the bimanual suites over fixed seeds (paper suites, issue acceptance:
≥ 90 % on put_in_pot and move_by_distance).

Seeds are drawn from the generators' range (≥ 1 000 000), disjoint from evaluation seeds.

    python -m benchmarks.expert_success --seeds 20 --output-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from benchmarks.report import BENCHMARK_RESULTS, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")

from tqdm import tqdm

from lerobot_saivla.envs.configs import EVAL_SEED_LIMIT
from lerobot_saivla.envs.tasks import TASKS


def run_task(suite: str, task_id: int, seeds: int) -> dict:
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.rollout import run_episode

    env = SaiVLABimanualEnv(suite, task_id, 16, 16)
    expert = None

    def plan(env) -> None:  # after each reset: a fresh expert plans the new scene
        nonlocal expert
        expert = ScriptedExpert(env)
        expert.reset()

    episodes = []
    for index in range(seeds):
        seed = EVAL_SEED_LIMIT + 10_000 * task_id + index
        episode = run_episode(env, lambda env, observation, step: expert.act(), seed,
                              max_steps=env.spec_task.max_steps, reset=plan)  # fmt: skip
        info = episode.info
        episodes.append(
            {
                "seed": seed,
                "success": bool(info["is_success"]),
                "steps": episode.steps,
                "position_error": info.get("position_error"),
                "orientation_error": info.get("orientation_error"),
                "fold_error": info.get("fold_error"),
                "interventions": int(info["action_clamped"] or info["workspace_violation"]),
            }
        )
    env.close()
    successes = [e["success"] for e in episodes]
    row = {
        "suite": suite,
        "task_id": task_id,
        "instruction": env.spec_task.instruction,
        "episodes": len(episodes),
        "success_rate": sum(successes) / len(successes),
        "mean_steps": statistics.mean(e["steps"] for e in episodes),
        "episodes_detail": episodes,
    }
    if suite == "move_by_distance":
        errors = [e["position_error"] for e in episodes]
        row["position_error_cm_median"] = 100 * statistics.median(errors)
        row["position_error_cm_max"] = 100 * max(errors)
        row["orientation_error_deg_median"] = statistics.median(e["orientation_error"] for e in episodes) * 57.29578
    return row


def to_markdown(report: dict) -> str:
    lines = [
        "# Scripted expert success on the bimanual suites",
        "",
        f"Command: `{report['command']}`  ",
        f"{report['seeds']} seeds per task (from {EVAL_SEED_LIMIT}, the generators' range); wall time "
        f"{report['wall_s']:.0f} s.",
        "",
        "| suite | task | instruction | success | mean steps | position / fold error cm (median / max) "
        "| yaw error ° (median) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in report["rows"]:
        key = {"move_by_distance": "position_error", "fold_cloth": "fold_error"}.get(row["suite"])
        errors = [100 * e[key] for e in row["episodes_detail"] if e.get(key) is not None] if key else []
        error = f"{statistics.median(errors):.2f} / {max(errors):.2f}" if errors else "–"
        yaw = f"{row['orientation_error_deg_median']:.2f}" if "orientation_error_deg_median" in row else "–"
        lines.append(
            f"| {row['suite']} | {row['task_id']} | {row['instruction']} | {100 * row['success_rate']:.0f} % | "
            f"{row['mean_steps']:.0f} | {error} | {yaw} |"
        )
    for suite, rate in report["suite_success"].items():
        lines.append(f"\n**{suite}**: {100 * rate:.1f} % over all tasks and seeds.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--suites", nargs="*", default=list(TASKS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--update",
        action="store_true",
        help="Rerun only --suites and keep the other suites' rows of the existing JSON (their command is kept too).",
    )
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    parser.add_argument(
        "--render-only", action="store_true", help="Rewrite the Markdown from the existing JSON, run nothing."
    )
    args = parser.parse_args(argv)
    if args.render_only:
        report = json.loads((args.output_dir / "expert_success.json").read_text())
        write_report(args.output_dir, "expert_success", report, to_markdown(report))
        return
    jobs = [(suite, task.task_id) for suite in args.suites for task in TASKS[suite]]
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(run_task, suite, task_id, args.seeds) for suite, task_id in jobs]
        rows = [future.result() for future in tqdm(futures, desc="tasks")]
    report = {"command": command_line(), "seeds": args.seeds, "wall_s": time.perf_counter() - start, "rows": rows}
    previous = args.output_dir / "expert_success.json"
    if args.update and previous.exists():
        old = json.loads(previous.read_text())
        if old["seeds"] != args.seeds:
            raise SystemExit(
                f"--update needs the same --seeds as the existing report ({old['seeds']}), got {args.seeds}."
            )
        kept = [r for r in old["rows"] if r["suite"] not in args.suites]
        report["rows"] = sorted(kept + rows, key=lambda r: (list(TASKS).index(r["suite"]), r["task_id"]))
        report["command"] = f"{old['command']}; then {report['command']}"
        report["wall_s"] += old["wall_s"]
    suites = dict.fromkeys(r["suite"] for r in report["rows"])
    report["suite_success"] = {
        suite: statistics.mean(r["success_rate"] for r in report["rows"] if r["suite"] == suite) for suite in suites
    }
    write_report(args.output_dir, "expert_success", report, to_markdown(report))


if __name__ == "__main__":
    main()
