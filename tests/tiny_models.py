"""Tiny sizes shared by the tests (one place, as in LeRobot plugin test suites)."""

TINY_CEREBRUM_IMAGE_SIZE = (64, 64)
"""Cerebrum input size in tests: one 2x2 group of 16-pixel patches -> 4 vision tokens per view."""

EMBEDDED_NUM_LAYERS = 6
EMBEDDED_HIDDEN_SIZE = 64

TINY_POLICY_OVERRIDES = {
    "device": "cpu",
    "cerebrum_model_id": "embedded:tiny-qwen3-vl",
    "cerebrum_image_size": TINY_CEREBRUM_IMAGE_SIZE,
    "cerebrum_interval": 2,
    "text_encoder_id": "embedded:all-minilm-l6-v2",
    "text_max_length": 12,
    "chunk_size": 4,
    "n_action_steps": 4,
    "pons_num_context_tokens": 4,
    "dim_model": 32,
    "n_heads": 2,
    "n_layers": 1,
    "dim_feedforward": 64,
    "dropout": 0.0,
    "image_size": (32, 32),
    "roi_size": (32, 32),
    "patch_size": 16,
    "vision_dim": 16,
    "vision_layers": 1,
    "vision_heads": 2,
    "temperature_anneal_steps": 10,
}
"""A policy of a few ten thousand trainable parameters over 32x32 views (4 patch tokens per view)."""


def save_checkpoint(policy_config, dataset_meta, directory, seed: int = 0):
    """An untrained checkpoint (policy + its processors, as lerobot-train saves them) of ``policy_config`` built for
    ``dataset_meta``, with the parameters drawn under ``seed``; returns ``directory``."""
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    torch.manual_seed(seed)
    policy = make_policy(policy_config, ds_meta=dataset_meta)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=dataset_meta.stats)
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(directory)
    return directory


def tiny_config_for(dataset_meta, **overrides):
    """A tiny, uncalibrated saivla config with ``dataset_meta``'s features and action names, as LeRobot's
    `make_policy` sets them before building the policy."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_saivla import SaiVLAConfig

    config = SaiVLAConfig(**{**TINY_POLICY_OVERRIDES, **overrides})
    features = dataset_to_policy_features(dataset_meta.features)
    config.output_features = {key: ft for key, ft in features.items() if key == "action"}
    config.input_features = {key: ft for key, ft in features.items() if key != "action"}
    config.action_feature_names = list(dataset_meta.features["action"]["names"])
    return config
