"""A tiny LeRobotDataset v3 made in the tests (image features, no video), with trackable joint motion."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

TINY_FPS = 10
TINY_ACTION_NAMES = ["joint_1", "joint_2", "joint_3", "gripper"]
TINY_TASKS = ["put the red cube into the pot", "move the blue cube left by 10 cm"]


def make_tiny_dataset(
    root: Path,
    *,
    num_episodes: int = 2,
    episode_length: int = 30,
    image_size: tuple[int, int] = (32, 32),
    cameras: tuple[str, ...] = ("main",),
    seed: int = 0,
    repo_id: str = "local/saivla_tiny",
):
    """Write the dataset under ``root`` and return its `LeRobotDataset` (finalized).

    Joints follow smooth sines below 1°/step (trackable by the ternary grid); the gripper closes halfway through.
    `observation.state` is the previous target (a robot that tracks its targets), so action ≈ state + motion.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    height, width = image_size
    features = {
        "observation.state": {"dtype": "float32", "shape": (len(TINY_ACTION_NAMES),), "names": TINY_ACTION_NAMES},
        "action": {"dtype": "float32", "shape": (len(TINY_ACTION_NAMES),), "names": TINY_ACTION_NAMES},
    }
    for camera in cameras:
        features[f"observation.images.{camera}"] = {
            "dtype": "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
    dataset = LeRobotDataset.create(repo_id, TINY_FPS, features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    step = math.radians(1.0)
    for episode in range(num_episodes):
        phase = rng.uniform(0, 2 * math.pi, size=3)
        t = np.arange(episode_length + 1)
        joints = 0.8 * step * 8 * np.sin(t[:, None] / 8.0 + phase)  # peak speed 0.8°/step
        gripper = np.where(t > episode_length // 2, 0.04, 0.0)[:, None]
        targets = np.concatenate([joints, gripper], axis=1).astype(np.float32)  # (T + 1, 4)
        for frame in range(episode_length):
            image = np.zeros((height, width, 3), dtype=np.uint8)
            image[..., 0] = np.uint8(40 + 6 * frame % 200)
            image[height // 4 : height // 2, width // 4 : width // 2, episode % 3] = 255
            dataset.add_frame(
                {
                    "observation.state": targets[frame],
                    "action": targets[frame + 1],
                    **{f"observation.images.{camera}": image for camera in cameras},
                    "task": TINY_TASKS[episode % len(TINY_TASKS)],
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return dataset


def make_sim_dataset(
    root: Path,
    *,
    suite: str = "put_in_pot",
    task_id: int = 0,
    num_episodes: int = 1,
    episode_length: int = 24,
    image_size: tuple[int, int] = (32, 32),
    seed: int = 1_000_000,
    repo_id: str = "local/saivla_sim_tiny",
):
    """Record the scripted expert in the bimanual sim (main view only) as a LeRobotDataset v3, truncated to
    ``episode_length`` frames per episode, with the sim's ``meta/saivla.json`` (calibration, prompt fields).
    Seeds start at the generators' range (disjoint from evaluation)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.robot.model import STATE_NAMES
    from lerobot_saivla.utils.dataset import SIM_ROBOT_TYPE

    height, width = image_size
    features = {
        "observation.state": {"dtype": "float32", "shape": (16,), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (16,), "names": list(STATE_NAMES)},
        "observation.images.main": {
            "dtype": "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        },
    }
    dataset = LeRobotDataset.create(repo_id, 20, features, root=root, robot_type=SIM_ROBOT_TYPE, use_videos=False)
    env = SaiVLABimanualEnv(suite, task_id, height, width)
    for episode in range(num_episodes):
        observation, _ = env.reset(seed=seed + episode)
        expert = ScriptedExpert(env)
        expert.reset()
        for _ in range(episode_length):
            action = expert.act()
            dataset.add_frame(
                {
                    "observation.state": observation["agent_pos"],
                    "action": action.astype(np.float32),
                    "observation.images.main": observation["pixels"]["main"],
                    "task": env.task_description,
                }
            )
            observation, *_ = env.step(action)
        dataset.save_episode()
    dataset.finalize()
    from lerobot_saivla.recording.meta import base_meta
    from lerobot_saivla.utils.dataset import write_saivla_meta

    write_saivla_meta(root, base_meta(env, list(STATE_NAMES)))
    env.close()
    return dataset
