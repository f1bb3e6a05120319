"""Frames written per second: the fast generator (`saivla generate`, no real-time pacing) vs LeRobot's
`lerobot-record` with the `saivla_sim` robot and the `saivla_expert` teleoperator (paced at the 20 Hz control rate),
same task, same 256² main view, same machine, in one run. Both write a LeRobotDataset v3 with images (no video).

    python -m benchmarks.recording_speed --output-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

from benchmarks.report import BENCHMARK_RESULTS, BIN, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")


def _frames(root: Path) -> int:
    return int(json.loads((root / "meta" / "info.json").read_text())["total_frames"])


def time_generator(root: Path, episodes: int, workers: int, size: int) -> dict:
    command = [
        str(BIN / "saivla"), "generate", "--root", str(root), "--tasks", f"put_in_pot:0@{episodes}",
        "--image-size", str(size), str(size), "--no-video", "--workers", str(workers),
    ]  # fmt: skip
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - start
    frames = _frames(root)
    return {"tool": f"saivla generate (--workers {workers})", "frames": frames, "wall_s": wall, "fps": frames / wall}


def time_lerobot_record(root: Path, seconds: float, size: int) -> dict:
    command = [
        str(BIN / "lerobot-record"), "--robot.type=saivla_sim", f"--robot.image_height={size}",
        f"--robot.image_width={size}", f"--robot.dataset_root={root}", "--teleop.type=saivla_expert",
        "--dataset.repo_id=local/speed", f"--dataset.root={root}",
        "--dataset.single_task=put the red cube into the pot",
        "--dataset.num_episodes=1", f"--dataset.episode_time_s={seconds}", "--dataset.reset_time_s=0",
        "--dataset.fps=20", "--dataset.video=false", "--dataset.push_to_hub=false", "--play_sounds=false",
    ]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    frames = _frames(root)
    return {
        "tool": "lerobot-record (saivla_sim + saivla_expert)",
        "frames": frames,
        "wall_s": wall,
        "fps": frames / wall,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=8, help="Generator episodes (about 260 frames each).")
    parser.add_argument("--record-seconds", type=float, default=30.0, help="Length of the lerobot-record episode.")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [
            time_lerobot_record(Path(tmp, "record"), args.record_seconds, args.size),
            time_generator(Path(tmp, "gen1"), args.episodes, 1, args.size),
            time_generator(Path(tmp, "gen2"), args.episodes, 2, args.size),
        ]
    peer = rows[0]["fps"]
    for row in rows:
        row["ratio_vs_lerobot_record"] = row["fps"] / peer
    report = {"command": command_line(), "machine": f"{platform.processor() or platform.machine()}, "
              f"{os.cpu_count()} cores", "size": args.size, "rows": rows}  # fmt: skip
    lines = [
        "# Recording speed: fast generator vs lerobot-record",
        "",
        f"Command: `{report['command']}`  ",
        f"Main view {args.size}², images (no video), put_in_pot task 0, {report['machine']}. Wall time includes "
        "process start-up and dataset finalization.",
        "",
        "| tool | frames | wall s | frames / s | × lerobot-record |",
        "| --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['tool']} | {row['frames']} | {row['wall_s']:.1f} | {row['fps']:.1f} | "
            f"{row['ratio_vs_lerobot_record']:.2f} |"
        )
    write_report(args.output_dir, "recording_speed", report, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
