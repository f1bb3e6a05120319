"""The parts of a dataset's ``meta/saivla.json`` (`lerobot_saivla.utils.dataset`) that come from the bimanual sim:
camera calibrations, the task table, the robot model id."""

from __future__ import annotations

from lerobot_saivla.robot.kinematics import ROBOT_MODEL_ID
from lerobot_saivla.robot.model import CONTROL_FPS, TIMESTEP


def camera_calibrations(env) -> dict[str, dict]:
    """Calibration of every camera of a `SaiVLABimanualEnv`, keyed by its LeRobot camera name."""
    calibrations = {}
    for camera in env.camera_names():
        calibration = dict(env.camera_calibration(camera))
        if camera != "main":  # mounted on the hand: extrinsics change every frame (forward kinematics gives them)
            calibration.update(R=None, t=None, mounted_on=camera.split("/")[0] + "/hand")
        calibrations[camera.replace("/", "_")] = calibration
    return calibrations


def task_entry(env) -> dict[str, dict]:
    """{instruction: {suite, task_id, prompt_fields}} for the env's current task."""
    return {env.task_description: {"suite": env.suite, "task_id": env.task_id, "prompt_fields": env.prompt_fields}}


def base_meta(env, state_names: list[str]) -> dict:
    """The parts of the meta that come from the sim itself."""
    return {
        "robot_model_id": ROBOT_MODEL_ID,
        "state_names": state_names,
        "fps": CONTROL_FPS,
        "physics_timestep_s": TIMESTEP,
        "camera_calibration": camera_calibrations(env),
        "tasks": task_entry(env),
    }
