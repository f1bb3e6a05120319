"""Ternary action tokenizer (paper §Action Labeling): error-feedback labels, calibration, kinds, errors."""

from __future__ import annotations

import json
import math

import pytest
import torch

from lerobot_saivla.tokenizer import (
    DIM_KINDS,
    TernaryActionTokenizer,
    TernaryCalibration,
    calibrate_ternary_tokenizer,
    classes_to_labels,
    default_steps,
    infer_dim_kinds,
    infer_joint_units,
    label_reproduction,
    labels_to_classes,
)

JOINT = math.radians(1.0)


def make_calibration(steps: list[float], kinds: list[str] | None = None, **kwargs) -> TernaryCalibration:
    """A hand-made calibration: deadband δ/2, unit class weights, speed limit δ."""
    return TernaryCalibration(
        step=steps,
        deadband=[0.5 * s for s in steps],
        class_weights=[[1.0, 1.0, 1.0] for _ in steps],
        speed_limit=list(steps),
        dim_kinds=kinds or ["joint"] * len(steps),
        **kwargs,
    )


def naive_sign_labels(actions: torch.Tensor, anchor: torch.Tensor, deadband: float) -> torch.Tensor:
    """The paper's rule read literally: the sign of each per-step delta, 0 inside the deadband. (B, K, D)."""
    deltas = torch.diff(actions, dim=1, prepend=anchor[:, None])
    return torch.where(deltas.abs() > deadband, deltas.sign(), 0.0).long()


def ramp(speed: float, length: int, start: float = 0.2) -> torch.Tensor:
    """A constant-speed joint motion (1, K, 1) starting one step after `start`."""
    return (start + speed * torch.arange(1, length + 1, dtype=torch.float64)).view(1, length, 1)


def noisy_episode(step: float, noise: float, seed: int, length: int = 600) -> torch.Tensor:
    """(T, 2) joint positions: long pauses and moves at 0.6δ/step, plus iid position noise of std `noise`."""
    generator = torch.Generator().manual_seed(seed)
    velocity = torch.zeros(length, 2, dtype=torch.float64)
    velocity[100:140, 0], velocity[300:330, 0] = 0.6 * step, -0.6 * step
    velocity[200:260, 1], velocity[450:480, 1] = -0.6 * step, 0.6 * step
    clean = 0.1 + velocity.cumsum(0)
    return clean + noise * torch.randn(length, 2, generator=generator, dtype=torch.float64)


def previous_frames(actions: torch.Tensor) -> torch.Tensor:
    """Anchors of a perfectly tracking robot: the state at frame t is the target of frame t - 1."""
    return torch.cat([actions[:1], actions[:-1]])


# Error-feedback labeling.


@pytest.mark.parametrize("speed", [0.3, 0.7, 1.0])
def test_error_feedback_tracks_motion_that_naive_signs_lose(speed):
    """0.3δ/step never leaves the naive deadband (stays put); 0.7δ/step overshoots with naive signs."""
    tokenizer = TernaryActionTokenizer(make_calibration([JOINT]))
    actions = ramp(speed * JOINT, 100)
    anchor = torch.full((1, 1), 0.2, dtype=torch.float64)
    encoded = tokenizer.encode(actions, anchor)
    ours = (encoded.reconstruction - actions).abs().max() / JOINT
    assert ours <= 1.0 + 1e-9

    naive = anchor[:, None] + naive_sign_labels(actions, anchor, 0.5 * JOINT).cumsum(1).double() * JOINT
    naive_error = (naive - actions).abs().max() / JOINT
    if speed == 1.0:
        assert naive_error < 1e-6  # both agree at exactly one step per control step
    else:
        assert naive_error > 25.0  # 100 steps · 0.3δ of drift, either lagging or overshooting
    assert torch.equal(encoded.labels[..., 0] != 0, encoded.labels[..., 0] == 1)  # only forward steps


def test_slow_motion_is_labelled_as_sparse_steps():
    tokenizer = TernaryActionTokenizer(make_calibration([JOINT]))
    actions = ramp(0.3 * JOINT, 100)
    labels = tokenizer.encode(actions, torch.full((1, 1), 0.2, dtype=torch.float64)).labels
    assert labels.sum().item() == 30  # 100 · 0.3δ of motion = 30 unit steps
    naive = naive_sign_labels(actions, torch.full((1, 1), 0.2, dtype=torch.float64), 0.5 * JOINT)
    assert naive.abs().sum().item() == 0  # the literal rule never moves


def test_a_stop_on_an_exact_tie_does_not_flicker():
    """Five steps of 0.9δ stop exactly half-way between two grid points; the labels must settle at 0."""
    tokenizer = TernaryActionTokenizer(make_calibration([JOINT]))
    velocity = torch.zeros(1, 20, 1, dtype=torch.float64)
    velocity[:, :5] = -0.9 * JOINT
    actions = 0.3 + velocity.cumsum(1)
    encoded = tokenizer.encode(actions, torch.full((1, 1), 0.3, dtype=torch.float64))
    assert encoded.labels[0, :4, 0].tolist() == [-1, -1, -1, -1]
    assert (encoded.labels[0, 5:] == 0).all()  # the tie at step 5 is left alone instead of flickering ±1
    assert (encoded.reconstruction - actions).abs().max() <= 0.501 * JOINT


def test_reconstruction_equals_decode_and_labels_are_ternary():
    steps = default_steps(["joint", "cartesian", "gripper"], gripper_step=0.002)
    tokenizer = TernaryActionTokenizer(make_calibration(steps, ["joint", "cartesian", "gripper"]))
    generator = torch.Generator().manual_seed(0)
    step = torch.tensor(steps)
    actions = torch.rand(4, 20, 3, generator=generator) * step * 3 - step  # up to 2δ per step, both signs
    actions = actions.cumsum(1) + torch.tensor([0.1, 0.5, 0.04])
    anchor = torch.tensor([0.1, 0.5, 0.04]).expand(4, 3)
    encoded = tokenizer.encode(actions, anchor)
    assert encoded.labels.dtype == torch.long and encoded.labels.shape == (4, 20, 3)
    assert set(encoded.labels.unique().tolist()) <= {-1, 0, 1}
    assert torch.equal(tokenizer.decode(encoded.labels, anchor), encoded.reconstruction)
    assert torch.equal(classes_to_labels(labels_to_classes(encoded.labels)), encoded.labels)
    assert labels_to_classes(torch.tensor([-1, 0, 1])).tolist() == [0, 1, 2]
    assert torch.allclose(tokenizer.step, torch.tensor(steps))


def test_padded_steps_are_zero_hold_the_reconstruction_and_weigh_one():
    tokenizer = TernaryActionTokenizer(make_calibration([JOINT]))
    actions = ramp(0.8 * JOINT, 20)
    actions[:, 10:] = 50.0  # junk past the episode's end, with a huge speed
    is_pad = torch.zeros(1, 20, dtype=torch.bool)
    is_pad[:, 10:] = True
    encoded = tokenizer.encode(actions, torch.full((1, 1), 0.2, dtype=torch.float64), is_pad)
    assert (encoded.labels[:, 10:] == 0).all() and encoded.labels[:, :10].abs().sum() > 0
    assert (encoded.reconstruction[:, 10:] == encoded.reconstruction[:, 9:10]).all()
    assert (encoded.frame_weights == 1.0).all()


def test_temporal_smoothing_removes_flicker():
    """A target flickering ±0.6δ around a still pose: raw labels flicker, the 3-step average does not."""
    flicker = 0.2 + 0.6 * JOINT * torch.tensor([(-1.0) ** k for k in range(30)], dtype=torch.float64)
    actions, anchor = flicker.view(1, 30, 1), torch.full((1, 1), 0.2, dtype=torch.float64)
    raw = TernaryActionTokenizer(make_calibration([JOINT])).encode(actions, anchor).labels
    smooth = TernaryActionTokenizer(make_calibration([JOINT], smoothing_window=3)).encode(actions, anchor).labels
    assert raw.abs().sum() >= 25
    assert smooth.abs().sum() == 0


def test_delta_mode_encodes_cumulative_deltas_and_decodes_per_step_deltas():
    tokenizer = TernaryActionTokenizer(make_calibration([JOINT, 0.005], delta_actions=True))
    generator = torch.Generator().manual_seed(1)
    deltas = (torch.rand(3, 40, 2, generator=generator) * 2 - 1) * torch.tensor([JOINT, 0.005])  # ≤ δ per step
    encoded = tokenizer.encode(deltas, None)  # no anchor needed
    assert ((encoded.reconstruction - deltas.cumsum(1)).abs() <= torch.tensor([JOINT, 0.005]) * (1 + 1e-5)).all()
    decoded = tokenizer.decode(encoded.labels, None)
    assert torch.allclose(decoded, encoded.labels * torch.tensor([JOINT, 0.005]))
    assert torch.allclose(decoded.cumsum(1), encoded.reconstruction)


# Calibration.


def test_deadband_stays_in_range_and_grows_with_noise():
    deadbands = []
    for noise in (0.0, 0.15 * JOINT, 0.25 * JOINT):
        episodes = [noisy_episode(JOINT, noise, seed) for seed in range(3)]
        calibration = calibrate_ternary_tokenizer(episodes, [previous_frames(e) for e in episodes], ["joint"] * 2)
        deadbands.append(calibration.deadband[0] / JOINT)
        assert all(0.5 * s <= d <= 0.9 * s for s, d in zip(calibration.step, calibration.deadband, strict=True))
    assert deadbands[0] == pytest.approx(0.5)
    assert deadbands[0] < deadbands[1] < deadbands[2]
    assert deadbands[2] == pytest.approx(0.9)


def test_class_weights_are_clipped_and_favour_the_rare_class():
    length = 400
    velocity = torch.zeros(length, 4, dtype=torch.float64)
    velocity[:300, 0] = 0.9 * JOINT  # dim 0: mostly +1, some 0, a rare -1
    velocity[350:360, 0] = -0.9 * JOINT
    velocity[100:160, 1] = -0.9 * JOINT  # dim 1: mostly 0, some -1, never +1
    velocity[:160, 3] = JOINT  # dim 3: +1 40%, 0 35%, -1 25% (one grid step per control step)
    velocity[160:260, 3] = -JOINT
    actions = 0.3 + velocity.cumsum(0)  # dim 2 never moves
    calibration = calibrate_ternary_tokenizer([actions], [previous_frames(actions)], ["joint"] * 4, chunk_size=10)
    weights = torch.tensor(calibration.class_weights)  # (D, 3) for -1 / 0 / +1
    assert ((weights >= 0.5) & (weights <= 2.0)).all()
    assert weights[0, 0] == 2.0 and weights[0, 2] == 0.5  # the rare -1 and the common +1 hit the clip range
    assert weights[0, 0] > weights[0, 1] >= weights[0, 2]
    assert weights[1, 0] > weights[1, 1] and weights[1, 2] == 2.0  # never-seen +1 gets the max
    assert weights[2].tolist() == [2.0, 1.0, 2.0]  # a still dim: only 0 is seen
    assert weights[3, 0] > weights[3, 1] > weights[3, 2] and 0.5 < weights[3].min() < weights[3].max() < 2.0
    assert weights[3].mean().item() == pytest.approx(1.0)  # inside the clip range the mean over classes is 1


def test_speed_spikes_are_down_weighted_and_normal_frames_weigh_one():
    length = 200
    velocity = torch.zeros(length, 2, dtype=torch.float64)
    velocity[:, 0] = 0.7 * JOINT
    velocity[120, 0] = 6.0 * JOINT  # a slip: six grid steps in one control step
    velocity[40:90, 1] = -0.5 * JOINT
    actions = 0.1 + velocity.cumsum(0)
    calibration = calibrate_ternary_tokenizer([actions], [previous_frames(actions)], ["joint"] * 2)
    assert all(limit >= step for limit, step in zip(calibration.speed_limit, calibration.step, strict=True))
    tokenizer = TernaryActionTokenizer(calibration)
    chunk, anchor = actions[110:130][None], actions[109][None]
    weights = tokenizer.encode(chunk, anchor).frame_weights[0]  # (K,)
    spike = 120 - 110
    assert 0.0 < weights[spike] < 0.5
    assert (weights[torch.arange(20) != spike] == 1.0).all()


def test_gripper_step_defaults_to_five_percent_of_its_range():
    length = 100
    gripper = 0.08 * (torch.arange(length, dtype=torch.float64) / (length - 1))  # opens 0 → 0.08
    actions = torch.stack([0.2 + 0.5 * JOINT * torch.arange(length, dtype=torch.float64), gripper, 0 * gripper], 1)
    kinds = ["joint", "gripper", "gripper"]
    calibration = calibrate_ternary_tokenizer([actions], [previous_frames(actions)], kinds)
    assert calibration.step[0] == pytest.approx(JOINT)
    assert calibration.step[1] == pytest.approx(0.05 * 0.08)
    assert calibration.step[2] == pytest.approx(math.radians(1.0))  # a gripper that never moves
    fixed = calibrate_ternary_tokenizer([actions], [previous_frames(actions)], kinds, gripper_step=0.01)
    assert fixed.step[1:] == [0.01, 0.01]


def test_default_steps_use_the_papers_grid():
    steps = default_steps(["joint", "cartesian", "gripper"], gripper_step=0.003)
    assert steps == [pytest.approx(math.radians(1.0)), pytest.approx(0.005), 0.003]
    assert default_steps(["joint"], joint_step_deg=2.0) == [pytest.approx(math.radians(2.0))]
    with pytest.raises(ValueError, match="gripper_step"):
        default_steps(["joint", "gripper"])


def test_calibration_round_trips_through_json_and_encodes_identically():
    episodes = [noisy_episode(JOINT, 0.1 * JOINT, seed) for seed in range(2)]
    calibration = calibrate_ternary_tokenizer(
        episodes, [previous_frames(e) for e in episodes], ["joint", "cartesian"], smoothing_window=3
    )
    loaded = TernaryCalibration.from_dict(json.loads(json.dumps(calibration.to_dict())))
    assert loaded == calibration and loaded.to_dict() == calibration.to_dict()
    assert loaded.action_dim == 2
    # The data's range of absolute targets (the executor's anti-windup bounds for grippers).
    stacked = torch.cat(episodes)
    assert loaded.action_min == pytest.approx(stacked.amin(0).tolist())
    assert loaded.action_max == pytest.approx(stacked.amax(0).tolist())
    old = {key: value for key, value in calibration.to_dict().items() if key not in ("action_min", "action_max")}
    assert TernaryCalibration.from_dict(old).action_min is None  # a checkpoint calibrated before the range
    chunk, anchor = episodes[0][95:115][None].float(), episodes[0][94][None].float()
    before = TernaryActionTokenizer(calibration).encode(chunk, anchor)
    after = TernaryActionTokenizer(loaded).encode(chunk, anchor)
    assert torch.equal(before.labels, after.labels)
    assert torch.equal(before.frame_weights, after.frame_weights)
    assert torch.equal(before.reconstruction, after.reconstruction)


def test_delta_mode_calibration_needs_no_anchor():
    deltas = torch.diff(noisy_episode(0.005, 0.0, 0), dim=0)
    calibration = calibrate_ternary_tokenizer([deltas], None, ["cartesian", "cartesian"], delta_actions=True)
    assert calibration.delta_actions and calibration.step == [0.005, 0.005]
    assert calibration.action_min is None and calibration.action_max is None  # per-step deltas: no target range


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"step": [0.0]}, "step"),
        ({"deadband": [0.1 * JOINT]}, "deadband"),
        ({"deadband": [JOINT]}, "deadband"),
        ({"speed_limit": [JOINT, JOINT]}, "speed_limit"),
        ({"class_weights": [[1.0, 1.0]]}, "class_weights"),
        ({"dim_kinds": ["wrist"]}, "dim_kinds"),
        ({"smoothing_window": 2}, "smoothing_window"),
        ({"action_min": [0.0]}, "go together"),
        ({"action_min": [0.0, 0.0], "action_max": [1.0, 1.0]}, "one entry per action dimension"),
        ({"action_min": [1.0], "action_max": [0.0]}, "action_min"),
        ({"action_min": [float("nan")], "action_max": [0.0]}, "action_min"),
    ],
)
def test_invalid_calibrations_name_the_field(changes, field):
    data = make_calibration([JOINT]).to_dict() | changes
    with pytest.raises(ValueError, match=field):
        TernaryCalibration.from_dict(data)


def test_from_dict_rejects_unknown_and_missing_keys():
    data = make_calibration([JOINT]).to_dict()
    with pytest.raises(ValueError, match=r"unknown keys \['deadzone'\]"):
        TernaryCalibration.from_dict(data | {"deadzone": [0.1]})
    del data["step"]
    with pytest.raises(ValueError, match=r"missing keys \['step'\]"):
        TernaryCalibration.from_dict(data)


# Dimension kinds.


def test_sim_names_give_fourteen_joints_and_two_grippers():
    names = [f"{arm}_joint_{i}" for arm in ("left",) for i in range(1, 8)] + ["left_gripper"]
    names += [f"right_joint_{i}" for i in range(1, 8)] + ["right_gripper"]
    kinds = infer_dim_kinds(names, 16)
    assert kinds.count("joint") == 14 and kinds.count("gripper") == 2
    assert kinds[7] == kinds[15] == "gripper"


def test_cartesian_rotation_and_lerobot_motor_names():
    assert infer_dim_kinds(["x", "y", "z", "roll", "pitch", "yaw", "gripper"], 7) == (
        ["cartesian"] * 3 + ["joint"] * 3 + ["gripper"]
    )
    names = ["ee_x", "eef_pos_y", "tcp_z", "tcp_position", "rot_x", "left_finger", "shoulder_pan.pos", "elbow"]
    assert infer_dim_kinds(names, 8) == ["cartesian"] * 4 + ["joint", "gripper", "joint", "joint"]
    assert infer_dim_kinds(None, 3) == ["joint"] * 3
    assert set(DIM_KINDS) == {"joint", "cartesian", "gripper"}


def test_overrides_win_and_bad_lengths_fail():
    assert infer_dim_kinds(["x", "y"], 2, overrides=["joint", "gripper"]) == ["joint", "gripper"]
    with pytest.raises(ValueError, match=r"D=3.*2 names"):
        infer_dim_kinds(["x", "y"], 3)
    with pytest.raises(ValueError, match=r"`overrides`.*D=2.*got 1"):
        infer_dim_kinds(None, 2, overrides=["joint"])
    with pytest.raises(ValueError, match=r"unknown kinds \['wrist'\]"):
        infer_dim_kinds(None, 1, overrides=["wrist"])
    with pytest.raises(TypeError, match="sequence of names"):
        infer_dim_kinds("x", 1)


# Bad input.


@pytest.fixture
def tokenizer() -> TernaryActionTokenizer:
    return TernaryActionTokenizer(make_calibration([JOINT] * 4))


def test_wrong_width_or_rank_names_actions_and_shapes(tokenizer):
    anchor = torch.zeros(2, 4)
    with pytest.raises(ValueError, match=r"`actions` must have shape \(B, K, D=4\); got shape \(2, 5, 3\)"):
        tokenizer.encode(torch.zeros(2, 5, 3), anchor)
    with pytest.raises(ValueError, match=r"`actions`.*got shape \(5, 4\).*unsqueeze"):
        tokenizer.encode(torch.zeros(5, 4), anchor)
    with pytest.raises(TypeError, match=r"`actions` must be a torch\.Tensor"):
        tokenizer.encode([[0.0] * 4], anchor)


def test_non_finite_actions_are_rejected(tokenizer):
    actions = torch.zeros(2, 5, 4)
    actions[1, 3, 2] = float("nan")
    with pytest.raises(ValueError, match=r"`actions`.*1 NaN/inf.*\(2, 5, 4\)"):
        tokenizer.encode(actions, torch.zeros(2, 4))


def test_anchor_is_required_and_shape_checked_in_absolute_mode(tokenizer):
    with pytest.raises(ValueError, match=r"`anchor` is required.*\(B=2, D=4\).*got None"):
        tokenizer.encode(torch.zeros(2, 5, 4), None)
    with pytest.raises(ValueError, match=r"`anchor` must have shape \(B=2, D=4\); got shape \(2, 3\)"):
        tokenizer.encode(torch.zeros(2, 5, 4), torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"`action_is_pad` must have shape \(B=2, K=5\); got shape \(2, 4\)"):
        tokenizer.encode(torch.zeros(2, 5, 4), torch.zeros(2, 4), torch.zeros(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"`labels` must only contain -1, 0 and \+1"):
        tokenizer.decode(torch.full((1, 2, 4), 2), torch.zeros(1, 4))


def test_calibration_input_errors():
    actions = torch.zeros(10, 2)
    with pytest.raises(ValueError, match=r"`episodes_anchor`.*absolute mode"):
        calibrate_ternary_tokenizer([actions], None, ["joint", "joint"])
    with pytest.raises(ValueError, match=r"`episodes_actions\[0\]` must have shape \(T, D=3\); got shape \(10, 2\)"):
        calibrate_ternary_tokenizer([actions], [actions], ["joint"] * 3)
    with pytest.raises(ValueError, match=r"`episodes_anchor\[0\]` must have the shape"):
        calibrate_ternary_tokenizer([actions], [actions[:5]], ["joint", "joint"])
    with pytest.raises(TypeError, match="TernaryCalibration"):
        TernaryActionTokenizer({"step": [JOINT]})


def test_label_reproduction_pools_the_arm_in_steps_and_leaves_grippers_apart():
    step = torch.tensor([0.01, 0.005, 1.0], dtype=torch.float64)
    kinds = ["joint", "cartesian", "gripper"]
    moved = torch.tensor([1.0, 0.5, 100.0], dtype=torch.float64)  # 100 steps each
    missed = torch.tensor([0.1, 0.05, 90.0], dtype=torch.float64)  # 10 % of each arm dim, 90 % of the gripper
    assert label_reproduction(missed, moved, step, kinds) == pytest.approx(0.9)  # the gripper is left out
    assert label_reproduction(missed[2:], moved[2:], step[2:], ["gripper"]) == pytest.approx(0.1)  # only a gripper
    # In steps, not raw units: a joint in radians weighs as much per step as a position in metres.
    assert label_reproduction(torch.tensor([0.0, 0.5]), torch.tensor([1.0, 0.5]), step[:2], kinds[:2]) == 0.5
    assert label_reproduction(torch.zeros(1), torch.zeros(1), step[:1], ["joint"]) is None  # nothing moved


def test_joint_units_set_the_joint_step_and_are_inferred_from_the_ranges():
    assert default_steps(["joint", "gripper"], gripper_step=2.0, joint_units="degrees") == [1.0, 2.0]
    assert default_steps(["joint"], joint_units="range_100", joint_step_deg=2.0) == [2.0]
    assert default_steps(["joint"])[0] == pytest.approx(math.radians(1.0))
    with pytest.raises(ValueError, match="joint_units"):
        default_steps(["joint"], joint_units="deg")
    radians = [torch.linspace(-3.0, 3.0, 50)[:, None].repeat(1, 2)]
    degrees = [torch.linspace(-30.0, 30.0, 50)[:, None].repeat(1, 2)]
    assert infer_joint_units(radians, ["joint", "gripper"])[0] == "radians"
    assert infer_joint_units(degrees, ["joint", "gripper"])[0] == "degrees"
    assert infer_joint_units(degrees, ["gripper", "gripper"])[0] == "radians"  # no joint: nothing to infer
