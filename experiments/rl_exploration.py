"""Question: how far from the deployed policy are Cerebellum-only RL's rollouts? The policy-gradient's samples are
only useful if the sampled controller still does the task the deployed one does.

    python -m experiments.rl_exploration \
        --policy-path pretrained/ladder-r1-scratch-goal-offset-anneal/pretrained_model --tasks 0 1 2 --num-envs 6

For each rollout setting (`RLConfig.rollout`, `exploration_temperature`) it runs `CerebellumRL.rollout` once per
task before any update (the behaviour policy RL would start from), on the same seeds, and reports the rollouts'
success, final error, jitter and jerk of the accepted joint targets and the mean reward terms, as
``rl_exploration.{json,md}``. Compare with the deployed policy's `saivla eval` on the same tasks.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")
SETTINGS = (("integrate", 1.0), ("executor", 1.0), ("executor", 0.5), ("executor", 0.2))
COLUMNS = ("success", "final_error", "jitter", "jerk")


def main() -> None:
    from tqdm import tqdm

    from lerobot_saivla.rl import CerebellumRL, RLConfig

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--suite", default="move_by_distance")
    parser.add_argument("--tasks", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--num-envs", type=int, default=6)
    parser.add_argument("--chunks", type=int, default=18)
    parser.add_argument("--image-size", type=int, nargs=2, default=[64, 64])
    parser.add_argument("--seed", type=int, default=2_000_000)
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    args = parser.parse_args()

    rows = []
    for rollout, temperature in tqdm(SETTINGS, desc="rollout settings"):
        config = RLConfig(policy_path=args.policy_path, output_dir=Path("unused"), suite=args.suite,
                          task_ids=args.tasks, num_envs=args.num_envs, chunks=args.chunks,
                          image_size=tuple(args.image_size), seed=args.seed, rollout=rollout,
                          exploration_temperature=temperature)  # fmt: skip
        run = CerebellumRL(config)
        per_task = {}
        for task in args.tasks:
            result = run.rollout(task, iteration=0)
            per_task[task] = {k: v for k, v in result.items() if k != "chunks"}
        mean = {k: statistics.mean(t[k] for t in per_task.values() if t.get(k) is not None)
                for k in per_task[args.tasks[0]]}  # fmt: skip
        rows.append({"rollout": rollout, "exploration_temperature": temperature, "tasks": per_task, "mean": mean})

    lines = [
        f"# RL rollouts against the deployed policy ({args.suite})",
        "",
        f"Command: `{command_line()}`  ",
        f"Checkpoint `{args.policy_path}`; {args.num_envs} episodes per task (seeds from {args.seed}), "
        f"{args.chunks} chunks at most, {args.image_size[0]}² views, before any update. success per task "
        f"{' / '.join(map(str, args.tasks))} and the means over tasks.",
        "",
        "| rollout | exploration temperature | success per task | success | final error cm | jitter | jerk (rad/s³) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        tasks = " / ".join(f"{100 * t['success']:.0f} %" for t in row["tasks"].values())
        m = row["mean"]
        lines.append(f"| {row['rollout']} | {row['exploration_temperature']} | {tasks} | {100 * m['success']:.0f} % | "
                     f"{100 * m['final_error']:.1f} | {m['jitter']:.4f} | {m['jerk']:.1f} |")  # fmt: skip
    write_report(args.output_dir, "rl_exploration", {"command": command_line(), "rows": rows}, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
