"""Question: are the trained policies' failures "right but too slow", and where do they stall?

Result: not too slow: neither the 74-minute start checkpoint nor DAgger round 2's control succeeds in any of its 30
episodes even with twice the horizon; the round-2 control starts closing its hand 1.5–2.4× later than the expert
(put_in_pot 1: 4.1×), mostly without having come within 3 cm, and on move_by_distance 0 and 2 the workspace guard
holds its arm pressed onto the table on a median 168 / 122 of 360 steps (experiments/results/phase_timing.md).

    python -m experiments.phase_timing --policy-path $RUNS/start_2050_sd <round-2 control>/pretrained_model \
        --labels start round2_control --tasks move_by_distance:0,1,2 put_in_pot:0,1,2 --episodes 5 --horizon-factor 2

When the task phases happen: steps to reach the object, to start closing the hand and to succeed, expert vs
checkpoints, on the evaluation seeds and past the task's horizon.

Closest approach says how near a policy gets, not when. The horizon of each task leaves the scripted expert ~1.6×
its own time (move_by_distance: done by step ~225 of 360), and the ternary oracle's ``ternary_half_step`` row shows
that the right motions at half the expert's speed succeed nowhere (0 %). This experiment plays the expert and each
checkpoint (`PolicyDriver`: processed as `saivla eval` processes them) on the evaluation seeds (run r, episode e →
seed 1000·r + e) for ``--horizon-factor`` × each task's horizon and records per episode:

- reach step: the first step the grasp centre is within ``--reach-cm`` of the object;
- close step: the first step the task arm's hand is more than 5 mm short of fully open (the grasp starts);
- success step: the step the env reports success (it ends the episode there);
- closest approach within the task's horizon, and the hand–object distance every 5 steps (the plot);
- guarded steps: steps within the horizon on which the env's workspace guard held an arm back (a hand pressed
  onto the table floor: the guard shortens the arm's whole step, so a policy that keeps pushing down stalls there).

Success within the horizon is `saivla eval`'s success; success within factor × horizon says how many failures are
"too slow" rather than "wrong". The ratios divide a checkpoint's median reach / close step by the expert's on the
same tasks and seeds. ``--policy-override`` changes config fields of the checkpoints before they are built, as for
`saivla eval` (e.g. ``entropy_cap=1.0986``: ln 3, the cap never holds a step).
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

import numpy as np

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report
from lerobot_saivla.utils.io import atomic_savefig

os.environ.setdefault("MUJOCO_GL", "egl")

TRACE_EVERY = 5  # steps between the stored hand–object distances
CLOSING_MARGIN = 0.005  # m short of fully open that counts as closing


def run_episode(env, act, seed: int, steps: int, reach_m: float, reset=None) -> dict:
    """One episode of ``steps`` control steps (or until the env ends it), ``act(env, observation, step)`` choosing
    the 16-D target; ``reset(env)`` (e.g. the expert's planning, a policy's reset) runs once the env is reset.
    Returns the phase steps (None where a phase never happened) and the distance trace."""
    from lerobot_saivla.robot.model import GRIPPER_OPEN, HAND_INDEX
    from lerobot_saivla.rollout import run_episode as rollout

    hand = HAND_INDEX[env.spec_task.arm]
    horizon = env.spec_task.max_steps
    record = {"seed": seed, "reach_step": None, "close_step": None, "success_step": None, "diverged": False}
    progress = {"closest": np.inf, "guarded": 0, "trace": []}  # within the horizon: closest distance, guarded steps

    def observe(transition) -> None:
        step, info, observation = transition.step, transition.infos[0], transition.next_observations[0]
        distance = float(info["hand_object_distance"])
        if step < horizon:
            progress["closest"] = min(progress["closest"], distance)
            progress["guarded"] += bool(info["workspace_violation"])
        if step % TRACE_EVERY == 0:
            progress["trace"].append(round(distance, 4))
        if record["reach_step"] is None and distance < reach_m:
            record["reach_step"] = step
        if record["close_step"] is None and observation["agent_pos"][hand] < GRIPPER_OPEN - CLOSING_MARGIN:
            record["close_step"] = step
        if info["is_success"]:
            record["success_step"] = step
        if transition.terminated[0]:
            record["diverged"] = bool(info.get("physics_diverged", False))

    episode = rollout(env, act, seed, max_steps=steps, reset=reset, observers=[observe])
    success_step = record["success_step"]
    record.update(
        closest_approach=min(float(episode.reset_info["hand_object_distance"]), progress["closest"]),
        guarded_steps=progress["guarded"],
        success=success_step is not None and success_step < horizon,
        success_extended=success_step is not None,
        trace=progress["trace"],
    )
    return record


def summarize(records: list[dict], horizon: int) -> dict:
    """Per task and controller: success rates, median phase steps over the episodes that reached them."""

    def median_of(key):
        values = [r[key] for r in records if r[key] is not None]
        return (statistics.median(values) if values else None), len(values)

    summary = {"episodes": len(records), "horizon": horizon}
    summary["success"] = statistics.mean(r["success"] for r in records)
    summary["success_extended"] = statistics.mean(r["success_extended"] for r in records)
    summary["closest_approach"] = statistics.median(r["closest_approach"] for r in records)
    summary["guarded_steps"] = statistics.median(r["guarded_steps"] for r in records)
    for key in ("reach_step", "close_step", "success_step"):
        summary[key], summary[key.replace("_step", "_count")] = median_of(key)
    return summary


def ratio(policy_value, expert_value):
    """Policy / expert median step, None where either never happened."""
    return None if policy_value is None or not expert_value else policy_value / expert_value


def plot(rows: list[dict], tasks: list[tuple[str, int]], path: Path) -> None:
    """Median hand–object distance over the steps, one panel per task, one line per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
    for axis, (suite, task_id) in zip(axes[0], tasks, strict=True):
        for row in (r for r in rows if (r["suite"], r["task_id"]) == (suite, task_id)):
            length = max(len(e["trace"]) for e in row["episode_records"])
            padded = [e["trace"] + [np.nan] * (length - len(e["trace"])) for e in row["episode_records"]]
            median = np.nanmedian(np.array(padded, dtype=float), axis=0) * 100  # cm; NaN once every episode ended
            axis.plot(np.arange(length) * TRACE_EVERY, median, label=row["controller"])
        horizon = next(r["horizon"] for r in rows if (r["suite"], r["task_id"]) == (suite, task_id))
        axis.axvline(horizon, color="grey", linestyle="--", linewidth=1)
        axis.set_title(f"{suite}/{task_id} (dashed: horizon)")
        axis.set_xlabel("control step")
        axis.set_ylabel("hand–object distance cm (median)")
        axis.set_ylim(bottom=0)
    axes[0][0].legend()
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", nargs="*", default=[], help="Checkpoints (pretrained_model folders).")
    parser.add_argument("--labels", nargs="*", default=None, help="One per --policy-path (default: policy_i).")
    parser.add_argument("--tasks", nargs="+", default=["move_by_distance:0,1,2"], help="SUITE:ID,ID,...")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=5, help="Per task and run (seeds 1000·run + episode).")
    parser.add_argument("--horizon-factor", type=float, default=2.0, help="Episodes run this × the task horizon.")
    parser.add_argument("--reach-cm", type=float, default=3.0)
    parser.add_argument(
        "--policy-override",
        nargs="*",
        default=[],
        metavar="NAME=VALUE",
        help="Config fields of every checkpoint, JSON values (as `saivla eval --policy-override`).",
    )
    parser.add_argument("--image-size", type=int, nargs=2, default=[256, 256])
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="phase_timing")
    args = parser.parse_args()
    labels = args.labels or [f"policy_{i}" for i in range(len(args.policy_path))]
    if len(labels) != len(args.policy_path):
        raise SystemExit(f"--labels needs one label per --policy-path: {len(args.policy_path)} paths, {labels}.")
    if args.horizon_factor < 1:
        raise SystemExit(f"--horizon-factor must be >= 1 (1: the task's own horizon); got {args.horizon_factor}.")

    import torch
    from tqdm import tqdm

    from lerobot_saivla.cli import parse_overrides
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.eval.runner import PolicyDriver
    from lerobot_saivla.recording.generate import parse_task_list

    torch.set_num_threads(1)
    overrides = parse_overrides(args.policy_override)
    tasks = [(suite, i) for suite, ids in parse_task_list(args.tasks)[0].items() for i in ids]
    seeds = [1000 * run + episode for run in range(args.runs) for episode in range(args.episodes)]
    controllers = ["expert", *labels]
    drivers = {}
    for suite in dict.fromkeys(suite for suite, _ in tasks):
        for label, path in zip(labels, args.policy_path, strict=True):
            drivers[label, suite] = PolicyDriver(path, suite, tuple(args.image_size), policy_overrides=overrides)
    rows = []
    progress = tqdm(total=len(tasks) * len(controllers) * len(seeds), desc="phase timing", unit="ep")
    for suite, task_id in tasks:
        env = SaiVLABimanualEnv(suite, task_id, *args.image_size)
        steps = round(args.horizon_factor * env.spec_task.max_steps)
        for controller in controllers:
            records = []
            if controller == "expert":
                expert = ScriptedExpert(env)
                act = lambda env, observation, step, expert=expert: expert.act()  # noqa: E731
                reset = lambda env, expert=expert: expert.reset()  # noqa: E731  (plans at reset)
            else:
                driver = drivers[controller, suite]
                act = lambda env, observation, step, driver=driver: driver.act(env, observation)  # noqa: E731
                reset = lambda env, driver=driver: driver.reset()  # noqa: E731
            for seed in seeds:
                records.append(run_episode(env, act, seed, steps, args.reach_cm / 100, reset))
                progress.update()
            rows.append({"suite": suite, "task_id": task_id, "controller": controller,
                         **summarize(records, env.spec_task.max_steps), "episode_records": records})  # fmt: skip
        env.close()
    progress.close()

    expert_rows = {(r["suite"], r["task_id"]): r for r in rows if r["controller"] == "expert"}
    for row in rows:
        expert = expert_rows[row["suite"], row["task_id"]]
        row["reach_ratio"] = ratio(row["reach_step"], expert["reach_step"])
        row["close_ratio"] = ratio(row["close_step"], expert["close_step"])

    def step(value, count, total):
        return "–" if value is None else f"{value:.0f} ({count}/{total})"

    def number(value, digits=2):
        return "–" if value is None else f"{value:.{digits}f}"

    checkpoints = dict(zip(labels, args.policy_path, strict=True))
    png = args.output_dir / f"{args.name}.png"
    args.output_dir.mkdir(parents=True, exist_ok=True)
    plot(rows, tasks, png)
    lines = [
        f"# {args.name}: when the phases happen, expert vs checkpoints",
        "",
        f"Command: `{command_line()}`  ",
        f"{len(seeds)} episodes per task and controller (seeds {seeds[0]}–{seeds[-1]}, as `saivla eval`), each run "
        f"for {args.horizon_factor:g} × the task's horizon; steps are medians over the episodes that reached the "
        f"phase (count in brackets), guarded steps the median count; reach: grasp centre within {args.reach_cm:g} "
        f"cm of the object; close: the task arm's hand {1000 * CLOSING_MARGIN:.0f} mm short of open. Policy "
        f"overrides: {overrides or 'none'}. "
        f"Checkpoints: {', '.join(f'{label} = `{path}`' for label, path in checkpoints.items())}. "
        f"Plot: `{png.name}`.",
        "",
        "| task | controller | success % (horizon) | success % (× factor) | reach step | close step | success step | "
        "closest approach cm (horizon) | guarded steps (horizon) | reach / expert | close / expert |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        n = row["episodes"]
        lines.append(
            f"| {row['suite']}/{row['task_id']} (horizon {row['horizon']}) | {row['controller']} | "
            f"{100 * row['success']:.0f} | {100 * row['success_extended']:.0f} | "
            f"{step(row['reach_step'], row['reach_count'], n)} | {step(row['close_step'], row['close_count'], n)} | "
            f"{step(row['success_step'], row['success_count'], n)} | {100 * row['closest_approach']:.1f} | "
            f"{row['guarded_steps']:.0f} | "
            f"{number(row['reach_ratio'])} | {number(row['close_ratio'])} |"
        )
    report = {"command": command_line(), "seeds": seeds, "horizon_factor": args.horizon_factor,
              "reach_cm": args.reach_cm, "policy_overrides": overrides,
              "checkpoints": checkpoints, "rows": rows, "plot": png.name}  # fmt: skip
    write_report(args.output_dir, args.name, report, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
