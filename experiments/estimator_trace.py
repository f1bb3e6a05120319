"""Question: where along a closed-loop episode does a visual pose estimator go wrong?

`pose_estimator_ee_64v.md` measures the estimator on held-out *demonstration* frames (object 1.0 cm, median), but
R1 told its reading succeeds far less than R1 told a pose 1 cm off (`pose_probe_r1_anneal_estimated.md`). This
experiment plays single episodes of a pose-given checkpoint told either the truth or the estimate and traces, every
``--every`` control steps, the estimator's horizontal error on the object and on the goal, and the task hand's
horizontal distance to the true object and to the estimated one: an estimate that follows the hand rather than the
object (a shortcut the demonstrations teach, where the hand goes to the object) shows as a small hand → estimate
distance with a large error.

    python -m experiments.estimator_trace --policy-path pretrained/ladder-r1-pose-ee-anneal/pretrained_model \\
        --estimator pretrained/pose-estimator-ee-64v/estimator.safetensors --episodes put_in_pot:1:0:estimated \\
        put_in_pot:1:0:truth put_in_pot:0:0:estimated --name estimator_trace_r1_anneal
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")


def parse_episode(text: str) -> tuple[str, int, int, str]:
    """``SUITE:TASK:SEED:TOLD`` (TOLD: truth or estimated) → its parts."""
    parts = text.split(":")
    if len(parts) != 4 or parts[3] not in ("truth", "estimated") or not parts[1].isdigit() or not parts[2].isdigit():
        raise argparse.ArgumentTypeError(f"expected SUITE:TASK:SEED:truth|estimated, got {text!r}")
    return parts[0], int(parts[1]), int(parts[2]), parts[3]


def trace_episode(driver, estimate, suite: str, task_id: int, seed: int, told: str, every: int, image_size,
                  max_steps: int | None = None) -> dict:  # fmt: skip
    """One episode of ``driver``'s policy shown the true or the estimated environment state (its task's horizon, or
    ``max_steps``); the trace rows (m)."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.rollout import run_episode

    env = SaiVLABimanualEnv(suite, task_id, *image_size, environment_state=True, action_mode="end_effector")
    site = env.index.tcp_sites[env.spec_task.arm]
    rows = []

    def act(env, observation, step):
        truth = observation["environment_state"]
        traced = step % every == 0
        estimated = estimate(observation["pixels"]["main"]) if traced or told == "estimated" else None
        if traced:
            hand = env.data.site_xpos[site][:2]
            rows.append({"step": step, "object_error": float(np.linalg.norm(estimated[:2] - truth[:2])),
                         "goal_error": float(np.linalg.norm(estimated[7:9] - truth[7:9])),
                         "hand_to_object": float(np.linalg.norm(hand - truth[:2])),
                         "hand_to_estimate": float(np.linalg.norm(hand - estimated[:2]))})  # fmt: skip
        return driver.act(env, {**observation, "environment_state": estimated if told == "estimated" else truth})

    horizon = min(env.spec_task.max_steps, max_steps or env.spec_task.max_steps)
    episode = run_episode(env, act, seed, max_steps=horizon, reset=lambda env: driver.reset())
    env.close()
    return {"suite": suite, "task_id": task_id, "seed": seed, "told": told,
            "success": bool(episode.info.get("is_success", False)), "rows": rows}  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    import torch

    from experiments.pose_probe import PoseEstimate
    from lerobot_saivla.eval.runner import PolicyDriver

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True, help="A checkpoint trained with the environment state.")
    parser.add_argument("--estimator", type=Path, required=True, help="experiments.pose_estimator's safetensors.")
    parser.add_argument("--episodes", type=parse_episode, nargs="+", required=True, help="SUITE:TASK:SEED:TOLD")
    parser.add_argument("--every", type=int, default=20, help="Trace every N control steps.")
    parser.add_argument("--image-size", type=int, nargs=2, default=[64, 64])
    parser.add_argument("--max-steps", type=int, default=None, help="Cut each episode short (default: its horizon).")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="estimator_trace")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    estimate = PoseEstimate(args.estimator)
    drivers = {}
    episodes = []
    for suite, task_id, seed, told in args.episodes:
        if suite not in drivers:
            drivers[suite] = PolicyDriver(args.policy_path, suite, tuple(args.image_size))
        episodes.append(trace_episode(drivers[suite], estimate, suite, task_id, seed, told, args.every,
                                      tuple(args.image_size), args.max_steps))  # fmt: skip
    lines = [
        f"# {args.name}: the estimator's error along closed-loop episodes",
        "",
        f"Command: `{command_line()}`  ",
        f"Checkpoint `{args.policy_path}`, estimator `{args.estimator}`. Every {args.every} control steps: the "
        "estimator's horizontal error on the object and on the goal, and the task hand's (grasp centre's) horizontal "
        "distance to the true object and to the estimated one, cm. The policy is told the truth or the estimate.",
    ]
    for episode in episodes:
        lines += ["", f"## {episode['suite']}/{episode['task_id']} seed {episode['seed']}, told the "
                  f"{episode['told']}: {'success' if episode['success'] else 'failure'}", "",
                  "| step | object error | goal error | hand → true object | hand → estimated object |",
                  "| --- | --- | --- | --- | --- |"]  # fmt: skip
        for row in episode["rows"]:
            lines.append(f"| {row['step']} | {100 * row['object_error']:.1f} | {100 * row['goal_error']:.1f} | "
                         f"{100 * row['hand_to_object']:.1f} | {100 * row['hand_to_estimate']:.1f} |")  # fmt: skip
    report = {"command": command_line(), "policy_path": args.policy_path, "estimator": str(args.estimator),
              "episodes": episodes}  # fmt: skip
    write_report(args.output_dir, args.name, report, "\n".join(lines) + "\n")
    return report


if __name__ == "__main__":
    main()
