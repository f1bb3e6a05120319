"""The dataset's SaiVLA meta file, ``meta/saivla.json``: what LeRobot's per-frame features must not carry.

LeRobot normalizes every ``observation.*`` feature and ``lerobot-record`` folds every scalar observation into
``observation.state``, so calibration and prompts live here, once per dataset, written by our recorder and generator:

- ``robot_model_id``, ``state_names``: which kinematics turn ``observation.state`` into end-effector poses
  (`lerobot_saivla.envs.kinematics.forward_kinematics` for ``saivla_bimanual_panda/v1``);
- ``camera_calibration``: per camera K, R, t (OpenCV convention) at the recorded image size; wrist cameras move
  with the hand, so only their intrinsics are stored (``"R": null``);
- ``tasks``: per task string, its suite, task id and JSON prompt fields (goal, constraints, objects, failure_cases,
  environment) for the Cerebrum's JSON template;
- ``episodes``: per episode its task, seed and split; ``splits``: episode indices per split (stratified by task);
- ``teleoperation``: source, control rate, rate and safety limits, and counts of clamped / refused commands.

Writes are atomic (temp file + rename), so an interrupted writer never leaves a half-written file.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

SAIVLA_META_FILE = "meta/saivla.json"
SAIVLA_META_VERSION = 1


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: Path, write: Callable[[IO], None], binary: bool = False) -> None:
    """Call ``write(file)`` on a temp file in ``path``'s folder, fsync, then rename it to ``path``: readers see the
    old file or the whole new one, never a partial write (also when the process is killed). The file gets the
    permissions a plain ``open`` would give it (mkstemp's are owner-only)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb" if binary else "w") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temp, 0o666 & ~_umask())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, payload: dict) -> None:
    """Write ``payload`` as JSON to ``path`` atomically (`atomic_write`)."""
    atomic_write(path, lambda file: json.dump(_jsonable(payload), file, indent=2))


def write_saivla_meta(root: str | Path, meta: dict) -> Path:
    """Write (replace) ``<root>/meta/saivla.json``; returns its path."""
    path = Path(root) / SAIVLA_META_FILE
    atomic_write_json(path, {"version": SAIVLA_META_VERSION, **meta})
    return path


def load_saivla_meta(root: str | Path) -> dict | None:
    """The dataset's SaiVLA meta, or None for datasets recorded elsewhere (ROIs and JSON prompts then fall back)."""
    path = Path(root) / SAIVLA_META_FILE
    if not path.exists():
        return None
    meta = json.loads(path.read_text())
    if meta.get("version") != SAIVLA_META_VERSION:
        raise ValueError(
            f"{path} has SaiVLA meta version {meta.get('version')!r}; this lerobot_saivla reads version "
            f"{SAIVLA_META_VERSION}. Regenerate the dataset or upgrade lerobot_saivla."
        )
    return meta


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
    from lerobot_saivla.envs.kinematics import ROBOT_MODEL_ID
    from lerobot_saivla.envs.model import CONTROL_FPS, TIMESTEP

    return {
        "robot_model_id": ROBOT_MODEL_ID,
        "state_names": state_names,
        "fps": CONTROL_FPS,
        "physics_timestep_s": TIMESTEP,
        "camera_calibration": camera_calibrations(env),
        "tasks": task_entry(env),
    }
