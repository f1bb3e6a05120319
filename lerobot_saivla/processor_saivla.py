"""Pre- and post-processing pipelines of the `saivla` policy (LeRobot resolves `processor_<type>` by name).

Preprocessing: rename → batch → device → normalize (state MEAN_STD; images and actions IDENTITY, because the
ternary tokenizer and the executor work in physical units). Postprocessing: unnormalize (identity for actions)
→ CPU. The tokenizer calibration (steps, deadbands, class weights) is part of the policy config, so it is saved
and restored with every checkpoint next to these pipelines.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_saivla.configuration_saivla import SaiVLAConfig


def make_saivla_pre_post_processors(
    config: SaiVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the SaiVLA processor pair from the policy config and the dataset statistics."""
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
