"""experiments/ternary_oracle.py's phase-blind head: what a head that knows a motion's speed but not its labels'
sigma-delta phase predicts, and what each decoder makes of it."""

import math

import torch

from experiments import ternary_oracle
from lerobot_saivla.executor import ExecutorConfig, TernaryExecutor


def test_the_phase_blind_head_predicts_the_weighted_duty_cycle_and_only_sigma_delta_executes_it():
    # One dimension moving at 0.4 δ per step for 40 steps: labels +1 on 2 steps of every 5.
    labels = torch.tensor([1, 0, 1, 0, 0] * 8)[None, :, None]  # (B, K, D) = (1, 40, 1)
    weights = torch.tensor([[1.5, 0.6, 1.5]])  # (D, 3) loss class weights
    temperature = 0.7
    logits = ternary_oracle.phase_blind_logits(labels, temperature, weights, window=5)
    assert logits.shape == (1, 40, 1, 3) and torch.isfinite(logits).all()
    probs = torch.softmax(logits / temperature, -1)[0, 10, 0]  # an interior step: the window holds one period
    frequencies = torch.tensor([ternary_oracle.PHASE_BLIND_FLOOR, 0.6, 0.4])
    expected = frequencies * weights[0] / (frequencies * weights[0]).sum()
    assert torch.allclose(probs, expected, atol=1e-4)

    step = torch.tensor([math.radians(1.0)])
    start = torch.zeros(1, 1)
    settings = {"temperature": temperature, "ema_alpha": 0.0}
    hysteresis = TernaryExecutor(step, ExecutorConfig(**settings), class_weights=weights)
    sigma_delta = TernaryExecutor(step, ExecutorConfig(**settings, decoding="sigma_delta"), class_weights=weights)
    demonstrated = labels.sum().item()  # 16 steps δ
    # Hysteresis is bang-bang on a duty cycle: the weighted p(+1) ≈ 0.62 beats p(0) ≈ 0.37, so it moves δ on
    # every step (an unweighted 0.4 would have been read as rest: tests/test_executor.py).
    assert hysteresis.rollout_chunk(logits, start)[0, -1, 0] / step[0] > 2.0 * demonstrated
    travelled = sigma_delta.rollout_chunk(logits, start)[0, -1, 0] / step[0]
    assert abs(travelled - demonstrated) <= 1.5  # the duty cycle, minus the floor's share
