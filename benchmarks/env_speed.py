"""Env steps per second of `saivla_bimanual` at the 256² and the 1028×800 main view, on one core, in one run —
with LeRobot's gym-aloha (ViperX meshes, one 480×640 camera) as the peer when a Python that has it is given.

One core: the process is pinned to CPU 0 and Mesa's llvmpipe renders with one thread (LP_NUM_THREADS=1).
gym-aloha pins mujoco < 3.9 and so lives in its own venv (`--aloha-python`); it runs pinned the same way.

    python -m benchmarks.env_speed --aloha-python /path/to/aloha_venv/bin/python --output-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

from benchmarks.report import BENCHMARK_RESULTS, command_line, write_report

os.environ["LP_NUM_THREADS"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")

ALOHA_SNIPPET = """
import os, time, json
os.environ["LP_NUM_THREADS"] = "1"; os.environ.setdefault("MUJOCO_GL", "egl")
os.sched_setaffinity(0, {0})
import gymnasium as gym, gym_aloha, numpy as np
env = gym.make("gym_aloha/AlohaInsertion-v0", obs_type="pixels_agent_pos")
env.reset(seed=0)
action = np.zeros(env.action_space.shape, dtype=np.float32)
for _ in range(5): env.step(action)
start = time.perf_counter()
for _ in range(STEPS): env.step(action)
print(json.dumps({"steps_per_s": STEPS / (time.perf_counter() - start)}))
"""


def measure(height: int, width: int, steps: int, wrist_cameras: bool = False) -> float:
    import numpy as np

    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.robot.model import HOME_STATE

    env = SaiVLABimanualEnv("put_in_pot", 0, height, width, wrist_cameras=wrist_cameras)
    env.reset(seed=0)
    targets = [HOME_STATE + 0.05 * np.sin(0.1 * t) for t in range(steps + 5)]
    for target in targets[:5]:
        env.step(target)
    start = time.perf_counter()
    for target in targets[5:]:
        env.step(target)
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--aloha-python", default=None, help="A Python with gym-aloha installed (the peer).")
    parser.add_argument("--output-dir", type=Path, default=BENCHMARK_RESULTS)
    args = parser.parse_args(argv)
    os.sched_setaffinity(0, {0})
    import mujoco

    rows = [
        {"env": "saivla_bimanual", "view": "256x256", "steps_per_s": measure(256, 256, args.steps), "target": 25},
        {"env": "saivla_bimanual", "view": "1028x800", "steps_per_s": measure(800, 1028, args.steps), "target": 10},
        {
            "env": "saivla_bimanual + 2 wrist cams 128²",
            "view": "256x256",
            "steps_per_s": measure(256, 256, args.steps, wrist_cameras=True),
            "target": None,
        },
    ]
    if args.aloha_python:
        result = subprocess.run(
            [args.aloha_python, "-c", ALOHA_SNIPPET.replace("STEPS", str(args.steps))],
            capture_output=True,
            text=True,
            check=True,
        )
        aloha = json.loads(result.stdout.strip().splitlines()[-1])["steps_per_s"]
        rows.append(
            {"env": "gym-aloha AlohaInsertion-v0 (peer)", "view": "640x480", "steps_per_s": aloha, "target": None}
        )
        for row in rows[:-1]:
            row["ratio_to_aloha"] = row["steps_per_s"] / aloha
    report = {
        "command": command_line(),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "mujoco": mujoco.__version__},
        "one_core": "sched_setaffinity({0}), LP_NUM_THREADS=1",
        "steps": args.steps,
        "rows": rows,
    }
    lines = [
        "# Env speed (one core)",
        "",
        f"Command: `{report['command']}`  ",
        f"Machine: {report['machine']['platform']}, MuJoCo {mujoco.__version__}; pinned to one core "
        f"({report['one_core']}); {args.steps} steps after 5 warm-up steps, one control step = 25 physics steps.",
        "",
        "| env | main view | steps/s | target | ratio to gym-aloha |",
        "| --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        ratio = f"{row['ratio_to_aloha']:.1f}×" if "ratio_to_aloha" in row else "–"
        target = f"≥ {row['target']}" if row["target"] else "–"
        lines.append(f"| {row['env']} | {row['view']} | {row['steps_per_s']:.1f} | {target} | {ratio} |")
    markdown = "\n".join(lines) + "\n"
    write_report(args.output_dir, "env_speed", report, markdown)


if __name__ == "__main__":
    main()
