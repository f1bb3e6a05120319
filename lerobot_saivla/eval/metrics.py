"""Rollout metrics of the paper's evaluation protocol, on plain arrays so they apply to any LeRobot policy.

Definitions (Appendix "Evaluation Protocols"):
- jitter rate: per-dimension sign flips of the executed deltas per step. The executed delta of step t is
  a_t - a_{t-1} (a = joint targets); a flip is sign(δ_t) = -sign(δ_{t-1}) ≠ 0 in the same dimension, and deltas
  with |δ| ≤ ``deadband`` count as 0 (holding still is not jitter). Normalised by (T - 2) · D comparisons.
- jerk: the third difference of the joint targets divided by dt³ (rad/s³ for joints), reported as the mean
  absolute value over steps and dimensions and as its RMS.
- intervention rate: fraction of steps where the env's safety layer clamped (an arm joint at its limit, any
  dimension at its speed bound, the workspace guard) or rejected the command. A hand commanded past fully open /
  closed and clipped there is a saturating actuator, not a safety event: counted apart (hand saturation rate).
- f_fwd: Cerebellum (policy) forward passes per second of control; f_eff ≈ K · f_fwd the effective action rate.
- compute budget per second of control, dimensionally consistent:
      C = (f_fwd / N) · FLOPs_brain_once + f_fwd · FLOPs_cere_per_fwd            [FLOP/s]
  next to the paper's literal C_paper = FLOPs_brain_once / N + f · FLOPs_cere_per_step (f = control rate), which
  mixes FLOPs per call with FLOPs per second; SR_cn = SR / C (success per TFLOP/s when C is given in TFLOP/s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def success_rate(successes: Sequence[bool]) -> float:
    if len(successes) == 0:
        raise ValueError("success_rate needs at least one episode.")
    return float(np.mean(np.asarray(successes, dtype=float)))


def executed_deltas(targets: np.ndarray) -> np.ndarray:
    """(T, D) joint targets → (T - 1, D) per-step executed deltas."""
    targets = np.asarray(targets, dtype=np.float64)
    if targets.ndim != 2:
        raise ValueError(f"Expected joint targets shaped (T, D), got {targets.shape}.")
    return np.diff(targets, axis=0)


def jitter_rate(targets: np.ndarray, deadband: float | np.ndarray = 1e-6, dims: Sequence[int] | None = None) -> float:
    """Sign flips of executed deltas per step and dimension (0 = never reverses, 1 = reverses every step)."""
    deltas = executed_deltas(targets)
    if dims is not None:
        deltas = deltas[:, list(dims)]
    if len(deltas) < 2:
        return 0.0
    signs = np.sign(np.where(np.abs(deltas) > deadband, deltas, 0.0))
    flips = (signs[1:] * signs[:-1]) < 0
    return float(flips.mean())


def jerk(targets: np.ndarray, dt: float, dims: Sequence[int] | None = None) -> dict[str, float]:
    """Mean |jerk| and RMS jerk of joint targets sampled every ``dt`` seconds (units of targets per s³)."""
    targets = np.asarray(targets, dtype=np.float64)
    if dims is not None:
        targets = targets[:, list(dims)]
    if len(targets) < 4:
        return {"mean_abs": 0.0, "rms": 0.0}
    third = np.diff(targets, n=3, axis=0) / dt**3
    return {"mean_abs": float(np.abs(third).mean()), "rms": float(np.sqrt((third**2).mean()))}


def intervention_rate(flags: Sequence[bool]) -> float:
    return float(np.mean(np.asarray(flags, dtype=float))) if len(flags) else 0.0


def forward_rates(control_fps: float, steps_per_forward: int) -> dict[str, float]:
    """f_fwd (forwards per second of control) and f_eff ≈ K · f_fwd (actions per second)."""
    f_fwd = control_fps / steps_per_forward
    return {"f_fwd": f_fwd, "f_eff": steps_per_forward * f_fwd}


def compute_budget(
    f_fwd: float, cerebrum_interval: int | None, flops_brain_once: float, flops_cere_per_fwd: float, control_fps: float
) -> dict[str, float]:
    """C in FLOP/s (ours, per second of control) and the paper's literal expression (mixed units).

    ``cerebrum_interval`` None or ``flops_brain_once`` 0: a policy without a separate Cerebrum."""
    brain_rate = f_fwd / cerebrum_interval if cerebrum_interval else 0.0
    ours = brain_rate * flops_brain_once + f_fwd * flops_cere_per_fwd
    per_step = flops_cere_per_fwd * f_fwd / control_fps  # Cerebellum FLOPs per control step
    paper = (flops_brain_once / cerebrum_interval if cerebrum_interval else 0.0) + control_fps * per_step
    return {"C_flops_per_s": ours, "C_paper_literal": paper}


def compute_normalized_success(success: float, budget_flops_per_s: float, unit: float = 1e12) -> float:
    """SR_cn = SR / C, with C in ``unit`` FLOP/s (default TFLOP/s)."""
    if budget_flops_per_s <= 0:
        raise ValueError(f"The compute budget must be > 0 FLOP/s, got {budget_flops_per_s}.")
    return success / (budget_flops_per_s / unit)


def mean_std(values: Sequence[float]) -> dict[str, float]:
    """Mean and sample standard deviation (0 for a single value), NaNs ignored."""
    array = np.asarray([v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))], float)
    if len(array) == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(array.mean()), "std": float(array.std(ddof=1)) if len(array) > 1 else 0.0, "n": len(array)}
