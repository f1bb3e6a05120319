"""The parts of a dataset's ``meta/saivla.json`` (`lerobot_saivla.utils.dataset`) that come from the bimanual sim:
camera calibrations, the task table, the robot model id."""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_saivla.envs.tasks import TASKS
from lerobot_saivla.robot.camera import camera_calibration_from_model
from lerobot_saivla.robot.kinematics import ROBOT_MODEL_ID
from lerobot_saivla.robot.model import (
    CONTROL_FPS,
    TIMESTEP,
    action_mode_of,
    compile_bimanual_model,
)
from lerobot_saivla.utils.dataset import SIM_ROBOT_TYPE
from lerobot_saivla.utils.io import jsonable


def camera_calibrations(env) -> dict[str, dict]:
    """Calibration of every camera of a `SaiVLABimanualEnv`, keyed by its LeRobot camera name."""
    sizes = {camera.replace("/", "_"): env.image_size if camera == "main" else env.wrist_size
             for camera in env.camera_names()}  # fmt: skip
    return _calibrations(env.model, env.data, sizes)


def _calibrations(model, data, sizes: dict[str, tuple[int, int]]) -> dict[str, dict]:
    """{LeRobot camera name: calibration} at each camera's (height, width); a wrist camera moves with its hand, so
    it keeps only its intrinsics (forward kinematics gives its extrinsics at each frame)."""
    calibrations = {}
    for name, (height, width) in sizes.items():
        camera = name.replace("_wrist", "/wrist")
        calibration = dict(camera_calibration_from_model(model, data, camera, height, width))
        if camera != "main":
            calibration.update(R=None, t=None, mounted_on=camera.split("/")[0] + "/hand")
        calibrations[name] = calibration
    return calibrations


def task_entry(env) -> dict[str, dict]:
    """{instruction: {suite, task_id, prompt_fields}} for the env's current task."""
    return {env.task_description: {"suite": env.suite, "task_id": env.task_id, "prompt_fields": env.prompt_fields}}


def base_meta(env, state_names: list[str]) -> dict:
    """The parts of the meta that come from the sim itself."""
    return _sim_fields(state_names, camera_calibrations(env), task_entry(env))


def _sim_fields(state_names: list[str], calibrations: dict[str, dict], tasks: dict[str, dict]) -> dict:
    """The sim's fields of the meta file (what a recorder writes and `rebuild_sim_meta` rebuilds)."""
    return {
        "robot_model_id": ROBOT_MODEL_ID,
        "state_names": state_names,
        "fps": CONTROL_FPS,
        "physics_timestep_s": TIMESTEP,
        "camera_calibration": calibrations,
        "tasks": tasks,
    }


def rebuild_sim_meta(root: str | Path) -> dict | None:
    """The sim's parts of ``meta/saivla.json`` rebuilt from a sim dataset's own LeRobot files, for a copy that lost
    the file (LeRobot's ``lerobot-edit-dataset`` writes a new ``meta/`` with LeRobot's files only): robot model,
    state names, the cameras' calibrations at the recorded image sizes (from the robot's MJCF, no rendering), the
    action mode, and the prompt fields of every task of ``meta/tasks.parquet`` found in the task table (an
    instruction two tasks share, e.g. put_in_pot 0 and 1, gets the first one's, as a generated table may hold either).
    Episode seeds and splits are not recoverable (``episodes`` / ``splits`` stay absent). None for datasets the sim
    did not record (``robot_type``) or whose tasks it does not know."""
    import mujoco
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    info_path = Path(root) / "meta" / "info.json"
    if not info_path.is_file() or json.loads(info_path.read_text()).get("robot_type") != SIM_ROBOT_TYPE:
        return None
    meta = LeRobotDatasetMetadata(f"local/{Path(root).name}", root=root)
    by_instruction: dict = {}
    for task in (task for tasks in TASKS.values() for task in tasks):
        by_instruction.setdefault(task.instruction, task)
    known = [by_instruction[task] for task in meta.tasks.index if task in by_instruction]
    if not known or "observation.images.main" not in meta.features:
        return None
    sizes = {
        key.removeprefix("observation.images."): tuple(meta.features[key]["shape"][:2]) for key in meta.camera_keys
    }
    wrist = any(name.endswith("_wrist") for name in sizes)
    model = compile_bimanual_model(wrist_cameras=wrist)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)  # the main camera is fixed; wrist cameras keep only their intrinsics
    tasks = {
        task.instruction: {"suite": task.suite, "task_id": task.task_id, "prompt_fields": task.prompt_fields}
        for task in known
    }
    rebuilt = _sim_fields(list(meta.features["observation.state"]["names"]), _calibrations(model, data, sizes), tasks)
    rebuilt["action_mode"] = action_mode_of(int(meta.features["action"]["shape"][0]))
    rebuilt["rebuilt_from"] = "the dataset's LeRobot files (meta/saivla.json was missing)"
    return json.loads(json.dumps(jsonable(rebuilt)))  # as read back from the file
