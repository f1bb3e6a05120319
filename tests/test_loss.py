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
