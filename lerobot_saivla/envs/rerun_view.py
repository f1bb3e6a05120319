"""Rerun recordings of sim episodes: the main view with both end-effector projections and the wrist-ROI boxes drawn
on it (forward kinematics of ``observation.state`` through the camera's K, R, t, as the ROI step does; labelled
with the geometric ROI confidence), wrist views, and state / action per joint. Open the ``.rrd`` with
``rerun <file>``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_saivla.robot.camera import hand_positions, project_points, roi_confidence, roi_geometry
from lerobot_saivla.robot.model import ARMS, action_names

EE_COLORS = {"left": (255, 64, 64), "right": (64, 160, 255)}


def end_effector_pixels(states: np.ndarray, calibration: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{arm: (pixels (T, 2), depth (T,))} of each hand's grasp centre in the camera of ``calibration``; ``states``
    (T, 16) joint or (T, 14) end-effector states."""
    positions = hand_positions(states)
    return {arm: project_points(positions[arm], calibration) for arm in ARMS}


def save_episode_recording(path: str | Path, episode: dict, calibrations: dict, application: str = "saivla") -> Path:
    """Save one episode (``states`` (T, 16), ``actions`` (T, 16), ``pixels`` [{camera: image}]) as a Rerun .rrd."""
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recording = rr.RecordingStream(application)
    recording.save(str(path))
    states, actions = np.asarray(episode["states"]), np.asarray(episode["actions"])

    projections = end_effector_pixels(states, calibrations["main"])
    geometry = roi_geometry(states, calibrations["main"])
    confidence = roi_confidence(geometry)  # (T, 2)
    for t, frame in enumerate(episode["pixels"]):
        recording.set_time("frame", sequence=t)
        for camera, image in frame.items():
            recording.log(f"cameras/{camera}", rr.Image(image))
        for arm in ARMS:
            uv, depth = projections[arm]
            if depth[t] > 0:
                recording.log(
                    f"cameras/main/end_effector/{arm}",
                    rr.Points2D([uv[t]], colors=[EE_COLORS[arm]], radii=[3.0], labels=[f"{arm} hand"]),
                )
        boxes = geometry.boxes[t]  # (2, 4)
        recording.log(
            "cameras/main/rois",
            rr.Boxes2D(centers=boxes[:, :2], half_sizes=boxes[:, 2:], colors=[EE_COLORS[arm] for arm in ARMS],
                       labels=[f"{arm} ROI {c:.2f}" for arm, c in zip(ARMS, confidence[t], strict=True)]),
        )  # fmt: skip
        for index, name in enumerate(action_names(states.shape[-1])):
            recording.log(f"state/{name}", rr.Scalars(float(states[t, index])))
            recording.log(f"action/{name}", rr.Scalars(float(actions[t, index])))
    recording.flush()
    recording.disconnect()
    return path
