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
  - ``generator`` (``saivla generate``): its settings and statistics summed over calls, ``calls`` each call's own;
  - ``teleoperation``: source, control rate, rate and safety limits, and counts of clamped / refused commands.

  Writes are atomic (`lerobot_saivla.utils.io.atomic_write_json`).
- Whole episodes of low-dimensional columns (`load_episode_columns`), located through LeRobot's metadata and read
  from the parquet frames only (no image or video decoding), e.g. for the tokenizer's calibration.
- The dataset's fingerprint (`dataset_fingerprint`), which the Stage-A cache and the calibration record.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from lerobot_saivla.utils.io import atomic_write_json

if TYPE_CHECKING:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

logger = logging.getLogger(__name__)

SAIVLA_META_FILE = "meta/saivla.json"
SIM_ROBOT_TYPE = "saivla_sim"
"""``robot_type`` of the datasets the sim writes (`saivla generate`, `lerobot-record --robot.type=saivla_sim`)."""
SAIVLA_META_VERSION = 1


def dataset_fingerprint(meta) -> dict:
    """What identifies a dataset's frames, from its `LeRobotDatasetMetadata`: the totals, a SHA-256 over every
    episode's index, first global frame, length and tasks, and one over the ``meta/stats.json`` file (the content:
    two recordings of the same shape differ there). An edit that deletes, reorders or re-splits episodes
    (``lerobot-edit-dataset``) changes it, so a cache built before the edit is refused, not misread, and a policy
    calibrated on another dataset is recalibrated (`calibration.calibrate_config`)."""
    episodes = meta.episodes
    rows = [
        [int(index), int(start), int(length), sorted(tasks)]
        for index, start, length, tasks in zip(
            episodes["episode_index"], episodes["dataset_from_index"], episodes["length"], episodes["tasks"],
            strict=True,
        )
    ]  # fmt: skip
    stats_file = Path(meta.root) / "meta" / "stats.json"  # the file: LeRobot edits the in-memory stats (ImageNet)
    return {
        "total_episodes": int(meta.total_episodes),
        "total_frames": int(meta.total_frames),
        "fps": int(meta.fps),
        "episodes_sha256": hashlib.sha256(json.dumps(rows).encode()).hexdigest(),
        "stats_sha256": hashlib.sha256(stats_file.read_bytes()).hexdigest() if stats_file.is_file() else None,
    }


def fingerprint_differences(cached: dict | None, current: dict) -> list[str]:
    """The fields in which a recorded fingerprint (a cache's, a calibration's) differs from the dataset's (only fields
    both have: a cache built before the per-episode hash existed is compared on its totals)."""
    cached = cached or {}
    return [
        f"{key}: cache {cached[key]!r}, dataset {current[key]!r}"
        for key in sorted(set(cached) & set(current))
        if cached[key] != current[key]
    ]


def dataset_metadata(dataset) -> LeRobotDatasetMetadata:
    """``dataset`` as a `LeRobotDatasetMetadata` with its episode table: itself, or read from the local dataset folder
    it names (or, for the metadata of a dataset just written, whose table LeRobot does not reload, its folder)."""
    if not isinstance(dataset, str | Path):
        if hasattr(dataset, "episodes") and (dataset.episodes is not None or not dataset.total_episodes):
            return dataset
        dataset = dataset.root  # just written (LeRobot's writer does not reload its episode table), or root-only
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = Path(dataset)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"{root} is not a LeRobotDataset v3 folder (no meta/info.json). Pass --dataset.root=<dataset folder>, "
            "or set --policy.tokenizer_calibration (e.g. load a calibrated checkpoint with --policy.path)."
        )
    return LeRobotDatasetMetadata(f"local/{root.name}", root=root)


def load_episode_columns(dataset, keys: Sequence[str]) -> dict[str, list[torch.Tensor]]:
    """{key: [episode tensor (T_i, width)]} for each requested column and every episode of ``dataset`` (a
    `LeRobotDatasetMetadata` or a local dataset folder), in the metadata's episode order.

    The episodes and their data files come from LeRobot's metadata (``meta/episodes``, `get_data_file_path`), the
    same episodes its ``meta/stats.json`` covers (``--dataset.episodes`` selects training samples, not these);
    only the requested low-dimensional columns are read, no image or video. A data file that is not on disk (a
    streamed Hub dataset, a partial download) raises an error that says how to get it."""
    import pandas as pd
    import pyarrow.parquet as pq

    meta = dataset_metadata(dataset)
    root = Path(meta.root)
    if not meta.episodes:
        raise ValueError(f"The dataset {meta.repo_id} at {root} has no episodes (meta/episodes is empty).")
    ordered = [int(index) for index in meta.episodes["episode_index"]]
    by_file: dict[Path, list[int]] = {}
    for position, episode_index in enumerate(ordered):
        by_file.setdefault(root / meta.get_data_file_path(position), []).append(episode_index)
    columns = ["episode_index", "frame_index", *keys]
    frames = []
    for file, episode_indices in by_file.items():
        if not file.is_file():
            raise FileNotFoundError(
                f"The episodes' {list(keys)} columns are read from {file}, which is not on disk (with "
                "--dataset.streaming=true LeRobot reads the data from the Hub as it trains, and only meta/ is "
                f"local). Download the dataset once (`hf download {meta.repo_id} --repo-type dataset --local-dir "
                "<dir>`, then --dataset.root=<dir>), or calibrate elsewhere and pass the checkpoint "
                "(--policy.path) or --policy.tokenizer_calibration."
            )
        schema = pq.read_schema(file)
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise KeyError(f"{file} lacks the columns {missing}; it has {schema.names}.")
        table = pq.read_table(file, columns=columns).to_pandas()
        frames.append(table[table["episode_index"].isin(episode_indices)])
    grouped = dict(tuple(pd.concat(frames, ignore_index=True).groupby("episode_index", sort=False)))
    episodes: dict[str, list[torch.Tensor]] = {key: [] for key in keys}
    for episode_index in ordered:
        episode = grouped[episode_index].sort_values("frame_index")
        for key in keys:
            values = np.stack([np.asarray(v, dtype=np.float64) for v in episode[key].to_numpy()])
            episodes[key].append(torch.from_numpy(values.reshape(len(episode), -1)))
    return episodes


def read_json(path: Path) -> dict:
    """A JSON file's content; a damaged file (cut by a kill, edited by hand) raises an error that names it."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        raise ValueError(
            f"{path} is not valid JSON ({error}): the file is damaged (cut short by a killed writer, or edited). "
            "Restore it from a copy, or rebuild it (`saivla meta rebuild <dataset>` for meta/saivla.json)."
        ) from error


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
    if meta is None and info.is_file() and read_json(info).get("robot_type") == SIM_ROBOT_TYPE:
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
    meta = read_json(path)
    if meta.get("version") != SAIVLA_META_VERSION:
        raise ValueError(
            f"{path} has SaiVLA meta version {meta.get('version')!r}; this lerobot_saivla reads version "
            f"{SAIVLA_META_VERSION}. Regenerate the dataset or upgrade lerobot_saivla."
        )
    return meta
