"""The privileged environment state (object pose + goal) end to end: env → generator → policy token → evaluation.

It is LeRobot's `observation.environment_state`: ACT consumes it natively, `saivla` as a second state token; the
evaluation turns it on in the env when the checkpoint reads it. Used for the perception upper bound (README).
"""

import os

import numpy as np
import pytest
import torch

from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
from lerobot_saivla.envs.expert import ScriptedExpert
from lerobot_saivla.robot.model import ENVIRONMENT_STATE_NAMES

os.environ.setdefault("MUJOCO_GL", "egl")
pytestmark = pytest.mark.integration


def _env_state_matches_the_sim(env, observation):
    pose = env.data.qpos[env._object_qpos : env._object_qpos + 7]
    np.testing.assert_allclose(observation["environment_state"][:7], pose, atol=1e-6)
    assert env.observation_space.contains(observation)


def test_env_reports_the_object_pose_and_the_goal():
    move = SaiVLABimanualEnv("move_by_distance", 1, 16, 16, environment_state=True)
    observation, _ = move.reset(seed=3)
    assert observation["environment_state"].shape == (len(ENVIRONMENT_STATE_NAMES),) == (10,)
    _env_state_matches_the_sim(move, observation)
    goal = observation["environment_state"][7:]
    np.testing.assert_allclose(goal[:2], move._start_xy + np.asarray(move.spec_task.displacement), atol=1e-6)
    expert = ScriptedExpert(move)
    expert.reset()
    for _ in range(move.spec_task.max_steps):
        observation, _, terminated, _, info = move.step(expert.act())
        if terminated:
            break
    assert info["is_success"]  # the expert moved the cube: the pose follows it, the goal stays
    _env_state_matches_the_sim(move, observation)
    assert info["object_displacement"] > 0.03
    np.testing.assert_allclose(observation["environment_state"][7:], goal)
    # At the goal: the object's xy is the goal's within the task's tolerance.
    assert np.linalg.norm(observation["environment_state"][:2] - goal[:2]) == pytest.approx(
        info["position_error"], abs=1e-5
    )

    pot = SaiVLABimanualEnv("put_in_pot", 0, 16, 16, environment_state=True)
    observation, _ = pot.reset(seed=3)
    np.testing.assert_allclose(observation["environment_state"][7:], pot.data.mocap_pos[0], atol=1e-6)
    assert "environment_state" not in SaiVLABimanualEnv("put_in_pot", 0, 16, 16).reset(seed=3)[0]
    with pytest.raises(ValueError, match="needs an object task"):
        SaiVLABimanualEnv("fold_cloth", 0, 16, 16, environment_state=True)


def test_the_lerobot_env_config_maps_it_to_observation_environment_state():
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig

    config = SaiVLABimanualEnvConfig(task="move_by_distance", task_ids=[0], observation_height=16,
                                     observation_width=16, environment_state=True)  # fmt: skip
    assert env_to_policy_features(config)[OBS_ENV_STATE].shape == (10,)
    vector_env = config.create_envs(1)["move_by_distance"][0]
    observation, _ = vector_env.reset(seed=[0])
    assert preprocess_observation(observation)[OBS_ENV_STATE].shape == (1, 10)
    vector_env.close()
    assert OBS_ENV_STATE not in env_to_policy_features(SaiVLABimanualEnvConfig(task="move_by_distance"))


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    from lerobot_saivla.recording.generate import GeneratorConfig, generate_dataset

    root = tmp_path_factory.mktemp("envstate") / "dataset"
    config = GeneratorConfig(root=root, tasks={"move_by_distance": [1]}, episodes_per_task=1, image_size=(32, 32),
                             video=False, workers=1, environment_state=True)  # fmt: skip
    meta = generate_dataset(config)
    return root, meta


def test_the_generator_records_the_environment_state_of_every_frame(generated, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_saivla.recording.generate import GeneratorConfig

    root, meta = generated
    dataset = LeRobotDataset("local/saivla_bimanual", root=root)
    feature = dataset.meta.features["observation.environment_state"]
    assert feature["names"] == list(ENVIRONMENT_STATE_NAMES) and tuple(feature["shape"]) == (10,)
    env = SaiVLABimanualEnv("move_by_distance", 1, 32, 32, environment_state=True)
    first, _ = env.reset(seed=meta["episodes"][0]["seed"])
    np.testing.assert_allclose(dataset[0]["observation.environment_state"].numpy(), first["environment_state"])
    last = dataset[len(dataset) - 1]["observation.environment_state"].numpy()
    assert np.linalg.norm(last[:2] - first["environment_state"][:2]) > 0.03  # the recorded cube moved
    with pytest.raises(ValueError, match="cloth"):
        GeneratorConfig(root=tmp_path / "x", tasks={"fold_cloth": [0]}, environment_state=True)


def _policy(root, **overrides):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy

    from lerobot_saivla import SaiVLAConfig
    from tests.tiny_models import TINY_POLICY_OVERRIDES

    dataset = LeRobotDataset(
        "local/saivla_bimanual", root=root, delta_timestamps={"action": [i / 20 for i in range(4)]}
    )
    torch.manual_seed(0)
    return make_policy(SaiVLAConfig(**{**TINY_POLICY_OVERRIDES, **overrides}), ds_meta=dataset.meta), dataset


def _preprocessed_batch(policy, dataset, indices):
    """The frames at ``indices`` through the policy's own preprocessor, and their raw environment state (B, 10)."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.constants import OBS_ENV_STATE

    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    frames = [dataset[i] for i in indices]
    batch = {k: torch.stack([f[k] for f in frames]) for k in frames[0] if isinstance(frames[0][k], torch.Tensor)}
    batch["task"] = [f["task"] for f in frames]
    return preprocessor(batch), torch.stack([f[OBS_ENV_STATE] for f in frames])


def test_saivla_reads_the_environment_state_as_its_own_token(generated):
    from lerobot.utils.constants import OBS_ENV_STATE

    policy, dataset = _policy(generated[0])
    assert policy.env_state_dim == 10 and policy.cerebellum.env_state_projection is not None
    batch, raw = _preprocessed_batch(policy, dataset, (0, 40, 120))
    stats = dataset.meta.stats[OBS_ENV_STATE]
    mean, std = (torch.as_tensor(stats[k], dtype=torch.float32) for k in ("mean", "std"))
    torch.testing.assert_close(batch[OBS_ENV_STATE], (raw - mean) / (std + 1e-8))  # normalized as a state (MEAN_STD)
    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and policy.cerebellum.env_state_projection.weight.grad.abs().sum() > 0
    policy.eval()
    with torch.no_grad():
        context = policy.context_tokens(batch)
        base = policy.chunk_logits(batch, context)
        moved = policy.chunk_logits({**batch, OBS_ENV_STATE: batch[OBS_ENV_STATE] + 1.0}, context)
    assert not torch.allclose(base, moved)  # the token reaches the action queries
    del batch[OBS_ENV_STATE]
    with pytest.raises(ValueError, match="environment_state"):
        policy.forward(batch)


def test_use_environment_state_false_trains_a_vision_only_policy_on_the_same_dataset(generated, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_saivla.eval.runner import needs_environment_state

    policy, dataset = _policy(generated[0], use_environment_state=False)
    assert policy.env_state_dim == 0 and policy.cerebellum.env_state_projection is None
    assert OBS_ENV_STATE not in policy.config.input_features and OBS_ENV_STATE in dataset.meta.features
    batch, _ = _preprocessed_batch(policy, dataset, (0, 40))
    policy.eval()
    with torch.no_grad():
        context = policy.context_tokens(batch)
        base = policy.chunk_logits(batch, context)
        moved = policy.chunk_logits({**batch, OBS_ENV_STATE: batch[OBS_ENV_STATE] + 1.0}, context)
    torch.testing.assert_close(base, moved)  # the column is in the batch but never read
    policy.save_pretrained(tmp_path / "vision_only")
    assert not needs_environment_state(PreTrainedConfig.from_pretrained(tmp_path / "vision_only"))


def test_saivla_eval_gives_the_env_state_to_checkpoints_that_read_it(generated, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig

    from lerobot_saivla import SaiVLAConfig
    from lerobot_saivla.eval.runner import EvalConfig, PolicyDriver, evaluate, needs_environment_state
    from tests.tiny_models import TINY_POLICY_OVERRIDES, save_checkpoint

    meta = LeRobotDataset("local/saivla_bimanual", root=generated[0]).meta
    act = ACTConfig(device="cpu", pretrained_backbone_weights=None, dim_model=32, n_heads=2, dim_feedforward=64,
                    n_encoder_layers=1, n_decoder_layers=1, chunk_size=4, n_action_steps=4, latent_dim=8)  # fmt: skip
    for name, config in (("saivla", SaiVLAConfig(**TINY_POLICY_OVERRIDES)), ("act", act)):
        checkpoint = save_checkpoint(config, meta, tmp_path / name)
        assert needs_environment_state(PreTrainedConfig.from_pretrained(checkpoint))
        results = evaluate(
            EvalConfig(policy_path=str(checkpoint), output_dir=tmp_path / f"eval_{name}",
                       suites={"move_by_distance": [1]}, runs=1, episodes=1, batch_size=1, image_size=(32, 32),
                       episode_length=8),
            progress=False,
        )  # fmt: skip
        assert results["tasks"]["move_by_distance/1"]["summary"]["success"]["n"] == 1
        driver = PolicyDriver(checkpoint, "move_by_distance", (32, 32))
        env = SaiVLABimanualEnv("move_by_distance", 1, 32, 32, environment_state=True)
        observation, _ = env.reset(seed=0)
        driver.reset()
        assert driver.act(env, observation).shape == (16,)
    with pytest.raises(FileNotFoundError, match="pretrained_model"):  # a wrong path: said before its config is read
        PolicyDriver(tmp_path / "no_such_checkpoint", "move_by_distance", (32, 32))


def test_the_object_position_probe_teaches_a_pixel_policy_where_the_object_is(generated, tmp_path):
    """`aux_object_position_weight`: the dataset's environment state is a training target only — the probe of the
    visual tokens regresses the object's position in decimetres, the policy never reads it, inference needs none."""
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    policy, dataset = _policy(generated[0], use_environment_state=False, aux_object_position_weight=1.0)
    assert policy.env_state_dim == 0 and OBS_ENV_STATE not in policy.config.input_features
    assert policy.cerebellum.visual_probe is not None
    batch, raw = _preprocessed_batch(policy, dataset, (0, 40, 120))
    # Not an input, so not normalized: the target is the recorded position in decimetres.
    torch.testing.assert_close(policy._object_position_target(batch), raw[:, :3] / 0.1)

    policy.train()
    with_probe, info = policy.forward(batch)
    assert {"object_position_loss", "object_position_error_cm"} <= set(info)
    policy.config.aux_object_position_weight = 0.0
    without, info_without = policy.forward(batch)
    policy.config.aux_object_position_weight = 1.0
    assert "object_position_loss" not in info_without  # the loss adds the weighted probe loss, nothing else
    assert (with_probe - without).item() == pytest.approx(info["object_position_loss"], rel=1e-2)
    # It learns: a few Adam steps on these three frames bring the probe's error down.
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    errors = []
    for _ in range(40):
        optimizer.zero_grad()
        loss, info = policy.forward(batch)
        loss.backward()
        optimizer.step()
        errors.append(info["object_position_error_cm"])
    assert errors[-1] < errors[0] / 3, errors

    # Inference neither runs the probe nor needs the environment state; the probe round-trips with the checkpoint.
    policy.eval()
    del batch[OBS_ENV_STATE]
    assert policy.predict_action_chunk(batch).shape == (3, 4, 16)
    policy.save_pretrained(tmp_path / "probe")
    loaded = SaiVLAPolicy.from_pretrained(tmp_path / "probe")
    torch.testing.assert_close(loaded.cerebellum.visual_probe.state_dict(), policy.cerebellum.visual_probe.state_dict())
    policy.train()
    with pytest.raises(ValueError, match="--environment-state"):
        policy.forward(batch)


def test_the_goal_offset_input_and_function_preserving_warm_starts(generated, tmp_path):
    """`env_state_goal_offset`: the env-state token also reads goal − object (dm, from the state in metres). Turning
    it (or the auxiliary probe) on over a checkpoint trained without it grows the weights so the loaded policy acts
    exactly as the checkpoint did."""
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    policy, dataset = _policy(generated[0], env_state_goal_offset=True)
    assert policy.cerebellum.env_state_projection.in_features == 10 + 3
    batch, raw = _preprocessed_batch(policy, dataset, (0, 40, 120))
    given = policy._env_state_input(batch)
    torch.testing.assert_close(given[:, :10], batch[OBS_ENV_STATE])
    torch.testing.assert_close(given[:, 10:], (raw[:, 7:10] - raw[:, :3]) / 0.1, atol=1e-4, rtol=1e-4)

    stats = dataset.meta.stats
    for name, overrides, grown in (
        ("pose", {}, {"env_state_goal_offset": True}),
        ("pixels", {"use_environment_state": False}, {"aux_object_position_weight": 1.0}),
        ("conditioned", {}, {"query_state_conditioning": True}),
    ):
        base, _ = _policy(generated[0], **overrides)
        base.save_pretrained(tmp_path / name)
        config = base.config.__class__.from_pretrained(tmp_path / name)
        for key, value in grown.items():
            setattr(config, key, value)
        warm = SaiVLAPolicy.from_pretrained(tmp_path / name, config=config, dataset_stats=stats).eval()
        base.eval()
        if name == "pose":
            weight = warm.cerebellum.env_state_projection.weight
            torch.testing.assert_close(weight[:, :10], base.cerebellum.env_state_projection.weight)
            assert torch.count_nonzero(weight[:, 10:]) == 0
            assert torch.count_nonzero(warm._env_state_input(batch)[:, 10:]) > 0  # the new input is there, unread
        elif name == "pixels":
            assert warm.cerebellum.visual_probe is not None and base.cerebellum.visual_probe is None
        else:  # the queries' state MLP: there, zero at its output, and trained by the loss from the first step
            last = warm.cerebellum.query_conditioning[-1]
            assert base.cerebellum.query_conditioning is None and torch.count_nonzero(last.weight) == 0
            warm.train()
            loss, _ = warm.forward(batch)
            loss.backward()
            assert torch.count_nonzero(last.weight.grad) > 0
            warm.zero_grad(set_to_none=True)
            warm.eval()
        with torch.no_grad():
            context = base.context_tokens(batch)
            torch.testing.assert_close(warm.chunk_logits(batch, context), base.chunk_logits(batch, context))
        # The grown checkpoint reloads plainly (its tensors fit its config now).
        warm.save_pretrained(tmp_path / f"{name}_grown")
        SaiVLAPolicy.from_pretrained(tmp_path / f"{name}_grown")


def test_an_estimator_policy_reads_the_state_from_its_camera_and_trains_without_it(generated, tmp_path):
    """`environment_state_estimator`: the env-state token reads the (frozen) estimator's reading of the main view,
    normalized with the dataset's statistics of the state; the state leaves the inputs (lerobot-eval's env need not
    give it), the batch's column is never read, the estimator gets no gradient, and a fine-tune on a dataset without
    the state keeps the normalization the checkpoint came with."""
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_saivla.estimator import StateEstimator, estimator_spec
    from lerobot_saivla.eval.runner import needs_environment_state
    from lerobot_saivla.modeling_saivla import SaiVLAPolicy

    spec = estimator_spec(StateEstimator((32, 32), 10, channels=8, keypoints=4, hidden=16), "observation.images.main",
                          (3, 7))  # fmt: skip
    policy, dataset = _policy(generated[0], environment_state_estimator=spec)
    assert OBS_ENV_STATE not in policy.config.input_features and not needs_environment_state(policy.config)
    assert policy.env_state_dim == 10 and policy.cerebellum.env_state_projection.in_features == 10
    stats = dataset.meta.stats[OBS_ENV_STATE]
    torch.testing.assert_close(policy.env_state_shift, torch.as_tensor(stats["mean"], dtype=torch.float32))
    batch, _ = _preprocessed_batch(policy, dataset, (0, 40, 120))
    with torch.no_grad():
        policy.estimator_mean.copy_(torch.as_tensor(stats["mean"], dtype=torch.float32))
        policy.estimator_std.copy_(torch.as_tensor(stats["std"], dtype=torch.float32))
    physical = policy.estimated_env_state(batch, normalized=False)
    assert torch.allclose(physical[:, 3:7].norm(dim=-1), torch.ones(3))  # the quaternion slice is a unit one
    expected = policy.state_estimator(batch["observation.images.main"]) * policy.estimator_std + policy.estimator_mean
    torch.testing.assert_close(physical[:, :3], expected[:, :3])
    normalized = (physical - policy.env_state_shift) / policy.env_state_scale
    torch.testing.assert_close(policy._env_state_input(batch), normalized)

    policy.train()
    assert not policy.state_estimator.training
    loss, _ = policy.forward({k: v for k, v in batch.items() if k != OBS_ENV_STATE})  # no state in the batch
    loss.backward()
    assert torch.isfinite(loss) and policy.cerebellum.env_state_projection.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in policy.state_estimator.parameters())
    assert not any(p is q for p in policy.get_optim_params() for q in policy.state_estimator.parameters())
    policy.eval()
    with torch.no_grad():
        context = policy.context_tokens(batch)
        base = policy.chunk_logits(batch, context)
        torch.testing.assert_close(policy.chunk_logits({**batch, OBS_ENV_STATE: batch[OBS_ENV_STATE] + 1.0}, context),
                                   base)  # the batch's column is never read  # fmt: skip
        dimmed = {**batch, "observation.images.main": batch["observation.images.main"] * 0.5}
        assert not torch.allclose(policy._env_state_input(dimmed), policy._env_state_input(batch))

    policy.save_pretrained(tmp_path / "estimator_policy")
    no_state = {k: v for k, v in dataset.meta.stats.items() if k != OBS_ENV_STATE}
    loaded = SaiVLAPolicy.from_pretrained(tmp_path / "estimator_policy", dataset_stats=no_state)
    for name in ("env_state_shift", "env_state_scale", "estimator_mean", "estimator_std"):
        torch.testing.assert_close(getattr(loaded, name), getattr(policy, name))
    with pytest.raises(ValueError, match="keys"):
        _policy(generated[0], environment_state_estimator={"image_key": "observation.images.main"})
    with pytest.raises(ValueError, match="not an input of this policy"):
        _policy(generated[0], environment_state_estimator={**spec, "image_key": "observation.images.left"})
    with pytest.raises(ValueError, match="use_environment_state=false"):
        _policy(generated[0], environment_state_estimator=spec, use_environment_state=False)
