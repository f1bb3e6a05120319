"""`saivla_bimanual` through LeRobot: its env factory with ACT, and the real `lerobot-eval` with a `saivla`
checkpoint trained by the real `lerobot-train`, from its folder and by Hub repo id (offline, from a local cache)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.offline_hub import place_in_hf_cache
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]


def test_make_env_builds_multi_task_vector_envs_and_act_steps_them():
    from lerobot.configs.types import FeatureType
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    config = EnvConfig.get_choice_class("saivla_bimanual")(
        task="put_in_pot,move_by_distance", task_ids=[0, 4], observation_height=32, observation_width=32
    )
    envs = make_env(config, n_envs=2)
    assert {suite: sorted(v) for suite, v in envs.items()} == {"put_in_pot": [0, 4], "move_by_distance": [0, 4]}
    features = env_to_policy_features(config)
    assert features["observation.images.main"].shape == (3, 32, 32)
    assert features["observation.state"].shape == (16,) and features["action"].shape == (16,)
    act = ACTPolicy(
        ACTConfig(
            device="cpu",
            pretrained_backbone_weights=None,
            chunk_size=5,
            n_action_steps=5,
            input_features={k: v for k, v in features.items() if v.type is not FeatureType.ACTION},
            output_features={k: v for k, v in features.items() if v.type is FeatureType.ACTION},
        )
    ).eval()
    vec = envs["move_by_distance"][4]
    observation, _ = vec.reset(seed=[3, 4])
    assert list(vec.call("task_description")) == ["move the blue cube left by 5 cm"] * 2
    for _ in range(3):
        with torch.no_grad():
            action = act.select_action(preprocess_observation(observation))
        observation, _, _, _, info = vec.step(action.numpy())
    assert observation["agent_pos"].shape == (2, 16) and "is_success" in info
    for suite in envs.values():
        for env in suite.values():
            env.close()


@pytest.mark.integration
def test_lerobot_eval_runs_a_saivla_checkpoint_on_the_sim(tmp_path):
    make_sim_dataset(tmp_path / "dataset", num_episodes=1, episode_length=24, image_size=(32, 32))
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
    flags = [
        f"--policy.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}" for k, v in TINY_POLICY_OVERRIDES.items()
    ]
    train = subprocess.run(
        [str(BIN / "lerobot-train"), "--policy.type=saivla", "--policy.push_to_hub=false",
         "--dataset.repo_id=local/saivla_sim_tiny", f"--dataset.root={tmp_path / 'dataset'}",
         f"--output_dir={tmp_path / 'train'}", "--wandb.enable=false", "--steps=2", "--save_freq=2",
         "--batch_size=2", "--num_workers=0", *flags],
        capture_output=True, text=True, timeout=900, env=env,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-4000:]
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    # The folder, and the same checkpoint by Hub repo id from a local Hugging Face cache (offline).
    place_in_hf_cache(checkpoint, "someone/saivla-trained", tmp_path / "hf_cache")
    for name, path in (("folder", checkpoint), ("hub", "someone/saivla-trained")):
        evaluation = subprocess.run(
            [str(BIN / "lerobot-eval"), f"--config_path={REPO / 'configs/env/saivla_bimanual_put_in_pot.json'}",
             f"--policy.path={path}", "--env.task_ids=[0]", "--env.observation_height=32",
             "--env.observation_width=32", "--env.episode_length=12", "--eval.n_episodes=1",
             "--policy.device=cpu", f"--output_dir={tmp_path / 'eval' / name}"],
            capture_output=True, text=True, timeout=900, env={**env, "HF_HUB_CACHE": str(tmp_path / "hf_cache")},
        )  # fmt: skip
        assert evaluation.returncode == 0, evaluation.stdout[-3000:] + evaluation.stderr[-4000:]
        results = json.loads(next((tmp_path / "eval" / name).rglob("eval_info.json")).read_text())
        assert results["overall"]["n_episodes"] == 1


@pytest.mark.parametrize("preset", sorted((REPO / "configs" / "env").glob("*.json")), ids=lambda p: p.stem)
def test_env_presets_parse_as_eval_configs(preset):
    import draccus
    from lerobot.configs.eval import EvalPipelineConfig

    import lerobot_saivla  # noqa: F401  (registers saivla_bimanual)

    with draccus.config_type("json"):
        config = draccus.parse(EvalPipelineConfig, str(preset), args=[])
    assert config.env.type == "saivla_bimanual"
    assert config.env.suites == [json.loads(preset.read_text())["env"]["task"]]
    assert config.env.features["pixels/main"].shape == (256, 256, 3)
