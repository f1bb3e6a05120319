"""Question: what do a DAgger aggregate's takeover episodes teach at their first steps?

Result (experiments/results/takeover_labels_*.md): in the campaign's DAgger round 2, 44 of the 200 takeovers start
with the task hand closed on the object where it rests, and in all 44 the expert's first labels open the hand (42:
and raise it), where the demonstrations label the same state "close, then lift"; relabelled by the expert mended at
the grasp (round 3), 46 start so and none is labelled to open and rise (docs/experiments.md "DAgger at the carries
and set-downs").

    python -m experiments.takeover_labels --dataset-root data/ee_64v_bal150_dagger2 --name takeover_labels_r2

Reads the end-effector aggregate's low-dimensional columns (`load_episode_columns`: no video decoding) and, per
takeover episode (`meta/saivla.json`'s ``episodes[i].takeover``), classifies its first state:

- ``closed on the resting object``: the task hand's opening below ``GRIPPER_OPEN - CLOSED_ON_NARROWING`` (5 mm), its
  grasp centre within ``--near-cm`` (default: the expert's ``CLOSED_ON_REACH``) of the object's centre, the object
  within ``HELD_LIFT`` of the height it rests at (the median of the task's plain episodes' first frames);
- ``other``: anything else (a hand beside or above the object, a lifted carry, an object set down off target).

and its first ``--label-steps`` labels: does the commanded opening widen by more than 3 mm (``opens``), does the
commanded grasp centre rise more than 2 cm above the first state's (``rises``)?
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report

OPEN_MARGIN = 0.003  # m the commanded opening must widen by to count as opening
RISE_MARGIN = 0.02  # m the commanded grasp centre must rise by to count as rising


def classify(state: np.ndarray, action: np.ndarray, environment_state: np.ndarray, arm: str, rest_z: float,
             near_m: float, label_steps: int) -> dict:  # fmt: skip
    """One takeover episode's (T, 14) end-effector states and actions and (T, 10) environment states (``rest_z``: the
    height its object rests at, m) → its first state's class and whether its first ``label_steps`` labels open the
    hand / raise it."""
    from lerobot_saivla.envs.expert import CLOSED_ON_NARROWING, HELD_LIFT
    from lerobot_saivla.robot.model import EE_HAND_INDEX, EE_POSITION_SLICES, GRIPPER_OPEN

    hand, position = EE_HAND_INDEX[arm], EE_POSITION_SLICES[arm]
    grasp_centre, obj = state[0, position], environment_state[0, :3]
    closed_on = bool(state[0, hand] < GRIPPER_OPEN - CLOSED_ON_NARROWING and np.linalg.norm(grasp_centre - obj) < near_m
                     and obj[2] < rest_z + HELD_LIFT)  # fmt: skip
    labels = action[: label_steps + 1]
    return {
        "closed_on_resting": closed_on,
        "opens": bool((labels[:, hand] - labels[0, hand]).max() > OPEN_MARGIN),
        "rises": bool((labels[:, position.stop - 1] - grasp_centre[2]).max() > RISE_MARGIN),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, required=True, help="An end-effector aggregate (saivla generate).")
    from lerobot_saivla.envs.expert import CLOSED_ON_REACH

    parser.add_argument("--near-cm", type=float, default=100 * CLOSED_ON_REACH,
                        help="Grasp centre to object centre, closed-on class (default: the expert's).")  # fmt: skip
    parser.add_argument("--label-steps", type=int, default=15, help="How many first labels are read.")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="takeover_labels")
    args = parser.parse_args()

    from lerobot_saivla.envs.tasks import get_task
    from lerobot_saivla.utils.dataset import dataset_metadata, load_episode_columns, load_saivla_meta

    if not (args.dataset_root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{args.dataset_root} is not a LeRobot dataset (no meta/info.json); give the "
                                "aggregate's --aggregate-root.")  # fmt: skip
    meta = load_saivla_meta(args.dataset_root)
    if not meta or meta.get("action_mode") != "end_effector":
        raise ValueError(f"{args.dataset_root} is not an end-effector dataset written by saivla generate (its "
                         "meta/saivla.json has no action_mode 'end_effector'); give an end-effector "
                         "aggregate.")  # fmt: skip
    keys = ("observation.state", "action", "observation.environment_state")
    columns = load_episode_columns(args.dataset_root, keys)
    order = [int(i) for i in dataset_metadata(args.dataset_root).episodes["episode_index"]]
    by_index = {episode["episode_index"]: episode for episode in meta["episodes"]}
    episodes = [(position, by_index[index]) for position, index in enumerate(order)]
    rest_heights = collections.defaultdict(list)  # (suite, task) → the objects' first heights in plain episodes
    for position, episode in episodes:
        if "takeover" not in episode:
            task = (episode["suite"], episode["task_id"])
            rest_heights[task].append(float(columns["observation.environment_state"][position][0, 2]))
    counts: dict[tuple, int] = collections.Counter()
    for position, episode in episodes:
        if "takeover" not in episode:
            continue
        task = (episode["suite"], episode["task_id"])
        if not rest_heights[task]:
            raise ValueError(f"{args.dataset_root} has takeovers on {task} but no plain episode of it to read the "
                             "object's resting height from; aggregate takeovers onto a dataset of "
                             "demonstrations.")  # fmt: skip
        state, action, environment_state = (columns[key][position].numpy() for key in keys)
        verdict = classify(state, action, environment_state, get_task(*task).arm,
                           float(np.median(rest_heights[task])), args.near_cm / 100, args.label_steps)  # fmt: skip
        first = "closed on the resting object" if verdict["closed_on_resting"] else "other"
        counts[(episode["suite"], episode["task_id"], first, verdict["opens"], verdict["rises"])] += 1
    if not counts:
        raise ValueError(f"{args.dataset_root} has no takeover episodes (saivla generate --takeover-policy).")

    rows = [{"suite": suite, "task_id": task_id, "first_state": first, "opens": opens, "rises": rises, "episodes": n}
            for (suite, task_id, first, opens, rises), n in sorted(counts.items())]  # fmt: skip
    closed = [row for row in rows if row["first_state"] != "other"]
    summary = {
        "takeovers": sum(counts.values()),
        "closed_on_resting": sum(row["episodes"] for row in closed),
        "closed_on_resting_opening": sum(row["episodes"] for row in closed if row["opens"]),
        "closed_on_resting_opening_and_rising": sum(row["episodes"] for row in closed if row["opens"] and row["rises"]),
    }
    report = {"command": command_line(), "dataset_root": str(args.dataset_root), "near_cm": args.near_cm,
              "label_steps": args.label_steps, "summary": summary, "rows": rows}  # fmt: skip
    lines = [
        f"# Takeover labels: {args.dataset_root.name}",
        "",
        f"Command: `{report['command']}`",
        "",
        f"{summary['takeovers']} takeovers; {summary['closed_on_resting']} start with the task hand closed on the "
        f"resting object; within {args.label_steps} steps {summary['closed_on_resting_opening']} of them are labelled "
        f"to open the hand, {summary['closed_on_resting_opening_and_rising']} to open it and rise.",
        "",
        "| suite | task | first state | opens | rises | episodes |",
        "| --- | --- | --- | --- | --- | --- |",
        *(
            f"| {r['suite']} | {r['task_id']} | {r['first_state']} | {'yes' if r['opens'] else 'no'} | "
            f"{'yes' if r['rises'] else 'no'} | {r['episodes']} |"
            for r in rows
        ),
    ]
    write_report(args.output_dir, args.name, report, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
