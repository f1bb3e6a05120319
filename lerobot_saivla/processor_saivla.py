"""Pre- and post-processing pipelines of the `saivla` policy (LeRobot resolves `processor_<type>` by name).

Preprocessing: rename → batch → device → wrist ROIs (`saivla_roi`, when calibrated) → normalize (state MEAN_STD;
images and actions IDENTITY, because the ternary tokenizer and the executor work in physical units).
Postprocessing: unnormalize (identity for actions) → CPU. The tokenizer calibration (steps, deadbands, class
weights) and the ROI calibration are part of the policy config, so they are saved and restored with every
checkpoint next to these pipelines.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_saivla.configuration_saivla import SaiVLAConfig
from lerobot_saivla.roi import make_roi_step


def make_saivla_pre_post_processors(
    config: SaiVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the SaiVLA processor pair from the policy config and the dataset statistics. With wrist ROIs (a
    calibrated main camera), the `saivla_roi` step crops them from the raw state, before normalization."""
    preprocessor, postprocessor = make_default_pre_post_processors(
        config, dataset_stats, normalizer_device=config.device
    )
    step = make_roi_step(config, next(iter(config.image_features))) if config.image_features else None
    if step is not None:
        from lerobot.processor import NormalizerProcessorStep

        position = next(i for i, s in enumerate(preprocessor.steps) if isinstance(s, NormalizerProcessorStep))
        preprocessor.steps.insert(position, step)
    return preprocessor, postprocessor
