"""Question: does a policy given the privileged object pose steer by it — and by the right parts of it?

R1 (docs/experiments.md) is told the object's pose and the goal (`observation.environment_state`: position,
quaternion w x y z, goal position) and still misses move_by_distance grasps by centimetres. This experiment asks the
policy counterfactual questions: each episode is played once with the truth and once per *lie*, a change to the
environment state the policy is shown (the scene, the images and the robot state stay true):

- ``x+4cm`` / ``y+4cm``: the object and the goal reported 4 cm further along x / y (a policy that reads the pose
  moves its grasp by the same 4 cm);
- ``goal_x+4cm`` / ``goal_y+4cm``: only the goal moved (a policy that carries to the goal it is told sets the object
  down 4 cm further along that axis);
- ``error1cm`` / ``error2cm``: what a pose estimator from pixels would tell: the object and the goal each reported
  1 / 2 cm off horizontally, in their own direction drawn per episode (`estimator_offsets`), for the whole episode
  (does the policy still succeed with an estimated pose instead of the true one?);
- ``estimated``: what a trained visual estimator (`experiments/pose_estimator.py`, ``--estimator``) reads from the
  episode's main view at each step, the whole environment state; ``estimated_object`` / ``estimated_goal``: only
  the object's pose / only the goal read so, the rest the truth (which part of the estimate costs the success);
  ``held_goal``: the goal read on the episode's first view and held (as `estimator_goal_hold_chunks=1`), the rest true;
  ``tracked_object``: the object's pose read once a chunk, its position carried with the hand that holds it
  (`lerobot_saivla.estimator.ObjectInHandTracker`, from the robot state), the goal true; ``tracked_held_goal``: the
  same with the goal read on the first view and held (everything from the view and the robot state);
- ``yaw_mirrored``: the object's yaw reported with the opposite sign (quaternion z negated); ``yaw_zero``: reported
  as 0 (identity quaternion). The grasp position should not depend on the yaw at all: the scripted expert grasps at
  the object's centre whatever its yaw.

Per episode it records the grasp point — the task arm's grasp centre (its TCP site) at the first step its hand is
``--close-mm`` narrower than at reset — and where the policy was told the object was then and where it really was,
whether the object was lifted ≥ 2 cm, where it ended (horizontally, at the episode's end) and success. Per task and
lie: the median horizontal distance from the grasp point to the told and to the true object, the median shift of the
grasp point and of the object's end against the same seed's truth episode (x, y), and, for the truth, the
least-squares slope of the grasp error (x, y) against the object's yaw (cm per 10°) with its correlation: a position
error that follows the yaw is a confusion the policy learned, not noise.

    python -m experiments.pose_probe --policy-path pretrained/ladder-r1-pose-ee-anneal/pretrained_model \\
        --tasks move_by_distance:0,1,2 --episodes 10 --name pose_probe_r1_anneal
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report
from lerobot_saivla.robot.kinematics import quaternion_yaw as yaw_of

os.environ.setdefault("MUJOCO_GL", "egl")

LIES = ("truth", "x+4cm", "y+4cm", "yaw_mirrored", "yaw_zero", "goal_x+4cm", "goal_y+4cm", "error1cm", "error2cm",
        "estimated", "estimated_object", "estimated_goal", "held_goal", "tracked_object",
        "tracked_held_goal")  # fmt: skip
# The estimator's reading: all, the object, the goal; the goal read on the episode's first view and held; the object
# carried with the hand that holds it (`ObjectInHandTracker`), the goal true or held.
ESTIMATED = ("estimated", "estimated_object", "estimated_goal", "held_goal", "tracked_object", "tracked_held_goal")
TRACKED = ("tracked_object", "tracked_held_goal")
READ_EVERY = 20  # the tracked lies read the view once a chunk (the probed checkpoints' 20 steps), as a policy would
OBJECT_POSE, GOAL = slice(0, 7), slice(7, 10)
SHIFT_M = 0.04
LIFT_M = 0.02  # object height above its rest that counts as lifted (as experiments/set_down.py)
ERROR_M = {"error1cm": 0.01, "error2cm": 0.02}  # a pose estimator's error: see `estimator_offsets`


def estimator_offsets(seed: int, size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal (x, y) errors of an imperfect object / goal estimator in episode ``seed``: each ``size_m`` long,
    in its own direction drawn from the seed (the same for every checkpoint), constant over the episode (a bias,
    the harder case for a closed loop: per-step noise would average out)."""
    angles = np.random.default_rng(10_000 + seed).uniform(0.0, 2 * math.pi, size=2)
    return tuple(size_m * np.array([math.cos(a), math.sin(a)], dtype=np.float32) for a in angles)


class PoseEstimate:
    """The ``estimated`` lie: `experiments.pose_estimator`'s saved `StateEstimator` reads the environment state from
    the episode's main view (uint8 (H, W, 3)) — what a policy would be told by a visual estimator, not the sim."""

    def __init__(self, path: Path) -> None:
        from lerobot_saivla.estimator import load_estimator

        self.model, self.mean, self.std = load_estimator(path)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        from lerobot_saivla.estimator import physical_estimate, to_batch
        from lerobot_saivla.robot.model import OBJECT_QUATERNION

        return physical_estimate(self.model, to_batch(image[None]), self.mean, self.std, OBJECT_QUATERNION)[0].numpy()


def tell(environment_state: np.ndarray, lie: str, seed: int = 0, image=None, estimator=None) -> np.ndarray:
    """The environment state the policy is shown under ``lie`` ((10,): position, quaternion w x y z, goal) in
    episode ``seed`` (the error lies' directions, `estimator_offsets`)."""
    told = np.array(environment_state, dtype=np.float32, copy=True)
    if lie == "truth":
        return told
    if lie in ESTIMATED:
        if estimator is None or image is None:
            raise ValueError(f"The {lie!r} lie needs the main view and an estimator (--estimator).")
        if lie == "held_goal":
            raise ValueError("The 'held_goal' lie holds the first view's reading: play it with measure_episode.")
        estimate = estimator(image)
        if lie == "estimated":
            return estimate
        part = OBJECT_POSE if lie == "estimated_object" else GOAL  # the rest stays the truth
        told[part] = estimate[part]
        return told
    if lie in ERROR_M:
        object_error, goal_error = estimator_offsets(seed, ERROR_M[lie])
        told[0:2] += object_error
        told[7:9] += goal_error
    elif lie in ("x+4cm", "y+4cm"):
        axis = 0 if lie == "x+4cm" else 1
        told[axis] += SHIFT_M  # the object ...
        told[7 + axis] += SHIFT_M  # ... and its goal: the same scene, moved
    elif lie in ("goal_x+4cm", "goal_y+4cm"):
        told[7 + (lie == "goal_y+4cm")] += SHIFT_M  # only the goal (move_by_distance's target, put_in_pot's pot)
    elif lie == "yaw_mirrored":
        told[6] = -told[6]  # (w, x, y, z) -> (w, x, y, -z): at rest (x = y = 0) the yaw's sign flips
    elif lie == "yaw_zero":
        told[3:7] = (1.0, 0.0, 0.0, 0.0)
    else:
        raise ValueError(f"Unknown lie {lie!r}; expected one of {LIES}.")
    return told


def tracked_state(observation: dict, step: int, lie: str, image: np.ndarray, estimator, held: dict) -> np.ndarray:
    """The environment state the tracked lies tell at ``step``: the view read every `READ_EVERY` steps (the object's
    position then carried by an `ObjectInHandTracker` fed the end-effector state every step), the goal true
    (``tracked_object``) or the first reading's (``tracked_held_goal``). ``held``: the episode's memory."""
    import torch

    from lerobot_saivla.estimator import ObjectInHandTracker, end_effector_hands

    agent = np.asarray(observation["agent_pos"], dtype=np.float32)
    if len(agent) != 14:
        raise ValueError(f"The tracked lies need an end-effector checkpoint (14-D state); this one has {len(agent)}.")
    centres, openings, axes = end_effector_hands(torch.from_numpy(agent)[None])  # (1, A, 3), (1, A), (1, A, 3)
    tracker = held.setdefault("tracker", ObjectInHandTracker())
    reading = None
    if step % READ_EVERY == 0 or "reading" not in held:
        reading = held["reading"] = estimator(image)
        held.setdefault("goal", reading[GOAL])
    position = tracker.update(centres, openings, None if reading is None else torch.from_numpy(reading[:3])[None],
                              axes)  # fmt: skip
    told = np.array(held["reading"], dtype=np.float32, copy=True)
    told[:3] = position[0].numpy()
    told[GOAL] = observation["environment_state"][GOAL] if lie == "tracked_object" else held["goal"]
    if tracker.holder[0] >= 0:  # the told position's horizontal error while carried so (m)
        truth = np.asarray(observation["environment_state"][:3])
        held.setdefault("carry_errors", []).append(float(np.linalg.norm(told[:2] - truth[:2])))
    return told


def measure_episode(env, act, seed: int, lie: str, close_m: float, reset=None, estimator=None) -> dict:
    """One episode for the task's horizon, ``act(env, observation, step)`` shown the environment state under
    ``lie`` (``estimator``: a `PoseEstimate`, for the ``estimated`` lie). Returns the grasp point and the told / true
    object positions there (m; None without a grasp)."""
    from experiments.set_down import hand_index
    from lerobot_saivla.rollout import run_episode as rollout

    hand, site = hand_index(env), env.index.tcp_sites[env.spec_task.arm]
    record = {"seed": seed, "lie": lie, "yaw": None, "grasp_step": None, "grasp": None, "told": None, "true": None,
              "lifted": False, "final": None}  # fmt: skip
    opening, last_told, held = {}, {}, {}

    def lying_act(env, observation, step):
        shown = dict(observation)
        image = observation["pixels"]["main"] if lie in ESTIMATED else None
        if lie in TRACKED:
            told = tracked_state(observation, step, lie, image, estimator, held)
        elif lie == "held_goal":  # the goal as the first view reads it, to the episode's end; the rest true
            if "goal" not in held:
                held["goal"] = tell(observation["environment_state"], "estimated_goal", seed, image, estimator)[GOAL]
            told = np.array(observation["environment_state"], dtype=np.float32, copy=True)
            told[GOAL] = held["goal"]
        else:
            told = tell(observation["environment_state"], lie, seed, image, estimator)
        shown["environment_state"] = last_told["state"] = told
        return act(env, shown, step)

    def observe(transition) -> None:
        after = transition.next_observations[0]
        state = after["environment_state"]
        record["yaw"] = yaw_of(state[3:7]) if record["yaw"] is None else record["yaw"]  # at the first step
        record["lifted"] |= transition.infos[0]["object_lift"] >= LIFT_M
        record["final"] = [float(v) for v in state[:2]]  # the object's latest position: its end, after the last step
        width = float(after["agent_pos"][hand])
        opening.setdefault("open", float(transition.observations[0]["agent_pos"][hand]))
        if record["grasp_step"] is None and width <= opening["open"] - close_m:
            record.update(grasp_step=transition.step, grasp=[float(v) for v in env.data.site_xpos[site][:2]],
                          told=[float(v) for v in (last_told["state"] if lie in ESTIMATED
                                                           else tell(state, lie, seed))[:2]],
                          true=[float(v) for v in state[:2]])  # fmt: skip

    episode = rollout(env, lying_act, seed, max_steps=env.spec_task.max_steps, reset=reset, observers=[observe])
    record["success"] = bool(episode.info.get("is_success", False))
    if lie in TRACKED:  # how long the tracker carried the object, and how far off it was then
        errors = held.get("carry_errors", [])
        record.update(tracked_steps=len(errors), tracked_error=float(np.median(errors)) if errors else None)
    return record


def yaw_slope(records: list[dict]) -> dict:
    """Least-squares slope (m per rad) and correlation of the grasp error (grasp − true, x and y) against the object's
    yaw over the episodes with a grasp; None with fewer than 3 or no yaw spread."""
    pairs = [(r["yaw"], np.subtract(r["grasp"], r["true"])) for r in records if r["grasp"] is not None]
    if len(pairs) < 3 or np.ptp([yaw for yaw, _ in pairs]) == 0:
        return {"slope_x": None, "slope_y": None, "r_x": None, "r_y": None}
    yaw = np.array([yaw for yaw, _ in pairs])
    error = np.array([e for _, e in pairs])  # (n, 2)
    out = {}
    for axis, name in enumerate("xy"):
        slope = float(np.polyfit(yaw, error[:, axis], 1)[0])
        spread = np.std(error[:, axis])
        out[f"slope_{name}"] = slope
        out[f"r_{name}"] = float(np.corrcoef(yaw, error[:, axis])[0, 1]) if spread > 0 else None
    return out


def summarize(records: list[dict], truth: dict[int, dict] | None) -> dict:
    """Medians over one (task, lie)'s episodes; shifts against the same seed's truth episode."""
    grasped = [r for r in records if r["grasp"] is not None]

    def median(values):
        return float(np.median(values)) if values else None

    def shifts(key):  # (x, y) of each episode's ``key`` point minus the same seed's truth episode's
        base = {seed: r.get(key) for seed, r in (truth or {}).items()}
        return [np.subtract(r[key], base[r["seed"]]) for r in records
                if r.get(key) is not None and base.get(r["seed"]) is not None]  # fmt: skip

    grasp_shifts, end_shifts = shifts("grasp"), shifts("final")
    return {
        "episodes": len(records),
        "grasps": len(grasped),
        "to_told": median([float(np.linalg.norm(np.subtract(r["grasp"], r["told"]))) for r in grasped]),
        "to_true": median([float(np.linalg.norm(np.subtract(r["grasp"], r["true"]))) for r in grasped]),
        "shift_x": median([float(s[0]) for s in grasp_shifts]),
        "shift_y": median([float(s[1]) for s in grasp_shifts]),
        "shift_size": median([float(np.linalg.norm(s)) for s in grasp_shifts]),
        "end_shift_x": median([float(s[0]) for s in end_shifts]),
        "end_shift_y": median([float(s[1]) for s in end_shifts]),
        "lifted": float(np.mean([r["lifted"] for r in records])),
        "success": float(np.mean([r["success"] for r in records])),
    }


def summary_rows(episodes: list[dict]) -> list[dict]:
    """One row per (task, lie) in play order, from the episode records (``suite``, ``task_id`` added)."""
    groups: dict[tuple, list[dict]] = {}
    for record in episodes:
        groups.setdefault((record["suite"], record["task_id"], record["lie"]), []).append(record)
    rows = []
    for (suite, task_id, lie), records in groups.items():
        truth = {r["seed"]: r for r in groups.get((suite, task_id, "truth"), [])}
        row = {"suite": suite, "task_id": task_id, "lie": lie, **summarize(records, truth)}
        if lie == "truth":
            row.update(yaw_slope(records))
        rows.append(row)
    return rows


def play(args, lies: list[str]) -> tuple[str, list[dict]]:
    """Every (task, lie, seed) episode of ``args.policy_path``; returns its action mode and the records."""
    import torch
    from tqdm import tqdm

    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.eval.runner import EvalConfig, PolicyDriver, checkpoint_action_mode
    from lerobot_saivla.recording.generate import parse_task_list

    torch.set_num_threads(1)
    suites = parse_task_list(args.tasks)[0]
    if "fold_cloth" in suites:
        raise SystemExit(
            "--tasks: fold_cloth has no rigid object pose to lie about; give put_in_pot or move_by_distance tasks."
        )
    mode = checkpoint_action_mode(EvalConfig(policy_path=args.policy_path, output_dir=Path("unused")))
    estimator = PoseEstimate(args.estimator) if set(lies) & set(ESTIMATED) else None
    episodes = []
    progress = tqdm(total=sum(map(len, suites.values())) * len(lies) * args.episodes, desc="pose probe", unit="ep")
    for suite, task_ids in suites.items():
        driver = PolicyDriver(args.policy_path, suite, tuple(args.image_size))
        if not driver.policy.config.use_environment_state:
            raise SystemExit(f"{args.policy_path} was trained without the environment state: it is told no pose.")
        act = lambda env, observation, step, driver=driver: driver.act(env, observation)  # noqa: E731
        reset = lambda env, driver=driver: driver.reset()  # noqa: E731
        for task_id in task_ids:
            env = SaiVLABimanualEnv(suite, task_id, *args.image_size, environment_state=True, action_mode=mode)
            for lie in lies:
                for seed in range(args.episodes):
                    record = measure_episode(env, act, seed, lie, args.close_mm / 1000, reset, estimator)
                    episodes.append({"suite": suite, "task_id": task_id, **record})
                    progress.update()
            env.close()
    progress.close()
    return mode, episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", help="A checkpoint trained with the environment state.")
    parser.add_argument("--tasks", nargs="+", default=["move_by_distance:0,1,2"], help="SUITE:ID,ID,...")
    parser.add_argument("--episodes", type=int, default=10, help="Per task and lie (seeds 0..N-1, as saivla eval).")
    parser.add_argument(
        "--lies",
        nargs="+",
        choices=LIES,
        default=list(LIES[:7]),
        help="'truth' is always played (default: the first seven, the counterfactual lies).",
    )
    parser.add_argument(
        "--estimator",
        type=Path,
        default=None,
        help="`experiments.pose_estimator --save-dir`'s estimator.safetensors, for 'estimated'.",
    )
    parser.add_argument("--close-mm", type=float, default=5.0, help="Hand narrower than at reset by this = grasp.")
    parser.add_argument("--image-size", type=int, nargs=2, default=[64, 64])
    parser.add_argument("--from-results", type=Path, default=None,
                        help="An earlier run's JSON: rebuild its tables from its episodes; plays nothing.")  # fmt: skip
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="pose_probe")
    args = parser.parse_args()
    lies = ["truth", *(lie for lie in args.lies if lie != "truth")]
    if set(lies) & set(ESTIMATED) and args.estimator is None and args.from_results is None:
        raise SystemExit("--lies estimated reads the pose with a saved estimator: pass --estimator <file>.")
    if args.from_results is not None:
        earlier = json.loads(args.from_results.read_text())
        args.policy_path, mode, episodes = earlier["policy_path"], earlier["action_mode"], earlier["episodes"]
        args.episodes, args.close_mm = earlier["episodes_per_lie"], earlier["close_mm"]
        source = f" (tables rebuilt from `{args.from_results.name}`, whose command was `{earlier['command']}`)"
    elif args.policy_path is None:
        raise SystemExit("Give --policy-path (a checkpoint to probe) or --from-results (an earlier run's JSON).")
    else:
        mode, episodes = play(args, lies)
        source = ""
    rows = summary_rows(episodes)

    def cm(value, digits=1):
        return "–" if value is None else f"{100 * value:.{digits}f}"

    lines = [
        f"# {args.name}: does the policy steer by the object pose it is told?",
        "",
        f"Command: `{command_line()}`{source}  ",
        f"Checkpoint: `{args.policy_path}` ({mode} mode). {args.episodes} episodes per task and lie (seeds 0–"
        f"{args.episodes - 1}, as `saivla eval`'s first run); each lie changes only the environment state the policy "
        f"is shown (x+4cm / y+4cm: object and goal {100 * SHIFT_M:g} cm further; goal_x+4cm / goal_y+4cm: only the "
        "goal; error1cm / error2cm: object and goal each 1 / 2 cm off in a direction drawn per episode; estimated: "
        "read from the main view by a trained estimator (estimated_object / estimated_goal: only that part, the rest "
        "true; held_goal: the goal read on the first view, held); "
        "yaw_mirrored: quaternion z negated; yaw_zero: identity quaternion). Grasp point: the task arm's grasp "
        f"centre when its hand first closes {args.close_mm:g} mm; distances horizontal, cm, medians over the episodes "
        "with a grasp; shift: against the same seed's truth episode (signed per axis, and its length: a shift that "
        "changes sign with the yaw has a median near 0 and a length that is not); object end shift: where the object "
        "ended, against the truth episode.",
        "",
        "| task | lie | grasps | grasp → told object | grasp → true object | grasp shift x / y | grasp shift size "
        "| object end shift x / y | lifted % | success % |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['suite']}/{row['task_id']} | {row['lie']} | {row['grasps']}/{row['episodes']} | "
            f"{cm(row['to_told'])} | {cm(row['to_true'])} | "
            + (
                "– | – | –"
                if row["lie"] == "truth"
                else f"{cm(row['shift_x'])} / {cm(row['shift_y'])} | {cm(row['shift_size'])} | "
                f"{cm(row.get('end_shift_x'))} / {cm(row.get('end_shift_y'))}"
            )
            + f" | {100 * row['lifted']:.0f} | {100 * row['success']:.0f} |"
        )
    lines += ["", "The truth episodes' grasp error (grasp − true object) against the object's yaw: least-squares "
              "slope in cm per 10° of yaw and correlation r.", "",
              "| task | slope x | r x | slope y | r y |", "| --- | --- | --- | --- | --- |"]  # fmt: skip
    for row in rows:
        if row["lie"] == "truth":
            per_10deg = {k: None if row[k] is None else row[k] * math.radians(10) for k in ("slope_x", "slope_y")}
            r_text = {k: "–" if row[k] is None else f"{row[k]:.2f}" for k in ("r_x", "r_y")}
            lines.append(f"| {row['suite']}/{row['task_id']} | {cm(per_10deg['slope_x'])} | {r_text['r_x']} | "
                         f"{cm(per_10deg['slope_y'])} | {r_text['r_y']} |")  # fmt: skip
    payload = {"command": command_line(), "policy_path": args.policy_path, "action_mode": mode,
               "episodes_per_lie": args.episodes, "close_mm": args.close_mm, "rows": rows,
               "episodes": episodes}  # fmt: skip
    write_report(args.output_dir, args.name, payload, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
