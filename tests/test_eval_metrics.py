"""Evaluation metrics on hand-made trajectories with known answers; FLOPs against analytic counts; SR_cn."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from lerobot_saivla.eval.flops import count_flops
from lerobot_saivla.eval.metrics import (
    compute_budget,
    compute_normalized_success,
    forward_rates,
    intervention_rate,
    jerk,
    jitter_rate,
    mean_std,
    success_rate,
)


def test_square_wave_jitters_every_step_and_a_ramp_never():
    t = np.arange(41)
    square = np.where(t % 2 == 0, 0.0, 0.01)[:, None]  # deltas +, -, +, -: a sign flip at every step
    assert jitter_rate(square) == pytest.approx(1.0)
    ramp = (0.01 * t)[:, None]
    assert jitter_rate(ramp) == 0.0
    # Period-4 wave (+, +, -, -): one flip every second step; a second dimension that holds still halves it.
    wave = np.cumsum(np.tile([0.01, 0.01, -0.01, -0.01], 10))[:, None]
    assert jitter_rate(wave) == pytest.approx(19 / 38, abs=1e-9)
    both = np.hstack([wave, np.zeros_like(wave)])
    assert jitter_rate(both) == pytest.approx(19 / 76, abs=1e-9)
    # Noise below the deadband is holding still, not jitter; dims select joints.
    noise = 1e-7 * np.random.default_rng(0).standard_normal((50, 2))
    assert jitter_rate(noise, deadband=1e-6) == 0.0
    assert jitter_rate(np.hstack([square, ramp]), dims=[1]) == 0.0


def test_jerk_of_a_cubic_is_its_constant_third_derivative():
    dt = 0.05
    t = np.arange(60) * dt
    a = 0.7
    cubic = np.stack([a * t**3, -2 * a * t**3], axis=1)  # d³/dt³ = 6a and -12a
    result = jerk(cubic, dt)
    assert result["mean_abs"] == pytest.approx((6 * a + 12 * a) / 2, rel=1e-6)
    assert result["rms"] == pytest.approx(math.sqrt(((6 * a) ** 2 + (12 * a) ** 2) / 2), rel=1e-6)
    assert jerk(np.stack([2 * t**2 + t], axis=1), dt)["mean_abs"] == pytest.approx(0.0, abs=1e-6)  # quadratic


def test_rates_and_statistics():
    assert success_rate([True, False, True, True]) == 0.75
    with pytest.raises(ValueError, match="at least one episode"):
        success_rate([])
    assert intervention_rate([False, True, False, False]) == 0.25
    assert forward_rates(20, 20) == {"f_fwd": 1.0, "f_eff": 20.0}
    stats = mean_std([0.5, 0.7, 0.9])
    assert stats["mean"] == pytest.approx(0.7) and stats["std"] == pytest.approx(0.2) and stats["n"] == 3
    assert mean_std([0.4]) == {"mean": 0.4, "std": 0.0, "n": 1}


def test_compute_budget_and_sr_cn_follow_the_formulas():
    f_fwd, n, brain, cere, fps = 1.0, 5, 2e12, 5e10, 20.0
    budget = compute_budget(f_fwd, n, brain, cere, fps)
    assert budget["C_flops_per_s"] == pytest.approx((f_fwd / n) * brain + f_fwd * cere)  # 4.5e11 FLOP/s
    per_step = cere * f_fwd / fps
    assert budget["C_paper_literal"] == pytest.approx(brain / n + fps * per_step)
    assert compute_normalized_success(0.9, budget["C_flops_per_s"]) == pytest.approx(0.9 / 0.45)
    no_brain = compute_budget(0.2, None, 0.0, 1e9, fps)
    assert no_brain["C_flops_per_s"] == pytest.approx(0.2e9)
    with pytest.raises(ValueError, match="must be > 0"):
        compute_normalized_success(0.5, 0.0)


def test_flops_of_a_linear_layer_and_an_attention_block_match_the_analytic_count():
    linear = nn.Linear(32, 64)
    flops, _ = count_flops(linear, torch.randn(5, 32))
    assert flops == 2 * 5 * 32 * 64
    batch, tokens, width = 2, 7, 32
    attention = nn.MultiheadAttention(width, 4, batch_first=True).eval()  # eval: the fused fast path is bypassed
    x = torch.randn(batch, tokens, width)
    flops, _ = count_flops(lambda: attention(x, x, x, need_weights=False))
    projections = 4 * 2 * batch * tokens * width * width  # q, k, v and output projections
    scores_and_mix = 2 * 2 * batch * tokens * tokens * width  # QKᵀ and AV over all heads
    assert flops == projections + scores_and_mix
    assert torch.backends.mha.get_fastpath_enabled()  # restored afterwards
