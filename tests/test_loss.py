"""ParaCAT loss terms (paper §ParaCAT): class-weighted, label-smoothed CE, entropy, temporal KL, padding mask."""

import math

import pytest
import torch

from lerobot_saivla.loss import paracat_loss


def _one_hot_logits(labels, scale=10.0):
    return torch.nn.functional.one_hot(labels + 1, 3).float() * scale


def test_cross_entropy_with_label_smoothing_matches_the_formula():
    labels = torch.tensor([[[1, 0], [-1, 0]]])  # (B=1, K=2, D=2)
    logits = torch.zeros(1, 2, 2, 3)  # uniform predictions
    out = paracat_loss(logits, labels, class_weights=torch.ones(2, 3), entropy_weight=0, temporal_kl_weight=0)
    assert out.cross_entropy.item() == pytest.approx(math.log(3), rel=1e-5)  # CE of uniform p, any smoothing
    assert out.entropy.item() == pytest.approx(math.log(3), rel=1e-5)
    assert out.temporal_kl.item() == pytest.approx(0.0, abs=1e-7)
    confident = paracat_loss(_one_hot_logits(labels), labels, class_weights=torch.ones(2, 3), label_smoothing=0.05)
    eps = 0.05
    p_true = 1 / (1 + 2 * math.exp(-10))
    p_other = math.exp(-10) / (1 + 2 * math.exp(-10))
    expected = -((1 - eps + eps / 3) * math.log(p_true) + 2 * (eps / 3) * math.log(p_other))
    assert confident.cross_entropy.item() == pytest.approx(expected, rel=1e-4)


def test_class_weights_scale_the_cross_entropy_of_their_class():
    labels = torch.tensor([[[1], [0]]])  # (1, 2, 1)
    logits = torch.zeros(1, 2, 1, 3)
    base = paracat_loss(logits, labels, class_weights=torch.ones(1, 3)).cross_entropy
    heavy = paracat_loss(logits, labels, class_weights=torch.tensor([[1.0, 1.0, 2.0]])).cross_entropy
    assert heavy.item() == pytest.approx(1.5 * base.item(), rel=1e-5)


def test_padded_steps_are_masked_out_of_every_term():
    labels = torch.tensor([[[1], [1], [0]]])
    logits = _one_hot_logits(labels)
    garbage = logits.clone()
    garbage[:, 2] = torch.tensor([50.0, -50.0, 0.0])  # wildly wrong, but padded
    pad = torch.tensor([[False, False, True]])
    clean = paracat_loss(logits[:, :2], labels[:, :2], class_weights=torch.ones(1, 3))
    masked = paracat_loss(garbage, labels, class_weights=torch.ones(1, 3), action_is_pad=pad)
    assert masked.loss.item() == pytest.approx(clean.loss.item(), rel=1e-6)
    assert int(masked.stats["confusion_per_dim"].sum()) == 2


def test_temporal_kl_penalises_changes_between_steps_and_stops_gradient_to_the_previous_step():
    logits = torch.zeros(1, 2, 1, 3, requires_grad=True)
    with torch.no_grad():
        logits[0, 1, 0, 2] = 3.0  # step 2 differs from step 1
    labels = torch.zeros(1, 2, 1, dtype=torch.long)
    out = paracat_loss(logits, labels, class_weights=torch.ones(1, 3), entropy_weight=0.0, temporal_kl_weight=1.0)
    assert out.temporal_kl.item() > 0.1
    out.temporal_kl.backward()
    assert logits.grad[0, 0].abs().sum() == 0  # sg(p_{k-1})
    assert logits.grad[0, 1].abs().sum() > 0


def test_stats_report_jitter_and_recall():
    labels = torch.tensor([[[1], [1], [1], [0]]])
    flipping = _one_hot_logits(torch.tensor([[[1], [-1], [1], [0]]]))
    stats = paracat_loss(flipping, labels, class_weights=torch.ones(1, 3)).stats
    assert stats["jitter_rate"] == pytest.approx(2 / 3)
    assert stats["label_jitter_rate"] == 0.0
    assert stats["moving_recall"] == pytest.approx(2 / 3) and stats["resting_recall"] == 1.0
    assert stats["confusion_per_dim"][0].tolist() == [[0, 0, 0], [0, 1, 0], [1, 0, 2]]


def test_non_finite_loss_raises_instead_of_training_on_nan():
    labels = torch.zeros(1, 2, 1, dtype=torch.long)
    logits = torch.full((1, 2, 1, 3), float("nan"))
    with pytest.raises(FloatingPointError, match="not finite"):
        paracat_loss(logits, labels, class_weights=torch.ones(1, 3))


def _sigma_delta_pattern(duty: float, steps: int) -> torch.Tensor:
    """The error-feedback labels of a ramp at `duty`·δ per step (the tokenizer's rule with deadband δ/2)."""
    labels, count = [], 0
    for k in range(1, steps + 1):
        label = int(duty * k - count > 0.5)
        labels.append(label)
        count += label
    return torch.tensor(labels)


def test_label_window_one_is_the_papers_loss_and_bad_windows_are_refused():
    labels = torch.randint(-1, 2, (2, 6, 3))
    logits = torch.randn(2, 6, 3, 3)
    weights = torch.rand(3, 3) + 0.5
    paper = paracat_loss(logits, labels, class_weights=weights)
    window_one = paracat_loss(logits, labels, class_weights=weights, label_window=1)
    assert window_one.loss.item() == paper.loss.item()
    for bad in (0, 4, -3, 2.0):
        with pytest.raises(ValueError, match="label_window"):
            paracat_loss(logits, labels, class_weights=weights, label_window=bad)


def test_soft_labels_are_the_duty_cycle_of_the_error_feedback_pattern():
    from lerobot_saivla.loss import soft_labels

    pattern = _sigma_delta_pattern(0.4, 40)  # +1 on 40 % of the steps, in a phase no input determines
    classes = (pattern + 1)[None, :, None]  # (B=1, K=40, D=1)
    duty = soft_labels(classes, 5)  # (1, 40, 1, 3)
    assert torch.allclose(duty.sum(-1), torch.ones(1, 40, 1))
    interior = duty[0, 2:-2, 0]  # every 5-step window of a 0.4 duty pattern holds exactly two +1
    assert torch.allclose(interior[:, 2], torch.full((36,), 0.4))
    assert torch.allclose(interior[:, 0], torch.zeros(36))  # never a -1 where the pattern has none
    assert pattern.float().mean().item() == pytest.approx(0.4)


def test_the_soft_target_loss_is_minimal_where_p_is_the_weighted_duty_cycle():
    # The optimum of -Σ_c w_c t_c log p_c is p ∝ w ⊙ t, which the sigma-delta decoder divides the weights out of.
    pattern = _sigma_delta_pattern(0.4, 20)
    labels = pattern[None, :, None]  # (1, K=20, D=1)
    weights = torch.tensor([[2.0, 0.6, 1.5]])
    duty = torch.tensor([0.0, 0.6, 0.4])
    optimum = weights[0] * duty / (weights[0] * duty).sum()
    kwargs = dict(class_weights=weights, label_smoothing=0.0, entropy_weight=0, temporal_kl_weight=0, label_window=5)
    interior = slice(2, 18)
    logits = torch.log(optimum.clamp_min(1e-6)).expand(1, 20, 1, 3).clone().requires_grad_(True)
    paracat_loss(logits, labels, **kwargs).loss.backward()
    assert logits.grad[0, interior].abs().max().item() < 1e-6
    unweighted = duty.expand(1, 20, 1, 3).clamp_min(1e-6).log().clone().requires_grad_(True)
    paracat_loss(unweighted, labels, **kwargs).loss.backward()  # p = t is not the optimum under class weights
    assert unweighted.grad[0, interior].abs().max().item() > 1e-3
