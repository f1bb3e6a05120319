"""The first successful episode of an evaluation, kept to be looked at (`saivla eval --first-success-dir`, the
demo's pretrained stage): an image strip of the main view (PNG) and a Rerun recording of the whole episode (main
and wrist views with both hands projected and the wrist ROIs drawn, state and action per dimension; see
`envs.rerun_view`).

`EpisodeRecorder` is a `rollout.run_episodes` observer that keeps every env's frames, states and actions of the
batch being rolled out (a few MB per episode at the 64² views of the fast preset), so the episode that succeeds is
saved exactly as it ran, whatever its batch."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_saivla.envs.rerun_view import save_episode_recording
from lerobot_saivla.utils.io import atomic_savefig, atomic_write_json

FIRST_SUCCESS_FILE = "first_success.json"
STRIP_FILE = "first_success.png"
RERUN_FILE = "first_success.rrd"
STRIP_FRAMES = 8


class EpisodeRecorder:
    """Per env of a batch: the main-view (and wrist) frames, the measured states (``agent_pos``) and the actions
    sent, one entry per control step, plus the frame after the last step; `episode(b)` returns them in the layout
    `envs.rerun_view.save_episode_recording` reads."""

    def __init__(self, num_envs: int) -> None:
        self.pixels: list[list[dict]] = [[] for _ in range(num_envs)]
        self.states: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.actions: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.calibrations: list[dict | None] = [None] * num_envs

    def __call__(self, transition) -> None:
        for b in np.flatnonzero(transition.running):
            if self.calibrations[b] is None:
                self.calibrations[b] = {"main": transition.envs[b].get_wrapper_attr("camera_calibration")("main")}
            observation = transition.observations[b]
            self.pixels[b].append({name: np.array(image) for name, image in observation["pixels"].items()})
            self.states[b].append(np.asarray(observation["agent_pos"], dtype=np.float64))
            self.actions[b].append(np.asarray(transition.actions[b], dtype=np.float64))

    def episode(self, b: int) -> dict:
        """Env ``b``'s episode: ``pixels`` [{camera: (H, W, 3) uint8}], ``states`` (T, S), ``actions`` (T, A)."""
        if not self.states[b]:
            raise ValueError(f"Env {b} of the recorded batch took no step: nothing to save.")
        return {"pixels": self.pixels[b], "states": np.stack(self.states[b]), "actions": np.stack(self.actions[b])}


def save_image_strip(frames: list[np.ndarray], path: str | Path, title: str, count: int = STRIP_FRAMES) -> Path:
    """``count`` frames evenly spaced over the episode, first and last included, side by side in one PNG, each
    labelled with its control step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not frames:
        raise ValueError("An image strip needs at least one frame; the episode recorded none.")
    steps = sorted(set(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int).tolist()))
    figure, axes = plt.subplots(1, len(steps), figsize=(2.0 * len(steps), 2.4), squeeze=False)
    for axis, step in zip(axes[0], steps, strict=True):
        axis.imshow(frames[step], interpolation="nearest")
        axis.set_title(f"step {step}", fontsize=9)
        axis.axis("off")
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    path = atomic_savefig(figure, path, dpi=100)
    plt.close(figure)
    return path


def save_first_success(output_dir: str | Path, record: dict, episode: dict, calibrations: dict) -> dict:
    """Write the strip, the Rerun recording and ``first_success.json`` (which episode, its seed and steps, the two
    files) for one successful episode ``record`` (a `saivla eval` episode record with suite, task_id, run, episode,
    seed, steps) recorded as ``episode`` (`EpisodeRecorder.episode`); returns the JSON's dict."""
    output_dir = Path(output_dir)
    name = f"{record['suite']}/{record['task_id']}"
    strip = save_image_strip(
        [frame["main"] for frame in episode["pixels"]],
        output_dir / STRIP_FILE,
        f"{name}, seed {record['seed']}: success after {record['steps']} steps",
    )
    rerun = save_episode_recording(output_dir / RERUN_FILE, episode, calibrations, application="saivla_first_success")
    summary = {key: record[key] for key in ("suite", "task_id", "run", "episode", "seed", "steps")}
    summary.update(task=name, strip=str(strip), rerun=str(rerun))
    atomic_write_json(output_dir / FIRST_SUCCESS_FILE, summary)
    return summary
