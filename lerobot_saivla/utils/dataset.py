"""What this package reads from and writes into a LeRobotDataset v3 besides LeRobot's own files.

- ``meta/saivla.json`` (`load_saivla_meta` / `write_saivla_meta`): what LeRobot's per-frame features must not carry.
  LeRobot normalizes every ``observation.*`` feature and ``lerobot-record`` folds every scalar observation into
  ``observation.state``, so calibration and prompts live here, once per dataset, written by our recorder and
  generator:

  - ``robot_model_id``, ``state_names``: which kinematics turn ``observation.state`` into end-effector poses
    (`lerobot_saivla.robot.kinematics.forward_kinematics` for ``saivla_bimanual_panda/v1``);
  - ``camera_calibration``: per camera K, R, t (OpenCV convention) at the recorded image size; wrist cameras move
    with the hand, so only their intrinsics are stored (``"R": null``);
  - ``tasks``: per task string, its suite, task id and JSON prompt fields (goal, constraints, objects,
    failure_cases, environment) for the Cerebrum's JSON template;
  - ``episodes``: per episode its task, seed and split; ``splits``: episode indices per split (stratified by task);
  - ``teleoperation``: source, control rate, rate and safety limits, and counts of clamped / refused commands.

  Writes are atomic (`lerobot_saivla.utils.io.atomic_write_json`).
- Whole episodes of low-dimensional columns (`load_episode_columns`), read from the parquet frames only (no video
  decoding), e.g. for the tokenizer's calibration.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from lerobot_saivla.utils.io import atomic_write_json

logger = logging.getLogger(__name__)

SAIVLA_META_FILE = "meta/saivla.json"
SIM_ROBOT_TYPE = "saivla_sim"
"""``robot_type`` of the datasets the sim writes (`saivla generate`, `lerobot-record --robot.type=saivla_sim`)."""
SAIVLA_META_VERSION = 1


def load_episode_columns(root: str | Path, keys: Sequence[str]) -> dict[str, list[torch.Tensor]]:
    """{key: [episode tensor (T_i, width)]} for each requested column, episodes in index order."""
    import pandas as pd
    import pyarrow.parquet as pq

    files = sorted(Path(root, "data").glob("**/*.parquet"))
    if not files:
        raise FileNotFoundError(
            f"No parquet data files under {Path(root, 'data')}; expected a LeRobotDataset v3 root "
            "(pass --dataset.root=<dir> or set --policy.tokenizer_calibration explicitly)."
        )
    columns = ["episode_index", "frame_index", *keys]
    tables = []
    for file in files:
        table = pq.read_table(file)
        missing = [c for c in columns if c not in table.column_names]
        if missing:
            raise KeyError(f"{file} lacks the columns {missing}; it has {table.column_names}.")
        tables.append(table.select(columns).to_pandas())
    frames = pd.concat(tables, ignore_index=True).sort_values(["episode_index", "frame_index"])
    episodes: dict[str, list[torch.Tensor]] = {key: [] for key in keys}
    for _, episode in frames.groupby("episode_index", sort=True):
        for key in keys:
            values = np.stack([np.asarray(v, dtype=np.float64) for v in episode[key].to_numpy()])
            episodes[key].append(torch.from_numpy(values.reshape(len(episode), -1)))
    return episodes


def write_saivla_meta(root: str | Path, meta: dict) -> Path:
    """Write (replace) ``<root>/meta/saivla.json``; returns its path."""
    path = Path(root) / SAIVLA_META_FILE
    atomic_write_json(path, {"version": SAIVLA_META_VERSION, **meta})
    return path


def load_sim_meta(root: str | Path) -> dict | None:
    """`load_saivla_meta`, warning when a dataset the sim recorded (``robot_type`` `SIM_ROBOT_TYPE` in its
    ``meta/info.json``) has no meta file: an edited copy (LeRobot's ``lerobot-edit-dataset`` writes LeRobot's meta
    files only), which then trains without ROIs and with default prompts unless ``saivla meta rebuild`` restores it."""
    meta = load_saivla_meta(root)
    info = Path(root) / "meta" / "info.json"
    if meta is None and info.is_file() and json.loads(info.read_text()).get("robot_type") == SIM_ROBOT_TYPE:
        logger.warning(
            "%s was recorded by the sim but has no meta/saivla.json (LeRobot's edit tools do not copy it): the wrist "
            "ROIs are off and the prompts default to the task strings. `saivla meta rebuild %s` rebuilds it from the "
            "dataset's own files (camera calibration, task prompts).",
            root,
            root,
        )
    return meta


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
