"""The `saivla` model card renders offline from the package data with valid Hub metadata."""

import pytest
import yaml
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.model_card import render_model_card


@pytest.fixture
def config():
    config = SaiVLAConfig(device="cpu", cerebrum_model_id="embedded:tiny-qwen3-vl", cerebrum_hidden_size=64)
    config.input_features = {"observation.images.main": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 256, 256))}
    config.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(16,))}
    return config


def test_card_has_valid_metadata_and_the_architecture(config):
    card = render_model_card(config, "local/saivla_bimanual", tags=["bimanual"], training_command="lerobot-train ...")
    metadata = yaml.safe_load(str(card).split("---")[1])
    assert metadata["library_name"] == "lerobot" and metadata["pipeline_tag"] == "robotics"
    assert {"lerobot", "saivla", "robotics", "bimanual"} <= set(metadata["tags"])
    assert metadata["datasets"] == "local/saivla_bimanual" and metadata["license"] == "apache-2.0"
    text = card.text
    assert "`embedded:tiny-qwen3-vl`" in text and "Nc = 24" in text and "K = 20 steps × D = 16 dims" in text
    assert "random weights and no language understanding" in text  # honest about the embedded Cerebrum
    assert "## Intended use and limitations" in text and "emergency stop" in text  # the paper's safety limits
    assert "## License\n\napache-2.0" in text
    assert "lerobot-train ..." in text and "@article{shi2026saivla0" in text
    assert "## Evaluation" not in text


def test_card_includes_an_evaluation_table_when_given(config):
    rows = [{"task": "put_in_pot/0", "success": "0.80 ± 0.05", "jitter": "0.01", "jerk": "0.2", "latency": "40 / 12",
             "sr_cn": "0.3"}]  # fmt: skip
    card = render_model_card(config, "local/x", evaluation=rows)
    assert "| put_in_pot/0 | 0.80 ± 0.05 | 0.01 | 0.2 | 40 / 12 | 0.3 |" in card.text


def test_the_training_command_names_the_closest_preset_and_only_what_differs_from_it():
    import json

    from lerobot_saivla.configuration_saivla import preset_path
    from lerobot_saivla.model_card import train_command_from_config

    policy = json.loads(preset_path("saivla_cpu_fast").read_text())["policy"]
    policy.update(
        use_environment_state=False,
        aux_object_position_weight=1.0,
        cerebrum_cache="/somewhere/cache",
        device="cpu",
        tokenizer_calibration={"step": [0.005]},
    )  # the last three: derived, left out
    train = {"dataset": {"repo_id": "local/x"}, "policy": policy, "steps": 4000, "batch_size": 32, "seed": 1000}
    assert train_command_from_config(train) == (
        "lerobot-train --config_path=configs/policy/saivla_cpu_fast.json --dataset.repo_id=local/x "
        "--policy.aux_object_position_weight=1.0 --policy.use_environment_state=false --steps=4000 --batch_size=32 "
        "--seed=1000"
    )
    warm = {**train, "policy": {**policy, "pretrained_path": "runs/r1/checkpoints/011000/pretrained_model"}}
    assert train_command_from_config(warm).endswith(
        " --seed=1000 --policy.path=runs/r1/checkpoints/011000/pretrained_model"
    )
    defaults = train_command_from_config({"dataset": {"repo_id": "local/x"}, "policy": {"dim_model": 1024}})
    assert defaults == "lerobot-train --policy.type=saivla --dataset.repo_id=local/x"  # the defaults: no preset


def test_the_eval_line_carries_the_env_flags_the_checkpoint_needs(config):
    from lerobot_saivla.model_card import sim_env_flags

    assert sim_env_flags(config) == " --env.observation_height=256 --env.observation_width=256"  # joint mode
    config.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(14,))}
    config.input_features["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(10,))
    config.image_size = (64, 64)
    assert sim_env_flags(config) == (" --env.observation_height=64 --env.observation_width=64 "
                                     "--env.action_mode=end_effector --env.environment_state=true")  # fmt: skip


def test_the_rl_command_reproduces_the_run_and_the_card_shows_it(config):
    """`rl_command_from_config` of a run's saved settings parses back (by `saivla rl`'s own parser) to the same
    `RLConfig`, naming only the settings that differ from the defaults; the card shows it after the training."""
    import dataclasses
    import shlex

    from lerobot_saivla.cli import build_parser
    from lerobot_saivla.hub import rl_command_from_config
    from lerobot_saivla.rl import RLConfig, rl_settings

    run = RLConfig(policy_path="pretrained/saivla-bimanual-sim", output_dir="/tmp/machine/path", suite="put_in_pot",
                   task_ids=[0, 1, 2], iterations=12, num_envs=6, chunks=20, image_size=(64, 64), seed=2000000,
                   head_only=True, exploration_temperature=0.2)  # fmt: skip
    settings = rl_settings(run)
    assert "output_dir" not in settings  # a machine path, not a setting
    command = rl_command_from_config(settings)
    assert command.startswith(
        "saivla rl --policy-path pretrained/saivla-bimanual-sim --suite put_in_pot --task-ids 0 1 2"
    )
    assert "--head-only" in command and "--exploration-temperature 0.2" in command
    assert "--learning-rate" not in command and "--kl-coef" not in command  # defaults left out
    args = build_parser().parse_args(shlex.split(command.replace("<folder>", "/tmp/machine/path"))[1:])
    parsed = RLConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(RLConfig)})
    assert rl_settings(parsed, with_output_dir=True) == rl_settings(run, with_output_dir=True)

    card = render_model_card(config, "local/saivla_bimanual", training_command="lerobot-train ...", rl_command=command)
    text = card.text
    assert (
        text.index("lerobot-train ...")
        < text.index("fine-tuned in the sim by Cerebellum-only RL")
        < text.index(command)
    )
    assert "Cerebellum-only RL" not in render_model_card(config, None, training_command="lerobot-train ...").text


def test_the_card_says_how_an_attached_estimator_is_read_at_inference(config):
    from lerobot_saivla.estimator import StateEstimator, estimator_spec
    from lerobot_saivla.model_card import environment_state_summary

    config.environment_state_estimator = estimator_spec(StateEstimator((64, 64), 10), "observation.images.main",
                                                        (3, 7))  # fmt: skip
    plain = environment_state_summary(config)
    assert plain.startswith("read from the main view (64x64) by a frozen StateEstimator (146 k parameters")
    assert "held" not in plain and "grasp centre" not in plain
    config.estimator_goal_hold_chunks, config.estimator_track_object_in_hand = 1, True
    both = environment_state_summary(config)
    assert both.startswith(plain)
    assert "the goal read on an episode's first 1 chunk(s) and held (`estimator_goal_hold_chunks`)" in both
    assert "carried with its hand's grasp centre from the robot state (`estimator_track_object_in_hand`)" in both
    card = render_model_card(config, "local/x", training_command="lerobot-train ...")
    assert f"| Environment state | {both} |" in card.text
    assert "--output-dir <folder> --goal-hold-chunks 1 --track-object-in-hand`" in card.text  # how to attach it so
    config.decoding = "hysteresis"  # not the default decoding: the attach example sets it too
    card = render_model_card(config, "local/x", training_command="lerobot-train ...")
    assert "--output-dir <folder> --goal-hold-chunks 1 --track-object-in-hand --decoding hysteresis`" in card.text
