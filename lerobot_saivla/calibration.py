"""What the `saivla` policy learns from its dataset, computed in one named step: `calibrate_config`.

A new policy needs, besides LeRobot's features and normalization statistics:

- the ternary tokenizer's calibration (per-dimension steps δ, deadbands, class weights, speed limits; paper §Action
  Labeling), from the dataset's episodes (actions and measured states, parquet only);
- the per-task JSON prompt fields (paper §Structured Prompts), from the dataset's ``meta/saivla.json``;
- the main camera's calibration for the geometry-tied wrist ROIs (paper §ROI), from the same meta file, when the
  state is the one the robot description's kinematics fit;
- the Cerebrum's hidden width, from the VLM's config file (not its weights), to size the Pons;
- the executor's EMA α where unset, from the action's kinds (`default_ema_alpha`).

`calibrate_config` fills whichever of these config fields are still unset and leaves set ones alone; they are
saved in `config.json` with the weights, with the fingerprint of the dataset they come from
(``calibration_dataset``). A checkpoint is never recalibrated on its own dataset (resuming, evaluating); fine-tuned
(``--policy.path``) on another one, its data-dependent fields are recalibrated on the new dataset
(`forget_other_datasets_calibration`; ``keep_calibration`` keeps them), as LeRobot gives the normalizer the new
dataset's statistics. `SaiVLAPolicy.__init__` runs it for LeRobot's factory (`make_policy` builds the policy right
after reading the dataset's metadata); call it yourself to calibrate once and build many policies.
`state_denormalization` gives the affine map that undoes LeRobot's state normalization, from the statistics LeRobot
passes the policy (on a fine-tune, the new dataset's: the policy's buffers follow them).
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from lerobot.configs.types import NormalizationMode
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from lerobot_saivla.cerebrum.model import read_cerebrum_text_config
from lerobot_saivla.cerebrum.prompts import prompt_table_from_meta
from lerobot_saivla.configuration_saivla import SaiVLAConfig
from lerobot_saivla.roi import roi_calibration_from_meta
from lerobot_saivla.tokenizer import (
    TernaryCalibration,
    calibrate_ternary_tokenizer,
    infer_dim_kinds,
    infer_joint_units,
)
from lerobot_saivla.utils.dataset import (
    dataset_fingerprint,
    dataset_metadata,
    fingerprint_differences,
    load_episode_columns,
    load_sim_meta,
)

logger = logging.getLogger(__name__)

NORMALIZER_EPS = 1e-8  # LeRobot's normalizer epsilon, to undo its normalization exactly
PAPER_EMA_ALPHA = 0.8
"""The paper's EMA α, for joint-target actions."""
CARTESIAN_EMA_ALPHA = 0.7
"""EMA α for actions with Cartesian positions: on the 5 mm grid the paper's 0.8 lags a motion by 2 cm and the ternary
oracle loses 23 % of the episodes to missed grasps; 0.7 (and 0.6, 0.5) lose none, at a lower jerk than joint mode at
0.8 (experiments/results/ternary_oracle_end_effector_ema_sweep.md)."""


def default_ema_alpha(dim_kinds) -> float:
    """The executor's EMA α for an action of these kinds (`tokenizer.infer_dim_kinds`): `CARTESIAN_EMA_ALPHA` when
    any dimension is a Cartesian position (end-effector poses), else the paper's `PAPER_EMA_ALPHA`."""
    return CARTESIAN_EMA_ALPHA if "cartesian" in dim_kinds else PAPER_EMA_ALPHA


def _dataset_root(dataset_meta):
    return getattr(dataset_meta, "root", None)


def _fingerprint(dataset_meta) -> dict | None:
    """The dataset's fingerprint, or None for metadata without an episode table (nothing to compare)."""
    if dataset_meta is None or not hasattr(dataset_meta, "episodes"):
        return None
    return dataset_fingerprint(dataset_metadata(dataset_meta))


def forget_other_datasets_calibration(config: SaiVLAConfig, dataset_meta=None, fingerprint: dict | None = None) -> bool:
    """Unset ``tokenizer_calibration``, ``prompt_fields`` and ``roi_calibration`` when ``config`` was calibrated on
    another dataset than ``dataset_meta`` (its ``calibration_dataset`` fingerprint differs): a checkpoint fine-tuned
    on a new dataset is then recalibrated on it, unless ``keep_calibration``. Returns whether it unset them. The
    Stage-A cache build calls it too, so the cache sees the prompts and ROIs the fine-tuned policy will.
    ``fingerprint``: the dataset's, when the caller has computed it already."""
    recorded, current = config.calibration_dataset, fingerprint or _fingerprint(dataset_meta)
    if recorded is None or current is None:
        return False
    differences = fingerprint_differences(recorded.get("fingerprint"), current)
    if not differences:
        return False
    name = getattr(dataset_meta, "repo_id", _dataset_root(dataset_meta))
    if config.keep_calibration:
        logger.info(
            "%s is not the dataset %s this policy was calibrated on (%s); keeping the checkpoint's tokenizer "
            "calibration, prompts and ROI calibration (keep_calibration).",
            name, recorded.get("repo_id"), "; ".join(differences),
        )  # fmt: skip
        return False
    logger.info(
        "Fine-tuning on %s, not the dataset %s this checkpoint was calibrated on (%s): recalibrating the ternary "
        "tokenizer, the prompts and the ROI calibration on it, as LeRobot's normalizer takes its statistics. "
        "--policy.keep_calibration=true keeps the checkpoint's.",
        name, recorded.get("repo_id"), "; ".join(differences),
    )  # fmt: skip
    config.tokenizer_calibration = config.prompt_fields = config.roi_calibration = None
    config.calibration_dataset = None
    return True


def calibrate_config(config: SaiVLAConfig, dataset_meta=None) -> SaiVLAConfig:
    """Fill the dataset-dependent fields of ``config`` that are unset (``tokenizer_calibration``, ``ema_alpha``,
    ``prompt_fields``, ``roi_calibration``, ``cerebrum_hidden_size``) from ``dataset_meta`` (a
    `LeRobotDatasetMetadata`; its episodes and ``root`` are read) and the Cerebrum's config file, first unsetting
    those of another dataset (`forget_other_datasets_calibration`). Returns ``config``, modified.

    Needs the config's features (LeRobot's `make_policy` sets them from the dataset)."""
    fingerprint = _fingerprint(dataset_meta)
    forget_other_datasets_calibration(config, dataset_meta, fingerprint)
    root = _dataset_root(dataset_meta)
    if config.tokenizer_calibration is None:
        config.tokenizer_calibration = calibrate_tokenizer(config, dataset_meta).to_dict()
        if fingerprint is not None:
            config.calibration_dataset = {"repo_id": str(dataset_meta.repo_id), "fingerprint": fingerprint}
    if config.ema_alpha is None:
        config.ema_alpha = default_ema_alpha(config.tokenizer_calibration["dim_kinds"])
    if root is not None:
        calibrate_from_meta(config, root, next(iter(config.image_features), None))
    if config.cerebrum_hidden_size is None:
        text_config = read_cerebrum_text_config(
            config.cerebrum_model_id, config.cerebrum_revision, config.cerebrum_trust_remote_code
        )
        config.cerebrum_hidden_size = int(text_config.hidden_size)
    return config


def calibrate_from_meta(config: SaiVLAConfig, dataset_root, main_camera_key: str | None) -> SaiVLAConfig:
    """Fill ``prompt_fields`` and (wrist ROIs on) ``roi_calibration`` from the dataset's ``meta/saivla.json`` where
    unset; datasets recorded elsewhere have no meta file, and the fields stay None (default prompts, ROIs off).
    ``main_camera_key``: the camera the ROIs are cropped from (``observation.images.<name>``). Stage-A caching
    calls this too, so the cache and the policy see the same prompts and ROIs. A sim dataset that lost its meta file
    (an edited copy) is warned about with the command that rebuilds it (`utils.dataset.load_sim_meta`)."""
    needs_roi = config.use_roi and config.roi_calibration is None and main_camera_key is not None
    if config.prompt_fields is not None and not needs_roi:
        return config
    meta = load_sim_meta(dataset_root)
    if config.prompt_fields is None:
        config.prompt_fields = prompt_table_from_meta(meta)
    if needs_roi:
        config.roi_calibration = roi_calibration_from_meta(meta, main_camera_key.removeprefix("observation.images."))
    return config


def calibrate_tokenizer(config: SaiVLAConfig, dataset) -> TernaryCalibration:
    """The ternary tokenizer's calibration from every episode of ``dataset`` (its `LeRobotDatasetMetadata`, or a
    local dataset folder): the episodes LeRobot's statistics cover, read through its metadata
    (`utils.dataset.load_episode_columns`)."""
    if dataset is None or (not isinstance(dataset, str | Path) and _dataset_root(dataset) is None):
        raise ValueError(
            "The ternary tokenizer is calibrated from the dataset's episodes, but no dataset metadata was "
            "given. Build the policy with `make_policy(cfg, ds_meta=...)` (lerobot-train does), load a "
            "checkpoint, or set `tokenizer_calibration` in the config."
        )
    action_dim = int(config.action_feature.shape[0])
    kinds = infer_dim_kinds(config.action_feature_names, action_dim, config.action_dim_kinds)
    keys = [ACTION] if config.delta_actions else [ACTION, OBS_STATE]
    episodes = load_episode_columns(dataset, keys)
    # Joint units: as configured, else from the data (the states in absolute mode: deltas are small in any unit).
    units, reason = config.joint_units, "set in the config (joint_units)"
    if units is None:
        units, reason = infer_joint_units(episodes[ACTION if config.delta_actions else OBS_STATE], kinds)
    calibration = calibrate_ternary_tokenizer(
        [a.float() for a in episodes[ACTION]],
        None if config.delta_actions else [s.float() for s in episodes[OBS_STATE]],
        kinds,
        joint_step_deg=config.joint_step_deg,
        cartesian_step_mm=config.cartesian_step_mm,
        gripper_step=config.gripper_step,
        delta_actions=config.delta_actions,
        class_weight_min=config.class_weight_min,
        class_weight_max=config.class_weight_max,
        chunk_size=config.chunk_size,
        smoothing_window=config.tokenizer_smoothing_window,
        joint_units=units,
    )
    reproduction = calibration.label_reproduction
    logger.info(
        "Calibrated the ternary tokenizer on %d episodes from %s: joints in %s (%s); the labels reproduce %s of "
        "the demonstrated motion",
        len(episodes[ACTION]), getattr(dataset, "repo_id", dataset), units, reason,
        "none (no motion)" if reproduction is None else f"{100 * reproduction:.1f} %",
    )  # fmt: skip
    check_label_reproduction(config, calibration)
    return calibration


def check_label_reproduction(config: SaiVLAConfig, calibration: TernaryCalibration) -> None:
    """Warn (or with ``strict_label_reproduction`` raise) when the labels reproduce less of the demonstrated motion
    than ``min_label_reproduction``: the steps do not fit the data's units (joints in degrees read as radians give
    ~3 %) or its speeds."""
    reproduction = calibration.label_reproduction
    if reproduction is None or reproduction >= config.min_label_reproduction:
        return
    steps = {kind: sorted({round(s, 6) for s, k in zip(calibration.step, calibration.dim_kinds, strict=True)
                           if k == kind}) for kind in sorted(set(calibration.dim_kinds))}  # fmt: skip
    message = (
        f"The ternary labels reproduce only {100 * reproduction:.1f} % of the demonstrated motion (expected ≥ "
        f"{100 * config.min_label_reproduction:.0f} %): the steps {steps} (joints in {calibration.joint_units}) "
        "do not fit the dataset. Set --policy.joint_units to the unit of its joints (radians, degrees, range_100), "
        "or --policy.joint_step_deg / --policy.gripper_step / --policy.cartesian_step_mm to its resolution."
    )
    if config.strict_label_reproduction:
        raise ValueError(message)
    logger.warning(message)


def state_denormalization(
    config: SaiVLAConfig, dataset_stats: dict | None, state_dim: int, key: str = OBS_STATE, feature_type: str = "STATE"
) -> tuple[Tensor, Tensor]:
    """(shift, scale), each (max(state_dim, 1),), such that ``physical = normalized * scale + shift`` undoes the
    preprocessor's normalization of ``observation.state`` (MEAN_STD, MIN_MAX or IDENTITY): the tokenizer and the
    executor anchor on the measured state in physical units. ``key`` / ``feature_type``: another vector feature's
    (``observation.environment_state``, "ENV")."""
    width = max(state_dim, 1)
    shift, scale = torch.zeros(width), torch.ones(width)
    mode = config.normalization_mapping.get(feature_type, NormalizationMode.IDENTITY)
    stats = (dataset_stats or {}).get(key)
    if not state_dim or stats is None or mode is NormalizationMode.IDENTITY:
        return shift, scale
    as_tensor = {k: torch.as_tensor(v, dtype=torch.float32).flatten() for k, v in stats.items()}
    if mode is NormalizationMode.MEAN_STD:
        return as_tensor["mean"], as_tensor["std"] + NORMALIZER_EPS
    if mode is NormalizationMode.MIN_MAX:  # x_norm = 2 (x - min) / (max - min) - 1
        span = (as_tensor["max"] - as_tensor["min"]).clamp_min(NORMALIZER_EPS)
        return as_tensor["min"] + span / 2, span / 2
    raise ValueError(f"SaiVLA undoes MEAN_STD, MIN_MAX or IDENTITY state normalization, not {mode}.")
