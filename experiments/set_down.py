"""Question: where does a policy's move_by_distance set-down go wrong: does it carry the object to the wrong place,
let go of it too high or while moving, or disturb it after letting go?

The task needs the object within 1 cm of its target (`MOVE_TOLERANCE`), released and at rest. A policy that grasps,
lifts and carries but ends 3–9 cm off (R1 in docs/experiments.md) can lose those centimetres at three moments, and
each points at a different part of the action interface:

- **carry**: the object never comes within the tolerance of the target above the table (the smallest horizontal
  error while carried) — where the policy steers the grasp centre (position tokens, the re-anchored executor);
- **release**: it was over the target but the hand opens too high or while moving (the error, height and speed at
  the release step) — when the hand token fires relative to the descent;
- **after**: it was released within the tolerance and then knocked or slid off (final minus release error).

This experiment plays the scripted expert and each checkpoint (`PolicyDriver`, processed as `saivla eval` processes
them, in the checkpoint's own action mode, with the privileged environment state) on the evaluation seeds (run r,
episode e → seed 1000·r + e) for each task's horizon and records per episode: the carry steps (object lifted
≥ ``--lift-cm``), the smallest horizontal object–target error while carried, the release step (the task arm's hand
opens ≥ 1 mm past its narrowest opening while carrying), the object's horizontal error, height above its rest and
speed there, the final error and success. Each failed episode that carried the object is then attributed to the
first moment that missed: carry; release (over the target but let go off it, ≥ ``--release-height-cm`` high, faster
than ``--release-speed`` m/s, or never); after (released within the tolerance, ended outside).

    python -m experiments.set_down --policy-path pretrained/ladder-r1-pose-ee-swa/pretrained_model --labels r1_swa \\
        --tasks move_by_distance:0,1,2 --episodes 10 --image-size 64 64
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

import numpy as np

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")

OPENING_MARGIN = 0.001  # m past the narrowest carry opening that is letting go (the expert: 1.4 mm at success)
CAUSES = ("success", "no_carry", "carry", "release", "after")


def hand_index(env) -> int:
    """Index of the task arm's hand opening in ``agent_pos`` for the env's action mode."""
    from lerobot_saivla.robot.model import EE_HAND_INDEX, HAND_INDEX

    return (EE_HAND_INDEX if env.action_mode == "end_effector" else HAND_INDEX)[env.spec_task.arm]


def measure_episode(env, act, seed: int, lift_m: float, reset=None) -> dict:
    """One episode for the task's horizon; ``act(env, observation, step)`` chooses the action in the env's mode.
    Returns the set-down measurements (m, m/s; None where a phase never happened)."""
    from lerobot_saivla.robot.model import CONTROL_FPS
    from lerobot_saivla.rollout import run_episode as rollout

    hand = hand_index(env)
    displacement = np.asarray(env.spec_task.displacement, dtype=float)  # (2,) the commanded move on the table
    direction = displacement / np.linalg.norm(displacement)
    record = {"seed": seed, "carry_steps": 0, "carry_start": None, "closest_carried_error": None,
              "closest_along": None, "closest_across": None,
              "release_step": None, "release_error": None, "release_height": None, "release_speed": None}  # fmt: skip
    carry = {"narrowest": np.inf}

    def observe(transition) -> None:
        info, before, after = transition.infos[0], transition.observations[0], transition.next_observations[0]
        position, goal = after["environment_state"][:3], after["environment_state"][7:10]  # (3,) object, target
        error = float(np.linalg.norm(position[:2] - goal[:2]))
        lifted = info["object_lift"] >= lift_m
        opening = float(after["agent_pos"][hand])
        if lifted and record["release_step"] is None:
            record["carry_steps"] += 1
            record["carry_start"] = transition.step if record["carry_start"] is None else record["carry_start"]
            best = record["closest_carried_error"]
            if best is None or error < best:  # where the object passes nearest the target: short / long, aside
                offset = position[:2] - goal[:2]
                record.update(closest_carried_error=error, closest_along=float(offset @ direction),
                              closest_across=float(abs(offset @ np.array([-direction[1], direction[0]]))))  # fmt: skip
            carry["narrowest"] = min(carry["narrowest"], opening)
        if (record["carry_start"] is not None and record["release_step"] is None
                and opening >= carry["narrowest"] + OPENING_MARGIN):  # fmt: skip
            speed = float(np.linalg.norm(position - before["environment_state"][:3])) * CONTROL_FPS  # over the step
            record.update(release_step=transition.step, release_error=error,
                          release_height=float(info["object_lift"]), release_speed=speed)  # fmt: skip

    episode = rollout(env, act, seed, max_steps=env.spec_task.max_steps, reset=reset, observers=[observe])
    record.update(success=bool(episode.info.get("is_success", False)),
                  final_error=float(episode.info["position_error"]), steps=episode.steps)  # fmt: skip
    return record


def attribute(record: dict, tolerance: float, release_height: float, release_speed: float) -> str:
    """The first moment of the set-down that missed (`CAUSES`)."""
    if record["success"]:
        return "success"
    if record["carry_start"] is None:
        return "no_carry"
    if record["closest_carried_error"] > tolerance:
        return "carry"
    if (record["release_step"] is None or record["release_error"] > tolerance
            or record["release_height"] > release_height or record["release_speed"] > release_speed):  # fmt: skip
        return "release"
    return "after"


def summarize(records: list[dict]) -> dict:
    """Medians over the episodes where a quantity exists, the cause counts."""

    def median(key):
        values = [r[key] for r in records if r[key] is not None]
        return (statistics.median(values) if values else None), len(values)

    summary = {"episodes": len(records), "success": statistics.mean(r["success"] for r in records)}
    for key in ("closest_carried_error", "closest_along", "closest_across", "release_error", "release_height",
                "release_speed", "final_error",
                "release_step", "carry_start"):  # fmt: skip
        summary[key], summary[f"{key}_count"] = median(key)
    summary["causes"] = {cause: sum(r["cause"] == cause for r in records) for cause in CAUSES}
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", nargs="*", default=[], help="Checkpoints (pretrained_model folders).")
    parser.add_argument("--labels", nargs="*", default=None, help="One per --policy-path (default: policy_i).")
    parser.add_argument("--tasks", nargs="+", default=["move_by_distance:0,1,2"], help="move_by_distance:ID,ID,...")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=10, help="Per task and run (seeds 1000·run + episode).")
    parser.add_argument("--lift-cm", type=float, default=2.0, help="Object height above its rest that is carrying.")
    parser.add_argument("--release-height-cm", type=float, default=3.0, help="Higher than this is a drop.")
    parser.add_argument("--release-speed", type=float, default=0.05, help="m/s; faster than this is a throw.")
    parser.add_argument("--action-mode", choices=["joint", "end_effector"], default="end_effector",
                        help="The expert's mode when no checkpoint is given (else the checkpoints').")  # fmt: skip
    parser.add_argument("--policy-override", nargs="*", default=[], metavar="NAME=VALUE",
                        help="Config fields of every checkpoint, JSON values (e.g. n_action_steps=10).")  # fmt: skip
    parser.add_argument("--image-size", type=int, nargs=2, default=[64, 64])
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="set_down")
    args = parser.parse_args()
    labels = args.labels or [f"policy_{i}" for i in range(len(args.policy_path))]
    if len(labels) != len(args.policy_path):
        raise SystemExit(f"--labels needs one label per --policy-path: {len(args.policy_path)} paths, {labels}.")

    import torch
    from tqdm import tqdm

    from lerobot_saivla.cli import parse_overrides
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.envs.tasks import MOVE_TOLERANCE
    from lerobot_saivla.eval.runner import EvalConfig, PolicyDriver, checkpoint_action_mode
    from lerobot_saivla.recording.generate import parse_task_list

    torch.set_num_threads(1)
    suites = parse_task_list(args.tasks)[0]
    if set(suites) != {"move_by_distance"}:
        raise SystemExit(f"--tasks must be move_by_distance tasks (the set-down to a target); got {sorted(suites)}.")
    tasks = [("move_by_distance", i) for i in suites["move_by_distance"]]
    seeds = [1000 * run + episode for run in range(args.runs) for episode in range(args.episodes)]
    modes = {
        checkpoint_action_mode(EvalConfig(policy_path=str(p), output_dir=Path("unused"))) for p in args.policy_path
    }
    if len(modes) > 1:
        raise SystemExit(f"The checkpoints act in different action modes ({sorted(modes)}); compare one mode a run.")
    mode = modes.pop() if modes else args.action_mode
    overrides = parse_overrides(args.policy_override)
    drivers = {label: PolicyDriver(path, "move_by_distance", tuple(args.image_size), policy_overrides=overrides)
               for label, path in zip(labels, args.policy_path, strict=True)}  # fmt: skip
    thresholds = (MOVE_TOLERANCE, args.release_height_cm / 100, args.release_speed)
    rows = []
    progress = tqdm(total=len(tasks) * (1 + len(labels)) * len(seeds), desc="set-down", unit="ep")
    for suite, task_id in tasks:
        env = SaiVLABimanualEnv(suite, task_id, *args.image_size, environment_state=True, action_mode=mode)
        for controller in ["expert", *labels]:
            if controller == "expert":
                expert = ScriptedExpert(env)
                act = lambda env, observation, step, expert=expert: expert.act()  # noqa: E731
                reset = lambda env, expert=expert: expert.reset()  # noqa: E731  (plans at reset)
            else:
                driver = drivers[controller]
                act = lambda env, observation, step, driver=driver: driver.act(env, observation)  # noqa: E731
                reset = lambda env, driver=driver: driver.reset()  # noqa: E731
            records = []
            for seed in seeds:
                record = measure_episode(env, act, seed, args.lift_cm / 100, reset)
                record["cause"] = attribute(record, *thresholds)
                records.append(record)
                progress.update()
            rows.append({"suite": suite, "task_id": task_id, "controller": controller, **summarize(records),
                         "episode_records": records})  # fmt: skip
        env.close()
    progress.close()

    def cm(value):
        return "–" if value is None else f"{100 * value:.1f}"

    checkpoints = dict(zip(labels, args.policy_path, strict=True))
    lines = [
        f"# {args.name}: where the move_by_distance set-down goes wrong, expert vs checkpoints",
        "",
        f"Command: `{command_line()}`  ",
        f"{len(seeds)} episodes per task and controller (seeds {seeds[0]}–{seeds[-1]}, as `saivla eval`), "
        f"{mode} action mode, each task's horizon. Carried: object ≥ {args.lift_cm:g} cm above its rest; release: "
        f"the task arm's hand {1000 * OPENING_MARGIN:.0f} mm wider than its narrowest carry opening. Errors: the "
        f"object centre's horizontal distance to the target, cm (tolerance {100 * MOVE_TOLERANCE:g}); medians over "
        f"the episodes with the phase; along: the nearest point's offset along the commanded move (negative: short "
        f"of the target), aside: across it. Failure causes (first moment that missed): carry = never within the "
        f"tolerance while carried; release = let go off the target, ≥ {args.release_height_cm:g} cm high or faster "
        f"than {args.release_speed:g} m/s; after = released within the tolerance, ended outside. "
        f"Policy overrides: {overrides or 'none'}. "
        f"Checkpoints: {', '.join(f'{label} = `{path}`' for label, path in checkpoints.items()) or 'none'}.",
        "",
        "| task | controller | success % | closest carried error (along / aside) | release error | release height | "
        "release speed m/s | final error | carry start / release step | no carry / carry / release / after |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        causes = row["causes"]
        speed = "–" if row["release_speed"] is None else f"{row['release_speed']:.3f}"
        steps = "/".join("–" if row[k] is None else f"{row[k]:.0f}" for k in ("carry_start", "release_step"))
        lines.append(
            f"| {row['suite']}/{row['task_id']} | {row['controller']} | {100 * row['success']:.0f} | "
            f"{cm(row['closest_carried_error'])} ({cm(row['closest_along'])} / {cm(row['closest_across'])}) | "
            f"{cm(row['release_error'])} | {cm(row['release_height'])} | "
            f"{speed} | {cm(row['final_error'])} | {steps} | "
            f"{causes['no_carry']} / {causes['carry']} / {causes['release']} / {causes['after']} |"
        )
    report = {"command": command_line(), "seeds": seeds, "action_mode": mode, "lift_cm": args.lift_cm,
              "release_height_cm": args.release_height_cm, "release_speed": args.release_speed,
              "policy_overrides": overrides, "checkpoints": checkpoints, "rows": rows}  # fmt: skip
    write_report(args.output_dir, args.name, report, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
