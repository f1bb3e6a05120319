"""ParaCAT training loss (paper §Cerebellum "ParaCAT", §Optimization and Regularization).

    L = Σ_kj w · CE(p_kj, LabelSmooth(y_kj, ε)) + λ_H Σ_kj H(p_kj) + λ_T Σ_{k≥2, j} KL(p_kj ‖ sg(p_{k−1,j}))

with p = softmax(o / τ). The class weight w comes from the inverse label frequency of each dimension, clipped to
[0.5, 2] (tokenizer calibration); the per-frame robust weight down-weights speed spikes; padded steps
(``action_is_pad``) are masked out of every term. Sums are normalised by the number of unmasked (k, j) cells
so the loss scale does not depend on K, D or the padding.

The entropy term enters with a plus sign as written in the paper, so λ_H > 0 penalises uncertainty
(sharpens p); pass a negative λ_H for the opposite, maximum-entropy regulariser.

Temporal label smoothing (``label_window`` > 1, a departure from the paper): the error-feedback labels encode a
speed below δ per step as a ±1 / 0 pattern whose phase the inputs do not determine, so a one-hot target is noisy
where it matters (the optimum of the cross-entropy is the pattern's duty cycle anyway). Averaging the one-hot labels
over a centred window along K gives that duty cycle as a soft target at every step; the class weights then weight
each class's share (−Σ_c w_c t_c log p_c, optimum p ∝ w ⊙ t, which the sigma-delta decoder divides out). Window 1
is the paper's loss exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_saivla.tokenizer import classes_to_labels, labels_to_classes, moving_average


@dataclass
class ParaCATLossOutput:
    loss: Tensor
    cross_entropy: Tensor
    entropy: Tensor
    temporal_kl: Tensor
    stats: dict[str, float | Tensor]


def paracat_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    class_weights: Tensor,
    frame_weights: Tensor | None = None,
    action_is_pad: Tensor | None = None,
    temperature: float = 1.0,
    label_smoothing: float = 0.05,
    entropy_weight: float = 1e-3,
    temporal_kl_weight: float = 1e-3,
    label_window: int = 1,
) -> ParaCATLossOutput:
    """Args:
    logits: (B, K, D, 3) ParaCAT logits. labels: (B, K, D) in {-1, 0, +1}.
    class_weights: (D, 3) per-dimension class weights. frame_weights: (B, K) robust weights in (0, 1].
    action_is_pad: (B, K) bool, True on padded steps beyond the episode end.
    label_window: odd window (steps) of the temporal label smoothing; 1 = one-hot labels (paper).
    """
    check_label_window(label_window)
    batch, chunk, dims, _ = logits.shape
    valid = torch.ones(batch, chunk, dtype=torch.bool, device=logits.device)
    if action_is_pad is not None:
        valid = ~action_is_pad.bool()
    cell_mask = valid[..., None].expand(batch, chunk, dims).float()  # (B, K, D)
    cells = cell_mask.sum().clamp_min(1.0)

    log_p = torch.log_softmax(logits.float() / temperature, dim=-1)  # (B, K, D, 3)
    p = log_p.exp()
    classes = labels_to_classes(labels)  # (B, K, D) in {0, 1, 2}
    class_weights = class_weights.to(log_p)  # (D, 3)
    if label_window == 1:
        target = torch.full_like(log_p, label_smoothing / 3.0)
        target.scatter_(-1, classes[..., None], 1.0 - label_smoothing + label_smoothing / 3.0)
        weight = class_weights[torch.arange(dims, device=logits.device)[None, None, :], classes]  # (B, K, D)
        cell_cross_entropy = -(target * log_p).sum(-1) * weight  # (B, K, D)
    else:
        duty = soft_labels(classes, label_window)  # (B, K, D, 3)
        target = (1.0 - label_smoothing) * duty + label_smoothing / 3.0
        cell_cross_entropy = -(class_weights * target * log_p).sum(-1)  # (B, K, D)
    if frame_weights is not None:
        cell_cross_entropy = cell_cross_entropy * frame_weights.to(log_p)[..., None]
    cross_entropy = (cell_cross_entropy * cell_mask).sum() / cells

    entropy = (-(p * log_p).sum(-1) * cell_mask).sum() / cells

    if chunk > 1:
        previous = log_p[:, :-1].detach()  # sg(p_{k-1})
        kl = (p[:, 1:] * (log_p[:, 1:] - previous)).sum(-1)  # (B, K-1, D)
        pair_mask = cell_mask[:, 1:] * cell_mask[:, :-1]
        temporal_kl = (kl * pair_mask).sum() / pair_mask.sum().clamp_min(1.0)
    else:
        temporal_kl = torch.zeros((), device=logits.device)

    loss = cross_entropy + entropy_weight * entropy + temporal_kl_weight * temporal_kl
    if not torch.isfinite(loss):
        raise FloatingPointError(
            f"The ParaCAT loss is not finite (cross-entropy {cross_entropy.item()}, entropy {entropy.item()}, "
            f"temporal KL {temporal_kl.item()}); check the inputs for NaN/inf and lower the learning rate."
        )
    return ParaCATLossOutput(loss, cross_entropy, entropy, temporal_kl, _decoding_stats(logits, labels, cell_mask))


def check_label_window(label_window: int) -> None:
    if not isinstance(label_window, int) or isinstance(label_window, bool) or label_window < 1 or label_window % 2 == 0:
        raise ValueError(
            f"`label_window` must be an odd integer >= 1 (1: one-hot labels, the paper's loss; 5: the duty cycle over "
            f"5 steps); got {label_window!r}."
        )


def soft_labels(classes: Tensor, window: int) -> Tensor:
    """One-hot classes averaged over a centred window of ``window`` steps along K (edges replicated): the duty
    cycle of each class around every step. (B, K, D) class indices → (B, K, D, 3), rows summing to 1."""
    batch, chunk, dims = classes.shape
    one_hot = torch.nn.functional.one_hot(classes, 3).float().reshape(batch, chunk, dims * 3)  # (B, K, D·3)
    return moving_average(one_hot, window).reshape(batch, chunk, dims, 3)


@torch.no_grad()
def _decoding_stats(logits: Tensor, labels: Tensor, cell_mask: Tensor) -> dict[str, float | Tensor]:
    """Decoding statistics of the argmax decisions for logging.

    Scalars (LeRobot's training log averages them): accuracy, recall of moving (±1) and resting (0) labels, and
    the jitter rate (sign flips between consecutive steps) of predictions and of labels. Tensors (ignored by the
    log meters, available to callers): ``confusion_per_dim`` (D, 3, 3) counts [true class, predicted class],
    ``accuracy_per_dim`` (D,) and ``jitter_per_dim`` (D,).
    """
    predicted = classes_to_labels(logits.argmax(-1))  # (B, K, D)
    mask = cell_mask.bool()
    correct = (predicted == labels) & mask
    moving = (labels != 0) & mask
    resting = (labels == 0) & mask
    cells_per_dim = mask.sum((0, 1)).clamp_min(1)  # (D,)
    pair_index = (labels_to_classes(labels) * 3 + labels_to_classes(predicted)).masked_fill(
        ~mask, 9
    )  # (B, K, D); 9 = masked bin
    confusion = torch.stack(
        [torch.bincount(pair_index[..., j].flatten(), minlength=10)[:9] for j in range(labels.shape[-1])]
    ).view(-1, 3, 3)  # (D, 3, 3)
    stats: dict[str, float | Tensor] = {
        "accuracy": float(correct.sum() / mask.sum().clamp_min(1)),
        "moving_recall": float((correct & moving).sum() / moving.sum().clamp_min(1)),
        "resting_recall": float((correct & resting).sum() / resting.sum().clamp_min(1)),
        "accuracy_per_dim": correct.sum((0, 1)) / cells_per_dim,
        "confusion_per_dim": confusion,
    }
    if logits.shape[1] > 1:
        pairs = mask[:, 1:] & mask[:, :-1]  # (B, K-1, D)
        flips = (predicted[:, 1:] * predicted[:, :-1] < 0) & pairs
        label_flips = (labels[:, 1:] * labels[:, :-1] < 0) & pairs
        stats["jitter_rate"] = float(flips.sum() / pairs.sum().clamp_min(1))
        stats["label_jitter_rate"] = float(label_flips.sum() / pairs.sum().clamp_min(1))
        stats["jitter_per_dim"] = flips.sum((0, 1)) / pairs.sum((0, 1)).clamp_min(1)
    return stats
