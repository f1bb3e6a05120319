"""What the cached Cerebrum features depend on, and the version hash over it (Appendix "Cache Schema":
version_hash). Computed from the policy config alone — model config file, no weights — so Stage B can refuse a
cache that does not match its Cerebrum without loading the VLM."""

from __future__ import annotations

import hashlib
import json

from lerobot_saivla.cerebrum.embedded import EMBEDDED_CEREBRUM_ID, EMBEDDED_CEREBRUM_REVISION
from lerobot_saivla.cerebrum.model import read_cerebrum_text_config, resolve_layer_indices
from lerobot_saivla.cerebrum.prompts import PromptBuilder

IMAGE_PREPROCESSING = {"version": 1, "resize": "bilinear+antialias", "range": "uint8 0..255", "layout": "views"}
"""How frames become Cerebrum pixels (`FrozenCerebrum._prepare_view`); bump the version when that changes."""


def prompt_table_hash(prompt_table: dict | None) -> str | None:
    """SHA-256 of the per-task JSON prompt fields the Cerebrum reads (None: fields derived from task strings)."""
    if not prompt_table:
        return None
    return hashlib.sha256(json.dumps(prompt_table, sort_keys=True).encode()).hexdigest()


def cache_identity(config, image_keys: list[str], *, every_frame: bool = False) -> dict:
    """Everything that changes the cached features, from a `SaiVLAConfig` and the Cerebrum's cameras."""

    revision = config.cerebrum_revision
    if config.cerebrum_model_id == EMBEDDED_CEREBRUM_ID:
        revision = EMBEDDED_CEREBRUM_REVISION
    text = read_cerebrum_text_config(
        config.cerebrum_model_id, config.cerebrum_revision, config.cerebrum_trust_remote_code
    )
    layers = resolve_layer_indices(
        int(text.num_hidden_layers),
        config.cerebrum_layer_indices,
        None if config.cerebrum_layer_indices else config.cerebrum_layer_fractions,
        model_id=config.cerebrum_model_id,
    )
    builder = PromptBuilder(config.prompt_template)
    return {
        "big_brain_id": config.cerebrum_model_id,
        "revision": revision,
        "tokenizer_id": f"{config.cerebrum_model_id}@{revision or 'default'}",
        "layers": list(layers),
        "d": int(text.hidden_size),
        "vlm_dtype": config.cerebrum_torch_dtype,
        "feature_dtype": config.cerebrum_feature_dtype,
        "image_size": list(config.cerebrum_image_size),
        "image_keys": list(image_keys),
        "image_preprocessing": IMAGE_PREPROCESSING,
        "prompt_id": builder.prompt_id,
        "prompt_hash": builder.prompt_hash,
        "prompt_table_hash": prompt_table_hash(getattr(config, "prompt_fields", None)),
        "cadence": {"every_frame": every_frame, "interval_frames": 1 if every_frame else cadence_frames(config)},
    }


def cadence_frames(config) -> int:
    """Frames between two Cerebrum calls online: N chunks of `n_action_steps` executed steps."""
    return int(config.cerebrum_interval) * int(config.n_action_steps)


def version_hash(identity: dict) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


def identity_differences(cached: dict, expected: dict) -> list[str]:
    """Human-readable differences between a cache's identity and the one a policy expects."""
    differences = []
    for key in sorted(set(cached) | set(expected)):
        if cached.get(key) != expected.get(key):
            differences.append(f"{key}: cache has {cached.get(key)!r}, the policy expects {expected.get(key)!r}")
    return differences
