"""The `saivla` policy end to end on a tiny LeRobotDataset made here (paper §Method, §Execution Policy)."""

import copy

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors

from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.modeling_saivla import SaiVLAPolicy
from tests.tiny_dataset import make_tiny_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "dataset"
    make_tiny_dataset(root, num_episodes=2, episode_length=24)
    return LeRobotDataset("local/saivla_tiny", root=root, delta_timestamps={"action": [i / 10 for i in range(4)]})


def _policy(dataset, **overrides):
    config = SaiVLAConfig(**{**TINY_POLICY_OVERRIDES, **overrides})
    torch.manual_seed(0)
    return make_policy(config, ds_meta=dataset.meta)


def _batch(dataset, policy, indices=(0, 5, 30, 40)):
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    frames = [dataset[i] for i in indices]
    batch = {
        key: torch.stack([f[key] for f in frames]) for key in frames[0] if isinstance(frames[0][key], torch.Tensor)
    }
    batch["task"] = [f["task"] for f in frames]
    return preprocessor(batch)


@pytest.fixture(scope="module")
def policy(dataset):
    return _policy(dataset)


def test_factory_resolves_policy_class_and_calibrates_from_the_dataset(policy):
    assert get_policy_class("saivla") is SaiVLAPolicy
    calibration = policy.config.tokenizer_calibration
    assert calibration["dim_kinds"] == ["joint", "joint", "joint", "gripper"]
    assert calibration["step"][0] == pytest.approx(torch.pi / 180)
    assert calibration["step"][3] == pytest.approx(0.05 * 0.04)  # 5% of the gripper's range
    assert policy.config.cerebrum_hidden_size == 64
    # Neither frozen module is part of the checkpoint.
    keys = policy.state_dict().keys()
    assert not any(k.startswith(("cerebrum", "_frozen", "text_encoder")) or ".vlm." in k for k in keys)
    assert "optimizer_step" in keys and "class_weights" in keys
    assert policy.executor.config.temperature == policy.config.temperature_end  # inference uses the annealed τ
    # Sigma-delta decoding by default, dividing out the class weights the loss trains the head with.
    assert policy.config.decoding == policy.executor.config.decoding == "sigma_delta"
    assert torch.equal(policy.executor._class_weights, policy.class_weights)


def test_the_gripper_targets_are_bounded_by_the_data_range(policy, dataset):
    """Anti-windup (executor.py): the calibration records the data's action range and the executor clamps the
    gripper's integrated target to it; the arm joints stay unbounded; a checkpoint without the range, or the switch
    off, decodes without bounds."""
    from lerobot_saivla.modeling_saivla import executor_target_bounds
    from lerobot_saivla.tokenizer import TernaryCalibration

    actions = torch.stack([dataset.hf_dataset[i]["action"] for i in range(len(dataset.hf_dataset))])  # (N, D)
    calibration = TernaryCalibration.from_dict(policy.config.tokenizer_calibration)
    assert calibration.action_min == pytest.approx(actions.amin(0).tolist())
    low, high = executor_target_bounds(policy.config, calibration)
    assert low[3].item() == pytest.approx(actions[:, 3].min().item())
    assert high[3].item() == pytest.approx(actions[:, 3].max().item())
    assert torch.isinf(low[:3]).all() and torch.isinf(high[:3]).all()
    assert policy.executor._target_bounds is not None and policy.executor.config.gripper_reanchor_tolerance == 0.0
    # A chunk of "close" steps on the gripper stops at the data's smallest opening.
    state = torch.tensor([[0.0, 0.0, 0.0, float(actions[:, 3].min()) + 0.001]])  # half a step above it
    logits = torch.zeros(1, policy.config.chunk_size, 4, 3)
    logits[..., 3, 0] = 20.0  # the gripper: class -1 at every step
    targets = policy.executor.rollout_chunk(logits, state)  # a fresh chunk anchored on `state`
    policy.executor.reset()
    assert targets[0, :, 3].min().item() == pytest.approx(actions[:, 3].min().item())
    switched_off = copy.deepcopy(policy.config)
    switched_off.clamp_gripper_targets = False
    assert executor_target_bounds(switched_off, calibration) is None
    old = {k: v for k, v in policy.config.tokenizer_calibration.items() if k not in ("action_min", "action_max")}
    assert executor_target_bounds(policy.config, TernaryCalibration.from_dict(old)) is None


def test_forward_returns_a_finite_loss_and_leaves_the_batch_unchanged(policy, dataset):
    batch = _batch(dataset, policy)
    snapshot = {k: v.clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v) for k, v in batch.items()}
    policy.train()
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and loss.requires_grad
    assert {"cross_entropy", "entropy", "temporal_kl", "temperature", "accuracy", "jitter_rate"} <= set(info)
    assert info["confusion_per_dim"].shape == (4, 3, 3) and info["accuracy_per_dim"].shape == (4,)
    # The per-dimension confusion counts every unpadded (sample, step) cell once.
    assert int(info["confusion_per_dim"].sum()) == int((~batch["action_is_pad"]).sum()) * 4
    assert batch.keys() == snapshot.keys()
    for key, value in snapshot.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(batch[key], value), key
        else:
            assert batch[key] == value, key


def test_attention_dropout_reaches_the_pons_not_the_residual_dropout(dataset):
    policy = _policy(dataset, dropout=0.3, attention_dropout=0.1)
    assert policy.pons.cross_layer_attention.dropout == 0.1 and policy.pons.glu.dropout.p == 0.3
    assert _policy(dataset, dropout=0.3).pons.cross_layer_attention.dropout == 0.0


def test_only_pons_and_cerebellum_train_and_the_loss_decreases_on_one_batch(dataset):
    policy = _policy(dataset)
    batch = _batch(dataset, policy)
    policy.train()
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    trainable = {id(p) for p in policy.get_optim_params()}
    assert trainable == {id(p) for p in [*policy.pons.parameters(), *policy.cerebellum.parameters()]}
    losses = []
    for _ in range(25):
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0]
    assert int(policy.optimizer_step) == 25
    assert policy.training_temperature == pytest.approx(policy.config.temperature_end)


def test_label_window_reaches_the_loss(policy, dataset):
    # The duty-cycle target replaces the one-hot labels inside the policy's loss; window 1 is the paper's loss.
    batch = _batch(dataset, policy)
    policy.eval()  # no dropout: the same logits for both windows
    with torch.no_grad():
        _, one_hot = policy.forward(batch)
        policy.config.label_window = 3
        try:
            _, duty = policy.forward(batch)
        finally:
            policy.config.label_window = 1
    assert one_hot["accuracy"] == duty["accuracy"]  # same logits and labels
    assert duty["cross_entropy"] != pytest.approx(one_hot["cross_entropy"], rel=1e-4)


def test_select_action_chunks_and_cerebrum_cadence(policy, dataset):
    policy.eval()
    batch = _batch(dataset, policy)
    observation = {k: v for k, v in batch.items() if k != "action" and k != "action_is_pad"}
    n, k = policy.config.cerebrum_interval, policy.config.chunk_size
    policy.reset()
    calls = policy.cerebrum_calls
    actions = [policy.select_action(observation) for _ in range(3 * n * k)]
    assert policy.cerebrum_calls - calls == 3  # one Cerebrum call per N chunks of K steps
    assert all(a.shape == (4, 4) for a in actions)
    policy.reset()
    policy.select_action(observation)
    assert policy.cerebrum_calls - calls == 4  # reset() forces a call
    chunk = policy.predict_action_chunk(observation)
    assert chunk.shape == (4, k, 4)
    # Targets move at most δ per step from the measured state (EMA of ternary steps).
    state = policy.physical_state(observation)
    step = policy.tokenizer.step
    assert ((chunk[:, 0] - state).abs() <= step + 1e-6).all()


def _count_calls(module, name: str) -> list[int]:
    """Wrap ``module.name`` so that each call appends to the returned list (the real method still runs)."""
    calls, original = [], getattr(module, name)

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    setattr(module, name, counted)
    return calls


@pytest.mark.parametrize("n_action_steps", [2, 4])
def test_n_action_steps_gives_acts_forwards_and_the_cerebrum_runs_at_the_cache_cadence(dataset, n_action_steps):
    from lerobot.policies.act.configuration_act import ACTConfig

    from lerobot_saivla.cache.identity import cadence_frames

    saivla = _policy(dataset, n_action_steps=n_action_steps).eval()  # K = 4, N = 2
    act = make_policy(
        ACTConfig(device="cpu", pretrained_backbone_weights=None, dim_model=16, n_heads=2, dim_feedforward=32,
                  n_encoder_layers=1, n_decoder_layers=1, chunk_size=4, n_action_steps=n_action_steps, latent_dim=8),
        ds_meta=dataset.meta,
    ).eval()  # fmt: skip
    batch = _batch(dataset, saivla, indices=(0,))
    observation = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    forwards = {"saivla": _count_calls(saivla, "chunk_logits"), "act": _count_calls(act.model, "forward")}
    saivla.reset(), act.reset()
    cerebrum_frames = []
    for frame in range(12):
        calls = saivla.cerebrum_calls
        saivla.select_action(observation)
        act.select_action({k: v for k, v in observation.items() if k != "task"})
        if saivla.cerebrum_calls > calls:
            cerebrum_frames.append(frame)
    assert len(forwards["saivla"]) == len(forwards["act"]) == 12 // n_action_steps  # one forward per n steps
    # The Cerebrum runs every N chunks of n_action_steps: the frames the Stage-A cache is built at.
    interval = cadence_frames(saivla.config)
    assert interval == 2 * n_action_steps and cerebrum_frames == list(range(0, 12, interval))


def test_save_and_load_give_identical_parameters_and_actions(policy, dataset, tmp_path):
    policy.eval()
    policy.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    config.pretrained_path = tmp_path
    loaded = make_policy(config, ds_meta=dataset.meta)
    assert loaded.config.tokenizer_calibration == policy.config.tokenizer_calibration
    original, restored = policy.state_dict(), loaded.state_dict()
    assert original.keys() == restored.keys()
    for key in original:
        assert torch.equal(original[key], restored[key]), key
    batch = _batch(dataset, policy)
    observation = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    policy.reset()
    loaded.reset()
    for _ in range(6):
        assert torch.equal(policy.select_action(observation), loaded.select_action(observation))


def test_policy_renders_its_own_model_card_offline(policy):
    card = policy.generate_model_card("local/saivla_tiny", "saivla", None, ["sim"])  # as push_model_to_hub calls it
    assert "library_name: lerobot" in str(card) and "- saivla" in str(card) and "- sim" in str(card)
    assert "K = 4 steps × D = 4 dims" in card.text


def test_two_cameras_and_another_action_width(tmp_path):
    root = tmp_path / "two_cams"
    make_tiny_dataset(root, num_episodes=1, episode_length=12, cameras=("main", "wrist"))
    dataset = LeRobotDataset("local/two_cams", root=root, delta_timestamps={"action": [i / 10 for i in range(4)]})
    policy = _policy(dataset)
    assert policy.cerebellum.num_views == 2 and policy.cerebrum_image_keys == ["observation.images.main"]
    batch = _batch(dataset, policy, indices=(0, 3))
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (
            lambda b: b.pop("observation.images.main"),
            r"Missing camera 'observation.images.main' \(expected \(B, 3, 32, 32\)\)",
        ),
        (lambda b: b.update({"observation.state": b["observation.state"][:, :3]}), r"must be \(B, 4\), got \(4, 3\)"),
        (lambda b: b.update({"action": b["action"][..., :2]}), r"'action' must be \(B, 4, 4\), got \(4, 4, 2\)"),
        (lambda b: b["observation.state"].__setitem__((0, 0), float("nan")), "got 1 NaN/inf"),
        (lambda b: b["action"].__setitem__((1, 2, 0), float("inf")), "`action` must be finite; got 1 NaN/inf"),
        (lambda b: b.update({"task": ["only one"]}), "as 4 strings"),
    ],
)
def test_bad_input_names_the_key_and_the_shapes(policy, dataset, mutate, message):
    batch = _batch(dataset, policy)
    mutate(batch)
    with pytest.raises(ValueError, match=message):
        policy.forward(batch)


def test_text_encoder_can_be_fine_tuned(dataset):
    policy = _policy(dataset, freeze_text_encoder=False)
    encoder_params = {id(p) for p in policy.text_encoder.encoder.parameters()}
    assert encoder_params <= {id(p) for p in policy.get_optim_params()}
    assert any(key.startswith("text_encoder_trainable.") for key in policy.state_dict())
    batch = _batch(dataset, policy, indices=(0, 5))
    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.text_encoder.encoder.parameters())


def test_the_per_step_query_layout_trains_acts_and_round_trips(dataset, tmp_path):
    policy = _policy(dataset, action_query_layout="per_step")
    assert policy.cerebellum.action_queries.shape == (4, 32)  # K queries instead of K·D
    batch = _batch(dataset, policy)
    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and policy.cerebellum.head.proj.weight.grad.abs().sum() > 0
    policy.eval()
    policy.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    assert config.action_query_layout == "per_step"
    config.pretrained_path = tmp_path
    loaded = make_policy(config, ds_meta=dataset.meta)
    observation = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    policy.reset()
    loaded.reset()
    for _ in range(5):
        assert torch.equal(policy.select_action(observation), loaded.select_action(observation))


def test_an_unknown_query_layout_names_the_choices():
    with pytest.raises(ValueError, match=r"`action_query_layout` must be one of \('per_dimension', 'per_step'\)"):
        SaiVLAConfig(**{**TINY_POLICY_OVERRIDES, "action_query_layout": "per_token"})
