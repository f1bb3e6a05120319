"""Execution policy (paper §Execution Policy): round trip through tokenizer and executor, hysteresis, return to 0,
entropy cap, EMA lag, anchoring, delta mode and input errors."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from lerobot_saivla.executor import ExecutorConfig, TernaryExecutor
from lerobot_saivla.tokenizer import TernaryActionTokenizer, calibrate_ternary_tokenizer, labels_to_classes

KINDS = ["joint", "joint", "cartesian", "gripper", "joint"]
GRIPPER_STEP = 0.002
NO_REANCHOR = math.inf  # the perfect-classifier round trips integrate on the commanded target throughout
PAUSE = 60  # steps of zero motion at the end of a demonstration, enough for the EMA (0.8^60 ≈ 2e-6) to settle


def demonstration(length: int = 360, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A smooth (T + 1, D) trajectory, row 0 the initial state, and the steps δ (D,) from its calibration.

    Every dimension moves at up to δ per step (one of them exactly δ at its peaks), with pauses and reversals,
    and the trajectory ends with `PAUSE` steps of zero motion.
    """
    generator = torch.Generator().manual_seed(seed)
    t = torch.arange(length, dtype=torch.float64)
    step = torch.tensor([math.radians(1.0), math.radians(1.0), 0.005, GRIPPER_STEP, math.radians(1.0)])
    step = step.to(torch.float64)
    phase = 2 * math.pi * torch.rand(2, len(KINDS), generator=generator, dtype=torch.float64)
    period = torch.tensor([70.0, 95.0, 60.0, 120.0, 45.0], dtype=torch.float64)
    gate = (2.0 * torch.sin(2 * math.pi * t[:, None] / 150.0 + phase[0])).clamp(0.0, 1.0)  # pauses, smooth ramps
    speed = torch.sin(2 * math.pi * t[:, None] / period + phase[1]) * gate  # reversals, |speed| <= 1
    speed = speed / speed.abs().amax(0) * torch.tensor([1.0, 0.8, 1.0, 0.9, 0.6], dtype=torch.float64)
    velocity = torch.cat([speed * step, torch.zeros(PAUSE, len(KINDS), dtype=torch.float64)])  # (T, D)
    start = torch.tensor([[0.3, -0.5, 0.4, 0.02, 1.2]], dtype=torch.float64)
    return torch.cat([start, velocity]).cumsum(0), step


def perfect_logits(labels: torch.Tensor) -> torch.Tensor:
    """Logits of a perfect classifier: a large one-hot at the label's class. (B, K, D) → (B, K, D, 3)."""
    return 20.0 * F.one_hot(labels_to_classes(labels), 3).float()


def logits_of(probs: torch.Tensor) -> torch.Tensor:
    """Logits whose softmax at τ = 1 is `probs`."""
    return probs.log()


def flips(decisions: list[float]) -> int:
    return sum(a != b for a, b in itertools.pairwise(decisions))


def entropy(p: list[float]) -> float:
    return -sum(q * math.log(q) for q in p)


# Round trip: demonstration → labels → perfect classifier → executor → targets.


@pytest.fixture(scope="module")
def round_trip():
    trajectory, _ = demonstration()
    actions, states = trajectory[1:], trajectory[:-1]  # a perfectly tracking robot: state_t = target_{t-1}
    calibration = calibrate_ternary_tokenizer([actions], [states], KINDS, gripper_step=GRIPPER_STEP)
    tokenizer = TernaryActionTokenizer(calibration)
    encoded = tokenizer.encode(actions[None], trajectory[:1])  # one chunk: K = the whole demonstration
    return trajectory, tokenizer, encoded


@pytest.mark.parametrize("alpha", [0.0, 0.8])
def test_perfect_classifier_round_trip_tracks_the_demonstration(round_trip, alpha):
    trajectory, tokenizer, encoded = round_trip
    step = tokenizer.step.double()
    assert (encoded.labels[0, -PAUSE // 2 :] == 0).all()  # labels return to 0 during the final pause
    executor = TernaryExecutor(tokenizer.step, ExecutorConfig(ema_alpha=alpha, reanchor_tolerance=NO_REANCHOR))
    executed = executor.rollout_chunk(perfect_logits(encoded.labels), trajectory[:1].float())[0].double()  # (T, D)
    error = (executed - trajectory[1:]).abs() / step  # (T, D) in units of δ

    bound = 2.0 + alpha / (1.0 - alpha)
    assert error.max() <= bound, f"max error {error.amax(0).tolist()} δ exceeds {bound} δ"
    assert (error[-1] <= 2.0).all()  # no final error once the labels are back to 0
    increments = executed.diff(dim=0)[-5:].abs() / step
    assert increments.max() < 1e-3  # the arm is at rest
    if alpha == 0.0:
        assert error.max() <= 1.0 + 1e-4  # the error-feedback labeler keeps within one step
        assert torch.allclose(executed, encoded.reconstruction[0], atol=1e-5)
    else:
        assert error.max() > 2.0  # the EMA's lag is visible while moving (the bound is not vacuous)


def test_chunked_execution_continues_where_the_last_chunk_ended(round_trip):
    """K = 20 chunks fed back-to-back (measured = commanded) reproduce the single-chunk rollout."""
    trajectory, tokenizer, encoded = round_trip
    logits = perfect_logits(encoded.labels)[:, :200]
    config = ExecutorConfig(reanchor_tolerance=NO_REANCHOR, restart_ema=False)
    whole = TernaryExecutor(tokenizer.step, config).rollout_chunk(logits, trajectory[:1].float())
    executor = TernaryExecutor(tokenizer.step, config)
    state, pieces = trajectory[:1].float(), []
    for start in range(0, 200, 20):
        assert executor.needs_chunk
        pieces.append(executor.rollout_chunk(logits[:, start : start + 20], state))
        state = pieces[-1][:, -1]
        assert executor.remaining == 0
    assert torch.allclose(torch.cat(pieces, 1), whole, atol=1e-6)


# EMA.


@pytest.mark.parametrize("alpha", [0.5, 0.8])
def test_ema_lags_constant_speed_by_alpha_over_one_minus_alpha_and_settles(alpha):
    step = torch.tensor([math.radians(1.0)])
    labels = torch.cat([torch.ones(1, 80, 1), torch.zeros(1, 80, 1)], 1).long()
    executor = TernaryExecutor(step, ExecutorConfig(ema_alpha=alpha))
    executed = executor.rollout_chunk(perfect_logits(labels), torch.zeros(1, 1))[0, :, 0].double()  # (T,)
    ideal = labels[0, :, 0].cumsum(0).double() * step.double()  # the labels integrated without EMA
    lag = (ideal - executed) / step.double()
    assert lag[79].item() == pytest.approx(alpha / (1 - alpha), abs=1e-3)
    assert (executed[79] - executed[78]).item() / step.item() == pytest.approx(1.0, abs=1e-4)  # steady speed δ
    assert abs(lag[-1].item()) < 1e-3  # no final error after the labels return to 0
    assert abs((executed[-1] - executed[-2]).item()) / step.item() < 1e-4


@pytest.mark.parametrize("alpha", [0.0, 0.5])
def test_a_spread_reanchoring_never_steps_back_and_joins_the_immediate_one(alpha):
    """A robot 3δ behind its command: re-anchoring at once steps the target back; spread over M steps the target
    keeps moving forward and ends where the immediate re-anchoring (EMA restarted) goes."""
    step, lagging = torch.tensor([0.01]), torch.tensor([[0.07]])
    forward = perfect_logits(torch.ones(1, 20, 1).long())
    paths = {}
    for steps in (0, 3):
        executor = TernaryExecutor(step, ExecutorConfig(ema_alpha=alpha, reanchor_steps=steps))
        first = executor.rollout_chunk(forward[:, :10], torch.zeros(1, 1))
        assert first[0, -1, 0].item() == pytest.approx(0.10 - 0.01 * alpha / (1 - alpha) * (1 - alpha**10), abs=1e-6)
        paths[steps] = torch.cat([first[0, -1:, 0], executor.rollout_chunk(forward, lagging)[0, :, 0]])  # (21,)
    assert paths[0].diff()[0] < 0  # at once: a step back by the lag
    assert (paths[3].diff() > -1e-3 * 0.01).all()  # spread: never backwards (holds while the lag is paid)
    assert paths[3][-1].item() == pytest.approx(paths[0][-1].item(), abs=0.01 * 0.01)
    if alpha == 0.0:
        assert torch.allclose(paths[3][3:], paths[0][3:])  # equal once the M = 3 steps are paid
    with pytest.raises(ValueError, match="reanchor_steps"):
        ExecutorConfig(reanchor_steps=-1)


def test_steps_per_chunk_asks_for_the_next_chunk_after_n_steps_and_rollouts_stay_whole():
    step = torch.tensor([0.01, 0.01])
    logits = torch.zeros(1, 4, 2, 3)
    logits[..., 2] = 5.0  # +1 everywhere
    executor = TernaryExecutor(step, ExecutorConfig(steps_per_chunk=2))
    executor.start_chunk(logits, torch.zeros(1, 2))
    assert executor.remaining == 2 and not executor.needs_chunk
    first = executor.step()
    assert executor.remaining == 1
    executor.step()
    assert executor.needs_chunk  # 2 of the 4 decoded steps executed: decode again
    executor.start_chunk(logits, first)  # the next chunk anchors on the new measured state
    assert executor.remaining == 2
    assert executor.rollout_chunk(logits, first).shape == (1, 4, 2)  # predict_action_chunk's whole chunk
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="steps_per_chunk"):
            ExecutorConfig(steps_per_chunk=bad)


def test_the_ema_restarts_at_every_chunk_unless_told_to_carry_it_over():
    step, alpha = torch.tensor([0.01]), 0.8
    forward = perfect_logits(torch.ones(1, 20, 1).long())
    for restart in (True, False):
        executor = TernaryExecutor(step, ExecutorConfig(ema_alpha=alpha, restart_ema=restart, reanchor_steps=0))
        first = executor.rollout_chunk(forward, torch.zeros(1, 1))
        second = executor.rollout_chunk(forward, first[:, -1])  # the robot tracks its command
        owed = alpha * (1 - alpha**20) * 0.01  # the first chunk's EMA state u at its last step, times α
        expected = (1 - alpha) * 0.01 if restart else owed + (1 - alpha) * 0.01
        assert (second[0, 0, 0] - first[0, -1, 0]).item() == pytest.approx(expected, rel=1e-4)


# Hysteresis, return to 0 and entropy cap.


@pytest.fixture
def executor() -> TernaryExecutor:
    return TernaryExecutor(torch.tensor([math.radians(1.0)]), ExecutorConfig())


def run_decisions(executor: TernaryExecutor, sequence: list[list[float]]) -> list[float]:
    prev, decisions = torch.zeros(1, 1), []
    for p in sequence:
        prev = executor.decide(torch.tensor([[p]]), prev)
        decisions.append(prev.item())
    return decisions


@pytest.mark.parametrize(
    ("strong", "weak", "baseline"),
    [
        # p(+1) - p(0) alternates 0.25 / 0.15: a memoryless threshold rule flips every step.
        ([0.01, 0.37, 0.62], [0.01, 0.42, 0.57], "threshold"),
        # p(+1) - p(0) alternates 0.25 / -0.05: the argmax flips every step.
        ([0.05, 0.35, 0.60], [0.05, 0.50, 0.45], "argmax"),
    ],
)
def test_hysteresis_holds_the_sign_under_oscillating_probabilities(executor, strong, weak, baseline):
    for p in (strong, weak):  # neither the return-to-0 rule nor the entropy cap may fire
        assert p[1] - max(p[0], p[2]) <= executor.config.return_to_zero_margin
        assert entropy(p) < executor.config.entropy_cap
    sequence = [strong, weak] * 20
    if baseline == "threshold":
        reference = [1.0 if p[2] - p[1] > executor.config.hysteresis_up else 0.0 for p in sequence]
    else:
        reference = [float(max(range(3), key=p.__getitem__) - 1) for p in sequence]
    ours = run_decisions(executor, sequence)
    assert flips(reference) == len(sequence) - 1  # the no-hysteresis baseline flips every step
    assert flips(ours) <= 1 and ours[-1] == 1.0  # 0 → +1 once, then held


def test_confident_zero_returns_to_zero_and_the_arm_stops():
    moving, still = [0.05, 0.10, 0.85], [0.05, 0.90, 0.05]
    probs = torch.tensor([moving] * 5 + [still] * 40).view(1, 45, 1, 3)
    step = torch.tensor([math.radians(1.0)])
    outputs = {}
    for margin in (0.2, None):  # None: the paper's hysteresis read literally
        config = ExecutorConfig(temperature=1.0, return_to_zero_margin=margin)
        executor = TernaryExecutor(step, config)
        executed = executor.rollout_chunk(logits_of(probs), torch.zeros(1, 1))[0, :, 0]
        outputs[margin] = (executed.diff() / step).tolist()
        assert executor.decide(probs[:, 0], torch.zeros(1, 1)).item() == 1.0
        assert executor.decide(probs[:, -1], torch.ones(1, 1)).item() == (0.0 if margin is not None else 1.0)
    assert abs(outputs[0.2][-1]) < 1e-3  # the arm comes to rest
    assert outputs[None][-1] == pytest.approx(1.0, abs=1e-3)  # the literal rule keeps moving at full speed


def test_entropy_cap_holds_even_with_a_moving_memory():
    uncertain = torch.tensor([[[0.32, 0.35, 0.33]]])  # entropy ≈ 1.098 nats > 0.9
    assert entropy([0.32, 0.35, 0.33]) > 0.9
    moving = torch.ones(1, 1)
    step = torch.tensor([math.radians(1.0)])
    capped = TernaryExecutor(step, ExecutorConfig())
    assert capped.decide(uncertain, moving).item() == 0.0
    uncapped = TernaryExecutor(step, ExecutorConfig(entropy_cap=None))
    assert uncapped.decide(uncertain, moving).item() == 1.0  # without the cap the hysteresis memory is kept
    confident = torch.tensor([[[0.02, 0.18, 0.80]]])
    assert capped.decide(confident, torch.zeros(1, 1)).item() == 1.0


def test_probabilities_apply_the_temperature(executor):
    logits = torch.tensor([[1.0, 0.0, -1.0]])
    expected = torch.softmax(logits / 0.7, dim=-1)
    assert torch.allclose(executor.probabilities(logits), expected)
    assert executor.probabilities(logits)[0, 0] > torch.softmax(logits, dim=-1)[0, 0]  # τ < 1 sharpens


def test_decide_is_vectorised_over_batch_and_dims():
    executor = TernaryExecutor(torch.full((3,), 0.01), ExecutorConfig())
    probs = torch.tensor(
        [
            [[0.80, 0.15, 0.05], [0.05, 0.15, 0.80], [0.05, 0.90, 0.05]],
            [[0.30, 0.40, 0.30], [0.05, 0.50, 0.45], [0.45, 0.50, 0.05]],
        ]
    )  # (B=2, D=3, 3)
    prev = torch.tensor([[0.0, 0.0, 1.0], [1.0, 1.0, -1.0]])
    # Row 0: -1, +1, return to 0. Row 1: entropy cap (1.09 nats) holds, then hysteresis keeps +1 and -1.
    assert executor.decide(probs, prev).tolist() == [[-1.0, 1.0, 0.0], [0.0, 1.0, -1.0]]


# Anchoring.


def test_arm_targets_restart_on_the_measured_state_and_a_holding_gripper_keeps_its_squeeze():
    step = torch.tensor([0.01, 0.01, 0.002])
    kinds = ["joint", "joint", "gripper"]
    at_once = ExecutorConfig(ema_alpha=0.0, reanchor_steps=0, gripper_reanchor_tolerance=5.0)  # grippers keep 5δ
    executor = TernaryExecutor(step, at_once, dim_kinds=kinds)
    forward = perfect_logits(torch.tensor([[[1, 1, -1]]]).repeat(1, 10, 1))  # arms +δ, gripper closes
    first = executor.rollout_chunk(forward, torch.tensor([[1.0, 2.0, 0.04]]))
    assert torch.allclose(first[0, -1], torch.tensor([1.10, 2.10, 0.02]))
    # The arm lags by 3δ on dim 0 and is blocked 20δ behind on dim 1; an object holds the hand open at 3.5 cm.
    measured = torch.tensor([[1.07, 1.90, 0.035]])
    second = executor.rollout_chunk(forward, measured)
    assert second[0, 0, 0].item() == pytest.approx(1.08)  # restarts from the measured state, as the labels do
    assert second[0, 0, 1].item() == pytest.approx(1.91)
    assert second[0, 0, 2].item() == pytest.approx(0.025 - 0.002)  # clamped to 5δ inside the opening: squeezes
    # A tolerance keeps integrating on the last command inside it and clamps beyond it (no jump to the state).
    lagged = TernaryExecutor(step, replace(at_once, reanchor_tolerance=5.0), dim_kinds=kinds)
    lagged.rollout_chunk(forward, torch.tensor([[1.0, 2.0, 0.04]]))
    second = lagged.rollout_chunk(forward, measured)
    assert second[0, 0, 0].item() == pytest.approx(1.11)  # 3δ behind: continues from the commanded 1.10
    assert second[0, 0, 1].item() == pytest.approx(1.96)  # 20δ behind: clamped to 5δ ahead of 1.90
    with pytest.raises(ValueError, match="dim_kinds"):
        TernaryExecutor(step, ExecutorConfig(), dim_kinds=["joint", "gripper"])
    executor.reset()
    assert executor.needs_chunk
    restarted = executor.rollout_chunk(forward, measured)[0, 0]
    assert torch.allclose(restarted, measured[0] + step * torch.tensor([1, 1, -1]))


def _hold_then_release(config: ExecutorConfig, bounds) -> tuple[torch.Tensor, torch.Tensor]:
    """A hand closing on an object, holding it for 3 chunks and releasing it, with the chunks a trained head
    predicts from the measured opening (the sim's numbers: δ 2 mm, the object holds the hand at 19.7 mm, the
    demonstrated "closed" command is 0): labels anchored on the measured opening first step down to "closed", then
    the release ramps up past the object's width (as R1 predicted it at the target: 7 steps down, then an expected
    ~0.6 up over the other 13, executed as 9 steps up). Returns the hold chunks' targets and the release chunk's."""
    step, width = torch.tensor([GRIPPER_STEP]), 0.0197
    executor = TernaryExecutor(step, config, dim_kinds=["gripper"], target_bounds=bounds)
    executor.rollout_chunk(perfect_logits(-torch.ones(1, 20, 1, dtype=torch.long)), torch.tensor([[0.04]]))  # closes
    hold = perfect_logits(torch.tensor([[-1] * 10 + [0] * 10]).unsqueeze(-1))  # 19.7 mm down to 0, then hold
    holding = torch.cat([executor.rollout_chunk(hold, torch.tensor([[width]])) for _ in range(3)], dim=1)
    release = perfect_logits(torch.tensor([[-1] * 7 + [1] * 9 + [0] * 4]).unsqueeze(-1))
    return holding[0, :, 0], executor.rollout_chunk(release, torch.tensor([[width]]))[0, :, 0]


def test_a_holding_hand_does_not_wind_up_and_the_demonstrated_release_opens_it():
    """The defect `experiments/set_down.py` measured (R1 never let go on move_by_distance): keeping 5δ of the squeeze
    on top of labels that already step down from the measured opening winds the target ~10 mm below "closed", and
    the release then ends below the object's width. Re-anchoring the gripper on the measured opening as the labels
    do (tolerance 0, paid over the chunk's first steps, so the squeeze holds) and the data's range as anti-windup
    bounds open it."""
    width = 0.0197
    bounds = (torch.tensor([0.0]), torch.tensor([0.04]))
    at_rest = ExecutorConfig(ema_alpha=0.0, decoding="hysteresis")
    old_holding, old_release = _hold_then_release(replace(at_rest, gripper_reanchor_tolerance=5.0), None)
    assert old_holding.min() < -0.008  # wound up ~10 mm below anything the hand can do
    assert old_release[-1] < width  # the hand never opens
    for bounded in (bounds, None):
        holding, release = _hold_then_release(replace(at_rest, gripper_reanchor_tolerance=0.0), bounded)
        assert holding.max() < 0.004  # still squeezing (target at most 2δ above "closed") throughout the hold
        assert release[-1] > width + GRIPPER_STEP  # opens past the object's width by the chunk's end
        if bounded is not None:
            assert holding.min() >= 0.0 and release.min() >= 0.0  # never below the data's range
    clamped_holding, _ = _hold_then_release(replace(at_rest, gripper_reanchor_tolerance=5.0), bounds)
    assert clamped_holding.min() >= 0.0  # the bounds alone stop the wind-up of the old tolerance
    assert ExecutorConfig().gripper_reanchor_tolerance == 0.0


def test_target_bounds_clamp_only_the_bounded_dimensions_and_bad_bounds_are_refused():
    step = torch.tensor([0.01, 0.002])
    bounds = (torch.tensor([-math.inf, 0.0]), torch.tensor([math.inf, 0.04]))
    executor = TernaryExecutor(step, ExecutorConfig(ema_alpha=0.0), dim_kinds=["joint", "gripper"],
                               target_bounds=bounds)  # fmt: skip
    targets = executor.rollout_chunk(
        perfect_logits(-torch.ones(1, 20, 2, dtype=torch.long)), torch.tensor([[0.0, 0.01]])
    )
    assert torch.allclose(targets[0, :, 0], -0.01 * torch.arange(1, 21))  # unbounded: integrates freely
    assert targets[0, :, 1].min().item() == 0.0 and targets[0, 4, 1].item() == pytest.approx(0.0)
    for bad, match in (((torch.tensor([0.0]), torch.tensor([1.0])), "D=2"),
                       ((torch.tensor([0.0, 0.05]), torch.tensor([1.0, 0.04])), "low <= high"),
                       ((torch.tensor([0.0, float("nan")]), torch.tensor([1.0, 0.04])), "NaN"),
                       (torch.tensor([0.0, 1.0]), "pair")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            TernaryExecutor(step, ExecutorConfig(), dim_kinds=["joint", "gripper"], target_bounds=bad)


# Delta mode.


@pytest.mark.parametrize("alpha", [0.0, 0.8])
def test_delta_mode_round_trip_tracks_the_cumulative_deltas(alpha):
    trajectory, _ = demonstration(seed=1)
    deltas = trajectory.diff(dim=0)  # (T, D) per-step deltas, LIBERO-style
    calibration = calibrate_ternary_tokenizer([deltas], None, KINDS, gripper_step=GRIPPER_STEP, delta_actions=True)
    tokenizer = TernaryActionTokenizer(calibration)
    encoded = tokenizer.encode(deltas[None], None)
    decoded = tokenizer.decode(encoded.labels, None)
    assert torch.allclose(decoded, encoded.labels * tokenizer.step)
    executor = TernaryExecutor(tokenizer.step, ExecutorConfig(ema_alpha=alpha, delta_actions=True))
    executed = executor.rollout_chunk(perfect_logits(encoded.labels), None)[0].double()  # (T, D) deltas
    error = (executed.cumsum(0) - deltas.cumsum(0)).abs() / tokenizer.step.double()
    assert error.max() <= 2.0 + alpha / (1.0 - alpha)
    assert (error[-1] <= 2.0).all()


# Errors.


def test_step_without_a_chunk_or_past_its_end_raises():
    executor = TernaryExecutor(torch.tensor([0.01]), ExecutorConfig())
    with pytest.raises(RuntimeError, match="start_chunk"):
        executor.step()
    executor.start_chunk(torch.zeros(1, 2, 1, 3), torch.zeros(1, 1))
    assert executor.remaining == 2 and not executor.needs_chunk
    executor.step()
    executor.step()
    with pytest.raises(RuntimeError, match="all executed"):
        executor.step()


def test_bad_chunk_inputs_name_the_argument_and_shapes():
    executor = TernaryExecutor(torch.full((4,), 0.01), ExecutorConfig())
    with pytest.raises(ValueError, match=r"`logits` must have shape \(B, K, D=4, 3\); got shape \(2, 5, 3, 3\)"):
        executor.start_chunk(torch.zeros(2, 5, 3, 3), torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"`measured_state`.*required in absolute mode"):
        executor.start_chunk(torch.zeros(2, 5, 4, 3), None)
    with pytest.raises(ValueError, match=r"`measured_state` must have shape \(B=2, D=4\); got shape \(2, 3\)"):
        executor.start_chunk(torch.zeros(2, 5, 4, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="`logits` must be finite"):
        executor.start_chunk(torch.full((2, 5, 4, 3), float("nan")), torch.zeros(2, 4))
    executor.start_chunk(torch.zeros(2, 5, 4, 3), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="call reset"):
        executor.start_chunk(torch.zeros(3, 5, 4, 3), torch.zeros(3, 4))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("temperature", 0.0),
        ("hysteresis_up", 1.0),
        ("hysteresis_down", -0.1),
        ("return_to_zero_margin", 1.5),
        ("ema_alpha", 1.0),
        ("entropy_cap", 1.2),
        ("reanchor_tolerance", -1.0),
        ("gripper_reanchor_tolerance", float("nan")),
        ("restart_ema", "yes"),
        ("decoding", "argmax"),
    ],
)
def test_invalid_executor_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ExecutorConfig(**{field: value})


# Sigma-delta decoding.


def duty_cycle_logits(fractions: list[float], steps: int) -> torch.Tensor:
    """(1, K, D, 3) logits of a head that predicts p(+1) = f, p(0) = 1 − f for a motion of f·δ per step (f < 0:
    the same downwards): the duty cycle of the labels' sigma-delta pattern, at every step (τ = 1)."""
    f = torch.tensor(fractions, dtype=torch.float64)
    probs = torch.stack([(-f).clamp_min(0.0), 1.0 - f.abs(), f.clamp_min(0.0)], -1).clamp_min(1e-6)  # (D, 3)
    return logits_of(probs / probs.sum(-1, keepdim=True)).float()[None, None].expand(1, steps, -1, -1)


def test_sigma_delta_executes_the_predicted_speed_where_hysteresis_rests():
    """A phase-blind head predicts the duty cycle of slow motion; hysteresis reads every f < 1/2 as rest, the
    sigma-delta decoder moves f·δ per step on average, with ternary decisions and no sign flips."""
    fractions = [0.3, -0.45, 0.1, 0.0, 0.8]
    steps = 40
    logits = duty_cycle_logits(fractions, steps)
    step = torch.tensor([math.radians(1.0), math.radians(1.0), 0.005, GRIPPER_STEP, math.radians(1.0)])
    start = torch.zeros(1, len(fractions))
    settings = {"temperature": 1.0, "ema_alpha": 0.0, "entropy_cap": None}
    hysteresis = TernaryExecutor(step, ExecutorConfig(**settings)).rollout_chunk(logits, start)[0]  # (K, D)
    sigma_delta = TernaryExecutor(step, ExecutorConfig(**settings, decoding="sigma_delta"))
    executed = sigma_delta.rollout_chunk(logits, start)[0]  # (K, D)

    travelled = executed[-1] / step  # (D,) in steps δ
    expected = torch.tensor(fractions) * steps
    assert (travelled - expected).abs().max() <= 1.0 + 1e-4, f"{travelled.tolist()} vs {expected.tolist()}"
    decisions = torch.cat([executed[:1], executed.diff(dim=0)]) / step  # (K, D)
    assert torch.allclose(decisions, decisions.round(), atol=1e-4)  # every step is -1, 0 or +1 of δ
    assert set(decisions.round().unique().tolist()) <= {-1.0, 0.0, 1.0}
    assert ((decisions.round() * torch.tensor(fractions).sign()) >= 0).all()  # never against the motion
    # Hysteresis: only the fast dimension (f = 0.8 > 1/2) moves at all.
    assert hysteresis[-1, :4].abs().max() == 0.0
    assert hysteresis[-1, 4] / step[4] == pytest.approx(steps, abs=1e-3)


@pytest.mark.parametrize("alpha", [0.0, 0.8])
def test_sigma_delta_decodes_a_perfect_classifier_exactly(round_trip, alpha):
    """One-hot probabilities: the expected decision is the label and the residual stays below 1/2, so the
    sigma-delta decoder executes the labels themselves, like hysteresis."""
    trajectory, tokenizer, encoded = round_trip
    logits = perfect_logits(encoded.labels)
    config = ExecutorConfig(ema_alpha=alpha, reanchor_tolerance=NO_REANCHOR)
    hysteresis = TernaryExecutor(tokenizer.step, config).rollout_chunk(logits, trajectory[:1].float())
    sigma_delta = TernaryExecutor(tokenizer.step, replace(config, decoding="sigma_delta"))
    assert torch.allclose(sigma_delta.rollout_chunk(logits, trajectory[:1].float()), hysteresis, atol=1e-6)


def test_sigma_delta_holds_uncertain_steps_and_restarts_its_residual_every_chunk():
    step = torch.tensor([math.radians(1.0)])
    config = ExecutorConfig(temperature=1.0, ema_alpha=0.0, decoding="sigma_delta", entropy_cap=0.9)
    executor = TernaryExecutor(step, config)
    uniform = torch.zeros(1, 10, 1, 3)  # p = 1/3 each: entropy ln 3 > cap
    assert executor.rollout_chunk(uniform, torch.zeros(1, 1)).abs().max() == 0.0
    # f = 0.4: the residual reaches 0.4 after one step, 0.8 → +1 after two. A new chunk forgets the 0.4 left over
    # from an odd-length chunk, so three one-step chunks never move, and one three-step chunk moves once.
    slow = duty_cycle_logits([0.4], 3)
    executor = TernaryExecutor(step, replace(config, entropy_cap=None))
    state = torch.zeros(1, 1)
    for _ in range(3):
        state = executor.rollout_chunk(slow[:, :1], state)[:, -1]
    assert state.abs().max() == 0.0
    executor.reset()
    assert executor.rollout_chunk(slow, torch.zeros(1, 1))[0, :, 0].div(step).round().tolist() == [0.0, 1.0, 1.0]


def test_sigma_delta_divides_out_the_loss_class_weights():
    """The weighted cross-entropy's optimum is p ∝ w ⊙ frequency: with up-weighted moving classes a head reports a
    30 % duty cycle as p(+1) ≈ 0.5. Given the weights the decoder executes the 30 %; without them it overshoots."""
    step = torch.tensor([math.radians(1.0)])
    weights = torch.tensor([[2.0, 0.8, 2.0]])  # (D, 3): moving classes up-weighted, as calibrated from the data
    frequencies = torch.tensor([0.0, 0.7, 0.3])
    probs = frequencies * weights[0] / (frequencies * weights[0]).sum()  # p(+1) = 0.6 / 1.16 ≈ 0.52
    logits = logits_of(probs.clamp_min(1e-6))[None, None, None].expand(1, 50, 1, 3)
    config = ExecutorConfig(temperature=1.0, ema_alpha=0.0, entropy_cap=None, decoding="sigma_delta")
    weighted = TernaryExecutor(step, config, class_weights=weights).rollout_chunk(logits, torch.zeros(1, 1))
    raw = TernaryExecutor(step, config).rollout_chunk(logits, torch.zeros(1, 1))
    assert weighted[0, -1, 0] / step[0] == pytest.approx(0.3 * 50, abs=1.0)
    assert raw[0, -1, 0] / step[0] == pytest.approx(float(probs[2] - probs[0]) * 50, abs=1.0)  # ≈ 26 of 15
    with pytest.raises(ValueError, match="class_weights"):
        TernaryExecutor(step, config, class_weights=torch.ones(2, 3))
    with pytest.raises(ValueError, match="> 0"):
        TernaryExecutor(step, config, class_weights=torch.tensor([[1.0, 0.0, 1.0]]))


@pytest.mark.parametrize("decoding", ["hysteresis", "sigma_delta"])
def test_given_decisions_replace_the_decoded_ones_and_pass_through_the_ema(decoding):
    """RL exploration plays sampled decisions through the executor: `step(decision)` ignores the chunk's
    probabilities for that step (here they say "rest") and applies the EMA and integration to the given one."""
    step = torch.tensor([math.radians(1.0), 0.005])
    executor = TernaryExecutor(step, ExecutorConfig(ema_alpha=0.5, decoding=decoding))
    rest = perfect_logits(torch.zeros(1, 4, 2).long())  # confident "0" on every step and dimension
    executor.start_chunk(rest, torch.zeros(1, 2))
    given = torch.tensor([[1, -1], [1, -1], [0, 0], [-1, 1]])
    executed = torch.stack([executor.step(given[k : k + 1]) for k in range(4)])[:, 0].double()  # (4, 2)
    ema, target, expected = torch.zeros(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64), []
    for decision in given.double():
        ema = 0.5 * ema + 0.5 * decision * step.double()
        target = target + ema
        expected.append(target.clone())
    torch.testing.assert_close(executed, torch.stack(expected), rtol=0, atol=1e-6)
    executor.start_chunk(rest, torch.zeros(1, 2))
    with pytest.raises(ValueError, match=r"decision"):
        executor.step(torch.zeros(2, 2))  # a batch of 2 for an episode of 1
