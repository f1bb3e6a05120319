"""`SaiVLAConfig`: paper defaults, cross-field checks, feature checks, save / load."""

import math

import pytest
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig

from lerobot_saivla import SaiVLAConfig


def test_defaults_are_the_papers():
    config = SaiVLAConfig(device="cpu")
    assert config.type == "saivla"
    # Table "Key hyperparameters" and Appendix "Main default hyperparameters".
    assert (config.chunk_size, config.n_action_steps, config.cerebrum_interval) == (20, 20, 5)
    assert config.pons_num_context_tokens == 24
    assert (config.n_layers, config.dim_model, config.n_heads, config.patch_size) == (6, 1024, 8, 16)
    assert config.image_size == (256, 256) and config.roi_size == (256, 256) and config.use_roi
    assert (config.joint_step_deg, config.cartesian_step_mm) == (1.0, 5.0)
    assert (config.temperature_start, config.temperature_end) == (1.5, 0.7)
    assert (config.hysteresis_up, config.hysteresis_down, config.entropy_cap) == (0.2, 0.2, 0.9)
    assert config.ema_alpha is None  # calibration sets the paper's 0.8 on joint actions (tests/test_calibration.py)
    assert config.label_window == 1  # one-hot labels; > 1 is the temporal label smoothing departure
    assert config.label_smoothing == 0.05 and (config.class_weight_min, config.class_weight_max) == (0.5, 2.0)
    assert 1e-3 <= config.entropy_weight <= 5e-3 and 1e-3 <= config.temporal_kl_weight <= 5e-3
    assert config.prompt_template == "json" and config.prompt_shuffle_prob == 0.5
    assert config.cerebrum_layer_fractions == [0.0, 0.5, 1.0] and config.cerebrum_layer_indices is None
    assert config.cerebrum_model_id == "Qwen/Qwen3-VL-2B-Instruct" and not config.cerebrum_trust_remote_code
    assert config.action_delta_indices == list(range(20))
    assert config.observation_delta_indices is None and config.reward_delta_indices is None


def test_optimizer_and_scheduler_presets_follow_the_paper():
    config = SaiVLAConfig(device="cpu")
    optimizer = config.get_optimizer_preset()
    assert isinstance(optimizer, AdamWConfig)
    assert (optimizer.lr, optimizer.weight_decay, optimizer.grad_clip_norm) == (1e-4, 0.05, 1.0)
    scheduler = config.get_scheduler_preset()
    assert isinstance(scheduler, CosineDecayWithWarmupSchedulerConfig)
    assert scheduler.num_warmup_steps == 2000 and scheduler.peak_lr == 1e-4


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"n_action_steps": 30}, "n_action_steps"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"dim_model": 100, "n_heads": 8}, "divisible by `n_heads`"),
        ({"image_size": (250, 256)}, "multiple of `patch_size`"),
        ({"entropy_cap": 1.2}, "ln 3"),
        ({"ema_alpha": 1.0}, "ema_alpha"),
        ({"prompt_shuffle_prob": 1.5}, "prompt_shuffle_prob"),
        ({"prompt_template": "yaml"}, "prompt_template"),
        ({"cerebrum_layer_fractions": [0.5, 2.0]}, "cerebrum_layer_fractions"),
        ({"cerebrum_layer_indices": []}, "cerebrum_layer_indices"),
        ({"cerebrum_torch_dtype": "int8"}, "cerebrum_torch_dtype"),
        ({"class_weight_min": 3.0}, "class_weight_min"),
        ({"temperature_end": 0.0}, "Temperatures"),
        ({"n_obs_steps": 2}, "n_obs_steps"),
        ({"decoding": "argmax"}, "sigma_delta"),
        ({"label_window": 4}, "label_window"),
        ({"aux_object_position_weight": -1.0, "use_environment_state": False}, "aux_object_position_weight"),
        ({"aux_object_position_weight": 1.0}, "use_environment_state=false"),
        ({"env_state_goal_offset": True, "use_environment_state": False}, "env_state_goal_offset"),
    ],
)
def test_bad_values_name_the_field_and_the_value(overrides, message):
    with pytest.raises(ValueError, match=message):
        SaiVLAConfig(device="cpu", **overrides)


def test_entropy_cap_may_be_ln3():
    assert SaiVLAConfig(device="cpu", entropy_cap=math.log(3)).entropy_cap == math.log(3)


def _features(**inputs):
    return {key: PolicyFeature(type=kind, shape=shape) for key, (kind, shape) in inputs.items()}


def test_validate_features():
    config = SaiVLAConfig(device="cpu")
    config.input_features = _features(
        **{
            "observation.images.main": (FeatureType.VISUAL, (3, 64, 64)),
            "observation.state": (FeatureType.STATE, (16,)),
        }
    )
    config.output_features = _features(action=(FeatureType.ACTION, (16,)))
    config.validate_features()

    config.output_features = {}
    with pytest.raises(ValueError, match="needs an 'action' output"):
        config.validate_features()
    config.output_features = _features(action=(FeatureType.ACTION, (16,)))
    config.input_features = _features(**{"observation.state": (FeatureType.STATE, (16,))})
    with pytest.raises(ValueError, match="at least one camera"):
        config.validate_features()


def test_save_and_load_round_trip(tmp_path):
    config = SaiVLAConfig(device="cpu", cerebrum_model_id="embedded:tiny-qwen3-vl", cerebrum_layer_indices=[1, -1])
    config.save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert isinstance(loaded, SaiVLAConfig)
    assert loaded == config
