"""How much of the demonstrated motion the ternary labels reproduce on datasets shaped like other robots' — SO-101
(6-D), bimanual SO (12-D) in degrees and in LeRobot's −100..100 motor range, ALOHA (14-D) in radians with grippers
in 0..1, and the sim — with the joint step read as radians whatever the units (the behaviour before the units
fix) and with the units inferred from the data (after), in one run.

    python -m benchmarks.robot_units --work-dir $RUNS/robot_units --sim-datasets data/joint_16 data/ee_64

Reproduction = 1 − Σ|reconstruction − target| / Σ|target − anchor| of the arm's dimensions (in steps, grippers apart)
over the 20-step windows starting at every frame, from `lerobot_saivla.tokenizer.calibrate_ternary_tokenizer`; the
datasets are written by `make_family_dataset` (the tests use the same one), as real LeRobot datasets without
`meta/saivla.json`.
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from pathlib import Path

import numpy as np

from benchmarks.report import BENCHMARK_RESULTS, command_line, write_report

SO_JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"]
ALOHA_JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
FAMILIES = {
    # LeRobot's SO-100 / SO-101 follower: motor names + ".pos", gripper 0..100, 30 fps, a front and a wrist camera.
    "so101": {
        "robot_type": "so101_follower",
        "names": [f"{j}.pos" for j in SO_JOINTS] + ["gripper.pos"],
        "fps": 30,
        "cameras": ("front", "wrist"),
        "gripper_range": (0.0, 100.0),
    },
    "bi_so": {
        "robot_type": "bi_so_follower",
        "names": [f"{arm}_{j}.pos" for arm in ("left", "right") for j in [*SO_JOINTS, "gripper"]],
        "fps": 30,
        "cameras": ("top", "left_wrist", "right_wrist"),
        "gripper_range": (0.0, 100.0),
    },
    # ALOHA (gym-aloha / LeRobot's aloha datasets): radians, grippers normalized to 0..1, 50 fps.
    "aloha": {
        "robot_type": "aloha",
        "names": [f"{arm}_{j}" for arm in ("left", "right") for j in [*ALOHA_JOINTS, "gripper"]],
        "fps": 50,
        "cameras": ("cam_high", "cam_left_wrist"),
        "gripper_range": (0.0, 1.0),
    },
}
UNITS_PER_DEGREE = {"degrees": 1.0, "range_100": 100.0 / 135.0, "radians": math.pi / 180.0}
"""Joint value per degree: LeRobot's −100..100 maps an SO motor's calibrated range (about 270°) onto 200 units."""
CASES = [("so101", "degrees"), ("so101", "range_100"), ("so101", "radians"), ("bi_so", "degrees"),
         ("bi_so", "range_100"), ("aloha", "radians")]  # fmt: skip


def family_trajectories(family: str, units: str, num_episodes: int, episode_length: int, seed: int = 0):
    """(states, actions) per episode, each (T, D) float32: teleoperation-like motion — each joint moves between
    random waypoints along smooth (cosine) segments at up to ~0.9° per frame, the follower's state one frame behind
    the leader's action (plus 0.05° of noise); each gripper closes and opens once (over 20 frames each)."""
    spec = FAMILIES[family]
    names = spec["names"]
    low, high = spec["gripper_range"]
    scale = UNITS_PER_DEGREE[units]
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(num_episodes):
        leader = np.zeros((episode_length + 1, len(names)))
        for j, name in enumerate(names):
            if "gripper" in name:
                closed = rng.integers(episode_length // 4, episode_length // 2)
                opened = rng.integers(closed + episode_length // 8, episode_length)
                ramp = np.clip((np.arange(episode_length + 1) - closed) / 20.0, 0, 1)
                ramp *= np.clip((opened - np.arange(episode_length + 1)) / 20.0 + 1, 0, 1)
                leader[:, j] = high - (high - low) * 0.8 * ramp
                continue
            angle, frame = rng.uniform(-60, 60), 0
            while frame <= episode_length:
                goal, duration = rng.uniform(-90, 90), int(rng.integers(30, 90))
                duration = max(duration, int(abs(goal - angle) * math.pi / 2 / 0.9) + 1)  # peak ≤ 0.9°/frame
                s = (1 - np.cos(np.linspace(0, math.pi, duration + 1))) / 2
                segment = angle + (goal - angle) * s[1:]
                leader[frame : frame + duration, j] = (segment * scale)[: episode_length + 1 - frame]
                angle, frame = goal, frame + duration
        follower = np.vstack([leader[:1], leader[:-1]])  # one frame behind
        joints = np.array(["gripper" not in name for name in names])
        follower[:, joints] += rng.normal(0, 0.05 * scale, size=(episode_length + 1, int(joints.sum())))
        episodes.append((follower[:episode_length].astype(np.float32), leader[1:].astype(np.float32)))
    return episodes


def make_family_dataset(
    root: Path,
    family: str,
    units: str,
    *,
    num_episodes: int = 3,
    episode_length: int = 120,
    image_size: tuple[int, int] = (32, 32),
    repo_id: str | None = None,
    seed: int = 0,
):
    """A LeRobotDataset v3 shaped like ``family``'s (names, robot type, fps, cameras; no ``meta/saivla.json``)
    with joints in ``units`` and `family_trajectories` motion; images are plain patterns. Returns the dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    spec = FAMILIES[family]
    names, height, width = spec["names"], *image_size
    features = {
        "observation.state": {"dtype": "float32", "shape": (len(names),), "names": names},
        "action": {"dtype": "float32", "shape": (len(names),), "names": names},
        **{
            f"observation.images.{camera}": {"dtype": "image", "shape": (height, width, 3),
                                             "names": ["height", "width", "channels"]}
            for camera in spec["cameras"]
        },
    }  # fmt: skip
    dataset = LeRobotDataset.create(repo_id or f"local/{family}_{units}", spec["fps"], features, root=root,
                                    robot_type=spec["robot_type"], use_videos=False)  # fmt: skip
    for episode, (states, actions) in enumerate(family_trajectories(family, units, num_episodes, episode_length, seed)):
        for frame in range(episode_length):
            image = np.full((height, width, 3), 40 + (3 * frame) % 180, dtype=np.uint8)
            image[height // 4 : height // 2, width // 4 : width // 2, episode % 3] = 255
            dataset.add_frame({"observation.state": states[frame], "action": actions[frame], "task": "pick the cube",
                               **{f"observation.images.{camera}": image for camera in spec["cameras"]}})  # fmt: skip
        dataset.save_episode()
    dataset.finalize()
    return dataset


def reproduction(root: Path, joint_units: str | None) -> dict:
    """The tokenizer's calibration on a dataset as `saivla` calibrates it (kinds from the feature names), with the
    joint units given, or inferred from the data when None."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_saivla.tokenizer import calibrate_ternary_tokenizer, infer_dim_kinds, infer_joint_units
    from lerobot_saivla.utils.dataset import load_episode_columns

    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    kinds = infer_dim_kinds(meta.features["action"]["names"], meta.features["action"]["shape"][0])
    episodes = load_episode_columns(root, ["action", "observation.state"])
    units = joint_units or infer_joint_units(episodes["observation.state"], kinds)[0]
    calibration = calibrate_ternary_tokenizer(episodes["action"], episodes["observation.state"], kinds,
                                              joint_units=units)  # fmt: skip
    joint_steps = sorted({round(s, 5) for s, k in zip(calibration.step, kinds, strict=True) if k == "joint"})
    return {"joint_units": units, "joint_step": joint_steps, "reproduction": calibration.label_reproduction}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work-dir", type=Path, required=True, help="Where the synthetic datasets are written.")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--episode-length", type=int, default=300)
    parser.add_argument("--sim-datasets", type=Path, nargs="+", default=[],
                        help="Also measure datasets `saivla generate` wrote (e.g. the standard set).")  # fmt: skip
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    parser.add_argument("--name", default="robot_units")
    args = parser.parse_args()
    started = time.perf_counter()
    roots = []
    for family, units in CASES:
        root = args.work_dir / f"{family}_{units}"
        if not (root / "meta" / "info.json").exists():
            make_family_dataset(root, family, units, num_episodes=args.episodes, episode_length=args.episode_length)
        roots.append((f"{family} ({len(FAMILIES[family]['names'])}-D)", units, root))
    for root in args.sim_datasets:
        roots.append((f"saivla_bimanual sim ({root.name})", "radians", root))
    rows = []
    for label, units, root in roots:
        before, after = reproduction(root, "radians"), reproduction(root, None)
        rows.append({"dataset": label, "units": units, "before": before, "after": after,
                     "ratio": after["reproduction"] / max(before["reproduction"], 1e-9)})  # fmt: skip
    lines = [
        f"# {args.name}: the ternary labels on other robots' units",
        "",
        f"Command: `{command_line()}`  ",
        f"{args.episodes} synthetic episodes × {args.episode_length} frames per dataset (teleoperation-like motion at "
        "up to 0.9° per frame, follower one frame behind the leader); K = 20, δθ = 1°, grippers 5 % of their range; "
        "reproduction: the share of the arm's motion (joints, Cartesian; in steps; grippers apart) the labels "
        "reproduce. "
        "**Before**: the joint step is radians(1°) whatever the units (the behaviour before `joint_units`). "
        f"**After**: units inferred from the data (`infer_joint_units`). {platform.processor() or platform.machine()}, "
        f"{time.perf_counter() - started:.0f} s.",
        "",
        "| dataset | joint units | before: step, reproduction | after: inferred units, step, reproduction "
        "| after / before |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        b, a = row["before"], row["after"]
        lines.append(
            f"| {row['dataset']} | {row['units']} | {b['joint_step']}, {100 * b['reproduction']:.1f} % | "
            f"{a['joint_units']}, {a['joint_step']}, {100 * a['reproduction']:.1f} % | {row['ratio']:.1f}× |"
        )
    lines += ["", "Calibration warns below 90 % (`--policy.min_label_reproduction`; raises with "
              "`--policy.strict_label_reproduction=true`) and names `--policy.joint_units`.", ""]  # fmt: skip
    report = {"command": command_line(), "episodes": args.episodes, "episode_length": args.episode_length,
              "rows": rows}  # fmt: skip
    write_report(args.output_dir, args.name, report, "\n".join(lines))


if __name__ == "__main__":
    main()
