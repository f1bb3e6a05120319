"""Question: what progress does a policy that ignores its observations reach — the level a trained policy's closest
approach must be read against?

Result: the per-step mean of the demonstrations, replayed open loop on the evaluation seeds, brings a hand within 8.5 /
4.6 cm of the cube (median closest approach, put_in_pot / move_by_distance suite means; a random demonstration
replayed: 9.4 / 5.4 cm), closer than `saivla` (37 / 28 cm) or ACT (15 / 12 cm) got after 180 CPU-minutes of training;
0 % success (experiments/results/blind_replay.md).

    python -m experiments.blind_replay --dataset-root $RUNS/standard_256 --runs 1 --episodes 5

Blind baselines for the progress metrics: what a policy that ignores its observations reaches.

A trained policy's "closest approach" (median over episodes of the minimum grasp-centre–cube distance) only means
something next to what no perception at all gives. Two open-loop controllers, each played on the evaluation seeds
of `saivla eval` (run r, episode e → seed 1000·r + e: the same initial scenes a checkpoint is evaluated on):

- ``mean_trajectory``: the per-step mean of the task's training actions (episodes that ended hold their last
  action), the best observation-blind target sequence under a squared error — what a behaviour-cloned policy that
  learnt nothing from its images and state converges to;
- ``random_demo``: one training episode of the task, drawn per evaluation episode, replayed step by step (right for
  the scene it was recorded in, not for this one).
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

import numpy as np

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")

CONTROLLERS = ("mean_trajectory", "random_demo")


def task_actions(dataset_root: Path) -> dict[tuple[str, int], list[np.ndarray]]:
    """(suite, task id) → the (T_i, D) action arrays of its episodes, read from the LeRobot dataset's parquet files
    and the generator's ``meta/saivla.json`` (tasks share instructions: put_in_pot 0 and 1 both say "put the red cube
    into the pot", one solved by the left arm, the other by the right)."""
    import pandas as pd

    from lerobot_saivla.utils.dataset import load_saivla_meta

    meta = load_saivla_meta(dataset_root)
    if not meta or not meta.get("episodes"):
        raise SystemExit(f"{dataset_root} has no meta/saivla.json episode list; pass a `saivla generate` dataset.")
    task_of = {e["episode_index"]: (e["suite"], int(e["task_id"])) for e in meta["episodes"]}
    frames = pd.concat(pd.read_parquet(path) for path in sorted((dataset_root / "data").glob("*/*.parquet")))
    episodes: dict[tuple[str, int], list[np.ndarray]] = {}
    for index, episode in frames.sort_values("index").groupby("episode_index"):
        episodes.setdefault(task_of[int(index)], []).append(np.stack(episode["action"].to_numpy()).astype(np.float64))
    return episodes


def mean_trajectory(episodes: list[np.ndarray], horizon: int) -> np.ndarray:
    """(horizon, D) per-step mean over the episodes, each padded with its last action. Episodes (T_i, D)."""
    padded = [np.concatenate([e, np.repeat(e[-1:], max(horizon - len(e), 0), axis=0)])[:horizon] for e in episodes]
    return np.mean(padded, axis=0)


def run_episode(suite: str, task_id: int, seed: int, actions: np.ndarray, env=None) -> dict:
    """Play a (T, D) target sequence open loop (holding its last target), returning the eval runner's metrics.
    ``env``: a `SaiVLABimanualEnv` of that task to reuse (reset here); default: a fresh one, closed after."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv

    own = env is None
    env = env or SaiVLABimanualEnv(suite, task_id, 16, 16)  # the observation is never looked at: tiny renders
    result = run_controller(env, seed, lambda env, observation, step: actions[min(step, len(actions) - 1)],
                            env.spec_task.max_steps)  # fmt: skip
    if own:
        env.close()
    return result


def run_controller(env, seed: int, act, max_steps: int) -> dict:
    """One episode of ``act(env, observation, step) -> (D,) target`` in ``env`` (reset here with ``seed``): `saivla
    eval`'s episode record (`EpisodeMetrics`: progress short of success, jitter, ...), with the success and position
    error of the episode's last step (also when ``max_steps`` cut it)."""
    from lerobot_saivla.eval.metrics import EpisodeMetrics
    from lerobot_saivla.rollout import run_episode as rollout

    metrics = EpisodeMetrics(1)
    episode = rollout(env, act, seed, max_steps=max_steps, observers=[metrics])
    record = metrics.records([episode])[0]
    return {**record, "success": bool(episode.info["is_success"]), "position_error": episode.info.get("position_error")}


def median_or_none(values: list) -> float | None:
    """The median of the values that are not None; None if there are none."""
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, required=True)
    parser.add_argument("--tasks", nargs="+", default=["put_in_pot:0,1,2", "move_by_distance:0,1,2"],
                        help="SUITE:ID,ID,... as for `saivla eval`.")  # fmt: skip
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=5, help="Per task and run (seeds 1000·run + episode).")
    parser.add_argument("--seed", type=int, default=0, help="Draws the random_demo episodes.")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="blind_replay")
    args = parser.parse_args()

    from tqdm import tqdm

    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.tasks import get_task
    from lerobot_saivla.recording.generate import parse_task_list

    tasks = [(suite, i) for suite, ids in parse_task_list(args.tasks)[0].items() for i in ids]
    demos = task_actions(args.dataset_root)
    generator = np.random.default_rng(args.seed)
    rows, progress = [], tqdm(total=len(tasks) * len(CONTROLLERS) * args.runs * args.episodes, desc="blind replay")
    for suite, task_id in tasks:
        spec = get_task(suite, task_id)
        episodes = demos.get((suite, task_id))
        if not episodes:
            raise SystemExit(
                f"The dataset {args.dataset_root} has no episode of {suite}:{task_id}; it has "
                f"{', '.join(f'{s}:{i}' for s, i in sorted(demos))}. Pass tasks it was generated with."
            )
        mean = mean_trajectory(episodes, spec.max_steps)
        env = SaiVLABimanualEnv(suite, task_id, 16, 16)  # one per task, reset per episode (as `saivla eval`)
        for controller in CONTROLLERS:
            results = []
            for run in range(args.runs):
                for episode in range(args.episodes):
                    actions = mean if controller == "mean_trajectory" else episodes[generator.integers(len(episodes))]
                    results.append(run_episode(suite, task_id, 1000 * run + episode, actions, env))
                    progress.update()
            rows.append({"suite": suite, "task_id": task_id, "controller": controller, "demos": len(episodes),
                         "episodes": len(results), "success": statistics.mean(r["success"] for r in results),
                         **{key: median_or_none([r.get(key) for r in results]) for key in
                            ("position_error", "closest_approach", "object_moved", "object_lifted")}})  # fmt: skip
        env.close()
    progress.close()

    def cm(value):
        return "–" if value is None else f"{100 * value:.1f}"

    lines = [
        f"# {args.name}: observation-blind controllers on the evaluation seeds",
        "",
        f"Command: `{command_line()}`  ",
        f"Dataset `{args.dataset_root}`; {args.runs} run(s) × {args.episodes} episodes per task (seeds 1000·run + "
        "episode, as `saivla eval`); medians over the episodes. mean_trajectory: the per-step mean of the task's "
        "training actions; random_demo: a training episode of the task replayed open loop.",
        "",
        "| task | controller | demos | success % | position error cm | closest approach cm | object moved cm | "
        "object lifted cm |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['suite']}/{row['task_id']} | {row['controller']} | {row['demos']} | {100 * row['success']:.0f} | "
            f"{cm(row['position_error'])} | {cm(row['closest_approach'])} | {cm(row['object_moved'])} | "
            f"{cm(row['object_lifted'])} |"
        )
    lines += ["", "Suite means of the closest approach (cm):", ""]
    for controller in CONTROLLERS:
        for suite in dict.fromkeys(suite for suite, _ in tasks):
            values = [r["closest_approach"] for r in rows if r["suite"] == suite and r["controller"] == controller]
            values = [v for v in values if v is not None]
            if values:
                lines.append(f"- {suite}, {controller}: {100 * statistics.mean(values):.1f}")
    write_report(args.output_dir, args.name, {"command": command_line(), "rows": rows}, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
