"""The `saivla` model card, rendered offline from the template in `hub_cards/` (package data
`lerobot_saivla.hub_cards`).

`SaiVLAPolicy.generate_model_card` renders it when LeRobot pushes a policy (`lerobot-train
--policy.push_to_hub=true`); `saivla publish` (`lerobot_saivla.hub`) renders it with an evaluation table. Unlike
LeRobot's default card path it does not call `card.validate()` (a Hub request): the metadata is built from
`huggingface_hub.ModelCardData`, so it is valid by construction.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_saivla.cache.store import MANIFEST, CacheError, read_manifest
from lerobot_saivla.cerebrum.embedded import EMBEDDED_CEREBRUM_ID
from lerobot_saivla.configuration_saivla import SaiVLAConfig, episode_memory_options
from lerobot_saivla.robot.model import EE_ACTION_DIM

TEMPLATE = "saivla_model_card.md"
CARD_TAGS = ("lerobot", "saivla", "robotics", "vision-language-action")
# The estimator's inference options (`episode_memory_options`): their `saivla attach-estimator` flags, their summary.
ATTACH_FLAGS = {
    "estimator_goal_hold_chunks": "--goal-hold-chunks",
    "estimator_track_object_in_hand": "--track-object-in-hand",
}
OPTION_SUMMARIES = {
    "estimator_goal_hold_chunks": "the goal read on an episode's first {} chunk(s) and held",
    "estimator_track_object_in_hand": "a held object carried with its hand's grasp centre from the robot state",
}


def render_model_card(
    config,
    dataset_repo_id: str | None,
    *,
    license: str | None = None,
    tags: list[str] | None = None,
    training_command: str | None = None,
    rl_command: str | None = None,
    evaluation: list[dict[str, str]] | None = None,
    evaluation_protocol: str | None = None,
    cache_hash: str | None = None,
):
    """A `huggingface_hub.ModelCard` for a `SaiVLAConfig`. ``evaluation`` is a `saivla eval` results dict
    (`results.json`) or table rows ({task, success, jitter, jerk, latency, sr_cn}); the table is left out without
    it. ``cache_hash`` defaults to the version hash of the config's Stage-A cache when its manifest is readable."""
    from huggingface_hub import ModelCard, ModelCardData

    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []).union(CARD_TAGS)),
        model_name="saivla",
        datasets=dataset_repo_id,
    )
    layers = config.cerebrum_layer_indices or [f"{f:g} of depth" for f in config.cerebrum_layer_fractions]
    action = config.action_feature
    cache = cache_summary(config)
    context = {
        "cerebrum_id": config.cerebrum_model_id,
        "cerebrum_revision": config.cerebrum_revision or "default",
        "cerebrum_layers": layers,
        "cerebrum_hidden_size": config.cerebrum_hidden_size,
        "nc": config.pons_num_context_tokens,
        "d": config.dim_model,
        "n_layers": config.n_layers,
        "n_heads": config.n_heads,
        "patch_size": config.patch_size,
        "image_size": "x".join(map(str, config.image_size)),
        "cameras": ", ".join(key.split(".")[-1] for key in config.image_features) or "none",
        "rois": "on (two wrist ROIs, cross-attention fusion)" if config.roi_calibration else "off",
        "K": config.chunk_size,
        "D": action.shape[0] if action is not None else "?",
        "N": config.cerebrum_interval,
        "ema_alpha": config.ema_alpha,
        "temperature": config.temperature_end,
        "entropy_cap": config.entropy_cap,
        "text_encoder_id": config.text_encoder_id,
        "text_frozen": config.freeze_text_encoder,
        "cache_hash": cache_hash or cache.get("version_hash"),
        "cache_dataset": cache.get("dataset_id"),
        "dataset_repo_id": dataset_repo_id or "unknown",
        "training_command": training_command,
        "rl_command": rl_command,
        "evaluation": evaluation,
        "evaluation_protocol": evaluation_protocol,
        "repo_id": config.repo_id,
        "license": license or "apache-2.0",
        "embedded_cerebrum": config.cerebrum_model_id == EMBEDDED_CEREBRUM_ID,
        "env_flags": sim_env_flags(config),
        "environment_state": environment_state_summary(config),
        "estimator": config.environment_state_estimator is not None,
        **_attach_example(config),
    }
    template = files("lerobot_saivla.hub_cards").joinpath(TEMPLATE).read_text(encoding="utf-8")
    return ModelCard.from_template(card_data, template_str=template, **context)


def _attach_example(config) -> dict:
    """The card's attach example: how many estimators the checkpoint holds, the files that made it and the flags of
    its inference options (and of its decoding, where it is not the default)."""
    spec = config.environment_state_estimator
    members = 0 if spec is None else spec.get("members", 1)
    files = ["estimator.safetensors"] if members == 1 else [f"estimator_{i}.safetensors" for i in range(members)]
    options = episode_memory_options(config)
    flags = "".join(
        f" {ATTACH_FLAGS[name]}" + ("" if value is True else f" {value}") for name, value in options.items()
    )
    if config.decoding != SaiVLAConfig.decoding:  # the class attribute is the field's default
        flags += f" --decoding {config.decoding}"
    return {"estimator_members": members, "estimator_files": " ".join(files) if members else "", "attach_flags": flags}


def environment_state_summary(config) -> str:
    """Where the policy's environment-state token comes from: a camera (the attached estimator), the env's
    privileged state, or nowhere."""
    spec = getattr(config, "environment_state_estimator", None)
    if spec is not None:
        from lerobot_saivla.estimator import estimator_from_spec

        size = sum(p.numel() for p in estimator_from_spec(spec).parameters())
        members = spec.get("members", 1)
        what = "a frozen StateEstimator" if members == 1 else f"an ensemble of {members} frozen StateEstimators"
        summary = (
            f"read from the {spec['image_key'].split('.')[-1]} view ({'x'.join(map(str, spec['image_size']))}) by "
            f"{what} ({size / 1e3:.0f} k parameters, spatial soft-argmax): no privileged input"
        )
        for name, value in episode_memory_options(config).items():
            summary += f"; {OPTION_SUMMARIES[name].format(value)} (`{name}`)"
        return summary
    if OBS_ENV_STATE in (config.input_features or {}):
        return "the env's privileged `observation.environment_state` (object pose and goal) as an input"
    return "none (cameras, robot state and instruction only)"


def sim_env_flags(config) -> str:
    """The `lerobot-eval` env flags the checkpoint needs in the bimanual sim beyond the task: the main view rendered
    at the policy's own view size (as its training data was recorded), its action mode (an end-effector checkpoint's
    14-D action) and, when it reads the privileged pose, the environment state."""
    height, width = config.image_size
    flags = [f"--env.observation_height={height}", f"--env.observation_width={width}"]
    action = config.action_feature
    if action is not None and action.shape[0] == EE_ACTION_DIM:
        flags.append("--env.action_mode=end_effector")
    if OBS_ENV_STATE in (config.input_features or {}):
        flags.append("--env.environment_state=true")
    return "".join(f" {flag}" for flag in flags)


def cache_summary(config) -> dict:
    """Version hash and dataset of the Stage-A cache the policy was trained on ({} when none or unreadable)."""
    if not config.cerebrum_cache:
        return {}
    try:
        manifest = read_manifest(Path(config.cerebrum_cache) / MANIFEST)
    except CacheError:
        return {}
    return {key: manifest.get(key) for key in ("version_hash", "dataset_id")}


# Policy fields a training run derives from its data and environment (features, calibrations, prompts) or its
# machine (paths, device, Hub options): not settings a reproduction passes.
DERIVED_POLICY_FIELDS = frozenset({
    "type", "input_features", "output_features", "device", "use_amp", "push_to_hub", "repo_id", "private", "tags",
    "license", "pretrained_path", "pretrained_revision", "cerebrum_cache", "cerebrum_hidden_size", "prompt_fields",
    "roi_calibration", "calibration_dataset", "action_feature_names", "tokenizer_calibration", "normalization_mapping",
})  # fmt: skip


def train_command_from_config(train: dict) -> str:
    """A `lerobot-train` command line that reproduces a saved `train_config.json`: the shipped policy preset its
    policy settings are closest to (``--config_path``), then every setting that differs from that preset
    (``--policy.<name>=<value>``; derived fields such as features and calibrations left out), the dataset, steps,
    batch size and seed; a warm start's checkpoint last (``--policy.path``, the training run's own path)."""
    import json

    from lerobot_saivla.configuration_saivla import SaiVLAConfig, load_policy_preset, preset_path

    dataset, policy = train.get("dataset") or {}, train.get("policy") or {}
    settings = {k: v for k, v in policy.items() if k in SaiVLAConfig.__dataclass_fields__ and
                k not in DERIVED_POLICY_FIELDS}  # fmt: skip

    def differences(preset: str | None) -> dict:
        config = load_policy_preset(preset_path(preset) if preset else None)
        reference = {k: getattr(config, k) for k in settings}
        encoded = json.loads(json.dumps(reference, default=lambda value: getattr(value, "value", str(value))))
        return {k: v for k, v in settings.items() if encoded[k] != json.loads(json.dumps(v))}

    presets = sorted(path.stem for path in preset_path("saivla_cpu").parent.glob("*.json"))
    preset, changed = min(((name, differences(name)) for name in presets), key=lambda item: len(item[1]))
    from_defaults = differences(None)
    parts = ["lerobot-train"]
    if len(changed) < len(from_defaults):
        parts.append(f"--config_path=configs/policy/{preset}.json")
    else:
        parts.append("--policy.type=saivla")
        changed = from_defaults
    parts.append(f"--dataset.repo_id={dataset.get('repo_id')}")
    parts += [f"--policy.{k}={json.dumps(v) if isinstance(v, list | dict | bool) or v is None else v}".replace(" ", "")
              for k, v in sorted(changed.items())]  # fmt: skip
    parts += [f"--{key}={train[key]}" for key in ("steps", "batch_size", "seed") if train.get(key) is not None]
    if policy.get("pretrained_path"):
        parts.append(f"--policy.path={policy['pretrained_path']}")
    return " ".join(parts)
