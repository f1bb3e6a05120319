"""`saivla attach-estimator`: a pose-given checkpoint + a trained `estimator.StateEstimator` (or several, an
`estimator.EstimatorEnsemble`) → one checkpoint that reads the environment state from its camera
(`SaiVLAConfig.environment_state_estimator`; our addition, not in the paper)."""

from __future__ import annotations

import shutil
from pathlib import Path

from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_saivla.checkpoint import TRAIN_CONFIG_FILE, check_checkpoint, required_files
from lerobot_saivla.estimator import ensemble_of, estimator_spec, load_estimator
from lerobot_saivla.executor import check_decoding
from lerobot_saivla.modeling_saivla import SaiVLAPolicy
from lerobot_saivla.robot.model import ENVIRONMENT_STATE_NAMES, OBJECT_QUATERNION


def attach_estimator(policy_path: str | Path, estimator_file: str | Path | list[str | Path], output_dir: str | Path,
                     image_key: str | None = None, goal_hold_chunks: int = 0, track_object_in_hand: bool = False,
                     decoding: str | None = None) -> Path:  # fmt: skip
    """A pose-given `saivla` checkpoint (one that reads `observation.environment_state`) + a trained estimator file
    (or a list of several: their ensemble, readings averaged) → one checkpoint in ``output_dir`` that reads that state
    from ``image_key`` (default: its first camera) and needs no privileged input: the same Cerebellum, Pons and
    processors, the estimator's weights in its model.safetensors (`SaiVLAConfig.environment_state_estimator`). The
    estimate is normalized with the checkpoint's own statistics of the state, so the policy sees what its
    preprocessor would have made of the true state. ``goal_hold_chunks`` / ``track_object_in_hand``: the inference
    options `SaiVLAConfig.estimator_goal_hold_chunks` / `estimator_track_object_in_hand` set in its config;
    ``decoding``: the executor's `SaiVLAConfig.decoding` set in it (None: the checkpoint's own). Returns
    ``output_dir``."""
    if decoding is not None:
        check_decoding(decoding)
    if goal_hold_chunks < 0:
        raise ValueError(f"goal_hold_chunks is a number of chunks (>= 0; 0: the goal read on every chunk), got "
                         f"{goal_hold_chunks}.")  # fmt: skip
    folder, output_dir = check_checkpoint(policy_path), Path(output_dir)
    policy = SaiVLAPolicy.from_pretrained(folder)
    config = policy.config
    env_state = (config.input_features or {}).get(OBS_ENV_STATE)
    if env_state is None:
        raise ValueError(f"{folder} does not read '{OBS_ENV_STATE}', so there is nothing for an estimator to provide: "
                         "attach it to a checkpoint trained with the environment state (`saivla generate "
                         "--environment-state`, --policy.use_environment_state=true).")  # fmt: skip
    files = list(estimator_file) if isinstance(estimator_file, list | tuple) else [estimator_file]
    if not files:
        raise ValueError("attach_estimator needs at least one estimator file.")
    estimators = [load_estimator(file) for file in files]
    model, mean, std = estimators[0]
    if len(estimators) > 1:
        model = ensemble_of(estimators)
        mean, std = model.normalization()
    width = int(env_state.shape[0])
    if len(mean) != width:
        raise ValueError(f"The estimator reads {len(mean)} values but {folder} expects '{OBS_ENV_STATE}' of {width}; "
                         "train the estimator on the checkpoint's dataset.")  # fmt: skip
    image_key = image_key or next(iter(config.image_features))
    if image_key not in config.image_features:
        raise ValueError(f"{image_key!r} is not a camera of {folder}; cameras: {list(config.image_features)}.")
    preprocessor, _ = make_pre_post_processors(policy_cfg=config, pretrained_path=str(folder))
    stats = next((step.stats for step in preprocessor.steps if getattr(step, "stats", None)), None) or {}
    if OBS_ENV_STATE not in stats:
        raise ValueError(f"{folder}'s preprocessor holds no statistics of '{OBS_ENV_STATE}' to normalize the "
                         "estimate with.")  # fmt: skip
    # The sim's layout: its object quaternion stays a unit one.
    quaternion = OBJECT_QUATERNION if width == len(ENVIRONMENT_STATE_NAMES) else None
    config.environment_state_estimator = estimator_spec(model, image_key, quaternion)
    config.estimator_goal_hold_chunks, config.estimator_track_object_in_hand = goal_hold_chunks, track_object_in_hand
    config.decoding = decoding or config.decoding
    config.validate_features()  # the environment state leaves the inputs
    attached = SaiVLAPolicy(config, dataset_stats=stats)
    weights = {**policy.state_dict(), **{f"state_estimator.{k}": v for k, v in model.state_dict().items()},
               "estimator_mean": mean, "estimator_std": std}  # fmt: skip
    for name in ("env_state_shift", "env_state_scale"):
        weights[name] = attached.state_dict()[name]  # the checkpoint's statistics of the state
    attached.load_state_dict(weights, strict=True)
    output_dir.mkdir(parents=True, exist_ok=True)
    attached.save_pretrained(output_dir)
    for name in [n for n in required_files(folder) if n.startswith("policy_")] + [TRAIN_CONFIG_FILE]:
        if (folder / name).is_file():
            shutil.copy2(folder / name, output_dir / name)
    return output_dir
