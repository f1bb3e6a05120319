"""Ternary action tokenizer (paper §Action Labeling (Categorical Deltas); §Cerebellum, ParaCAT).

The ParaCAT head predicts, for each of the K future steps and each of the D action dimensions, one of three
classes {-1, 0, +1}: move one grid step δ down, stay, or move one step up. This module turns a dataset's
action chunk (physical units: radians, metres) into those labels and back.

- Step grid: δθ = 1° for joint angles (rotations such as roll / pitch / yaw are angles too) and δp = 5 mm
  for Cartesian positions (paper defaults); the paper does not give the gripper step, so ours defaults to 5%
  of each gripper dimension's range in the data (1° in radians when that range is 0).
- Labels: the paper quantizes "signs of per-dimension deltas with deadbands". Read literally (the sign of
  each per-step delta), slow motion below the deadband never moves and motion between the deadband and δ
  per step overshoots, so the integrated labels drift away from the demonstration. We label with error
  feedback instead (sigma-delta): the label is the sign of the gap between the demonstrated target and the
  reconstruction integrated so far, with the deadband applied to that gap. For motion of at most δ per step
  the reconstruction stays within δ of the demonstration. A gap must clear the deadband by 0.1% of δ, so an
  exact tie (a gap of δ/2 with the deadband at δ/2) is left alone instead of flickering ±1 under rounding.
- Deadband ("zero band calibrated from small-motion noise"): 3 robust standard deviations (1.4826·MAD) of
  the per-step deltas of still steps (|Δ| < δ), clipped to [δ/2, 0.9·δ].
- Frame weights ("outliers (speed spikes, slips) are down-weighted via per-frame weights from robust
  statistics"): w_k = min(1, min_j limit_j / |Δ_kj|), where Δ_k is the target's per-step delta (the first
  step's from the anchor) and limit_j = median + 3·1.4826·MAD of the moving speeds |Δ_j| (|Δ_j| >= deadband),
  floored at δ_j so motion the grid can track is never down-weighted.
- Class weights: inverse label frequencies per dimension, normalised to mean 1 and clipped (paper: [0.5, 2]).
- Optional mild temporal smoothing before quantization (paper: "to reduce flicker"): a centred moving average.
- Delta mode, for datasets whose actions already are per-step deltas (LIBERO-style): the trajectory is the
  cumulative sum of the deltas, integrated from 0, so no anchor is needed.

Class index c in {0, 1, 2} stands for the label c - 1 in {-1, 0, +1}; logits are ordered the same way.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from lerobot_saivla.utils.validation import check_finite, check_shape

DIM_KINDS: tuple[str, ...] = ("joint", "cartesian", "gripper")
"""Kinds of action dimensions; each kind has its own ternary step δ."""

_MAD_TO_SIGMA = 1.4826  # 1.4826·MAD estimates the standard deviation of a Gaussian
_DEADBAND_NOISE_SIGMAS = 3.0  # deadband = 3 robust sigmas of the small-motion noise
_DEADBAND_MIN_FRACTION = 0.5  # deadband >= δ/2: the labeler then rounds the gap to the nearest grid point
_DEADBAND_MAX_FRACTION = 0.9  # deadband <= 0.9·δ: a full-step gap always triggers a step
# A gap this fraction of δ above the deadband is needed for a step. It breaks exact ties: with deadband = δ/2, a
# gap of exactly δ/2 is equally far from two grid points, and rounding could make the labeler flicker ±1 forever.
_TIE_TOLERANCE = 1e-3
_SPEED_LIMIT_SIGMAS = 3.0  # speed limit = median + 3 robust sigmas of the moving speeds
JOINT_UNITS = ("radians", "degrees", "range_100")
"""Units of joint-angle dimensions: radians (the sim, ALOHA, most research arms), degrees (LeRobot's SO-100 / SO-101
and Koch arms with ``use_degrees=True``), or LeRobot's normalized motor range −100..100 (those arms' default, about
1–1.5° per unit). The joint step δθ is ``joint_step_deg`` degrees in radians, and ``joint_step_deg`` units in the
two others."""
_RADIANS_MAX_SPAN = 2 * math.pi + 0.5  # a joint in radians spans less; one in degrees or −100..100 units more
REPRODUCTION_HORIZON = 20
"""Steps of the windows the labels' reproduction is measured over (the paper's K), whatever the policy's K: the
quantization lag is a few steps δ at any horizon, so a share of the motion is only comparable at one horizon."""
_GRIPPER_RANGE_FRACTION = 0.05  # default gripper step: 5% of the gripper's range in the data (our choice)
_FALLBACK_GRIPPER_STEP = math.radians(1.0)  # gripper step when the data never moves the gripper

_GRIPPER_WORDS = ("gripper", "hand", "finger")
_ROTATION_TOKENS = frozenset({"rot", "rotation", "orientation", "orient", "ori", "quat", "quaternion", "euler"})
_AXIS_TOKENS = frozenset({"x", "y", "z"})
_POSITION_TOKENS = frozenset({"pos", "position", "translation", "trans", "xyz"})
_END_EFFECTOR_TOKENS = frozenset({"ee", "eef", "tcp", "cartesian", "cart", "effector", "endeffector", "tool"})
_COMPACT_AXIS = re.compile(r"^(pos|position|trans|translation|ee|eef|tcp)[xyz]$")


def labels_to_classes(labels: Tensor) -> Tensor:
    """Ternary labels {-1, 0, +1} → class indices {0, 1, 2} (the order of the ParaCAT logits)."""
    return labels.long() + 1


def classes_to_labels(classes: Tensor) -> Tensor:
    """Class indices {0, 1, 2} → ternary labels {-1, 0, +1}."""
    return classes.long() - 1


def _name_kind(name: str) -> str:
    lowered = name.lower()
    if any(word in lowered for word in _GRIPPER_WORDS):
        return "gripper"
    tokens = [token for token in re.split(r"[^a-z0-9]+", lowered) if token]
    if any(token in _ROTATION_TOKENS for token in tokens):
        return "joint"
    if any(token in _AXIS_TOKENS or _COMPACT_AXIS.match(token) for token in tokens):
        return "cartesian"
    # A bare "pos" is LeRobot's motor-position suffix ("shoulder_pan.pos"): Cartesian only next to an
    # end-effector word ("ee_pos", "tcp_position").
    if any(token in _POSITION_TOKENS for token in tokens) and any(token in _END_EFFECTOR_TOKENS for token in tokens):
        return "cartesian"
    return "joint"


def infer_dim_kinds(names: Sequence[str] | None, action_dim: int, overrides: Sequence[str] | None = None) -> list[str]:
    """Kind of every action dimension, from the LeRobot feature names of the action.

    Names containing gripper / hand / finger are grippers; names with an x / y / z token ("ee_x", "x",
    "eef_pos_y", "x.pos") or an end-effector position word ("tcp_pos") are Cartesian; everything else is a
    joint, including rotations (roll / pitch / yaw, "rot_x"), which are angles on the angular grid.

    Args:
        names: one name per action dimension (the dataset's ``features["action"]["names"]``), or None,
            which makes every dimension a joint.
        action_dim: D, the width of the action.
        overrides: explicit kinds from the config; they win over the names.
    """
    if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
        raise ValueError(f"`action_dim` must be a positive int (the action width D); got {action_dim!r}.")
    if isinstance(names, str):
        raise TypeError(f"`names` must be a sequence of names, one per action dimension; got the string {names!r}.")
    if names is not None and len(names) != action_dim:
        raise ValueError(
            f"`names` must have one entry per action dimension (D={action_dim}); got {len(names)} names "
            f"{list(names)}. Pass the names of the action feature, or None to treat every dimension as a joint."
        )
    if overrides is not None:
        kinds = list(overrides)
        if len(kinds) != action_dim:
            raise ValueError(
                f"`overrides` must give one kind per action dimension (D={action_dim}); got {len(kinds)}: {kinds}."
            )
        unknown = sorted({str(kind) for kind in kinds if kind not in DIM_KINDS})
        if unknown:
            raise ValueError(f"`overrides` may only contain {list(DIM_KINDS)}; got unknown kinds {unknown}.")
        return kinds
    if names is None:
        return ["joint"] * action_dim
    return [_name_kind(str(name)) for name in names]


def _check_kinds(dim_kinds: Sequence[str]) -> list[str]:
    kinds = list(dim_kinds)
    if not kinds:
        raise ValueError("`dim_kinds` must list one kind per action dimension; got an empty list.")
    unknown = sorted({str(kind) for kind in kinds if kind not in DIM_KINDS})
    if unknown:
        raise ValueError(
            f"`dim_kinds` may only contain {list(DIM_KINDS)}; got unknown kinds {unknown}. "
            "Use infer_dim_kinds(...) to derive them from the action names."
        )
    return kinds


def check_joint_units(joint_units: str) -> str:
    if joint_units not in JOINT_UNITS:
        raise ValueError(
            f"`joint_units` must be one of {list(JOINT_UNITS)} (the unit of the dataset's joint angles); got "
            f"{joint_units!r}. LeRobot's SO / Koch arms record degrees with use_degrees=True, else −100..100."
        )
    return joint_units


def infer_joint_units(episodes: Sequence[Tensor], dim_kinds: Sequence[str]) -> tuple[str, str]:
    """(units, reason) of the joint-angle dimensions of (T_i, D) episodes: "radians" when every joint spans less
    than 2π + 0.5 and stays within ±(2π + 0.5), else "degrees" (degrees and LeRobot's −100..100 motor range get the
    same step of ``joint_step_deg`` units, so they need not be told apart)."""
    joints = [j for j, kind in enumerate(_check_kinds(dim_kinds)) if kind == "joint"]
    if not joints:
        return "radians", "no joint-angle dimension"
    values = torch.cat([torch.as_tensor(e, dtype=torch.float64)[:, joints] for e in episodes])  # (N, J)
    span = float((values.amax(0) - values.amin(0)).max())
    largest = float(values.abs().max())
    if span > _RADIANS_MAX_SPAN or largest > _RADIANS_MAX_SPAN:
        return "degrees", f"a joint spans {span:.1f} and reaches {largest:.1f} units: more than radians can"
    return "radians", f"every joint spans at most {span:.2f} and stays within ±{largest:.2f}"


def default_steps(
    dim_kinds: Sequence[str],
    joint_step_deg: float = 1.0,
    cartesian_step_mm: float = 5.0,
    *,
    gripper_step: float | Sequence[float] | None = None,
    joint_units: str = "radians",
) -> list[float]:
    """Ternary step δ of every dimension in the data's units: joints in ``joint_units`` (see `JOINT_UNITS`),
    metres for Cartesian dims, grippers in their own unit.

    Args:
        dim_kinds: kind of every dimension (see `DIM_KINDS`).
        joint_step_deg: δθ in degrees (paper: 1°).
        cartesian_step_mm: δp in millimetres (paper: 5 mm).
        gripper_step: δ of the gripper dims in the gripper's own unit: one value for all of them, or one
            value per gripper dimension in order. Required when there is a gripper dimension.
        joint_units: the unit of the joint dimensions' values.
    """
    kinds = _check_kinds(dim_kinds)
    check_joint_units(joint_units)
    if not (joint_step_deg > 0 and math.isfinite(joint_step_deg)):
        raise ValueError(f"`joint_step_deg` must be a finite value > 0 (paper: 1.0); got {joint_step_deg!r}.")
    if not (cartesian_step_mm > 0 and math.isfinite(cartesian_step_mm)):
        raise ValueError(f"`cartesian_step_mm` must be a finite value > 0 (paper: 5.0); got {cartesian_step_mm!r}.")
    n_grippers = kinds.count("gripper")
    if n_grippers and gripper_step is None:
        raise ValueError(
            f"`gripper_step` is required: `dim_kinds` has {n_grippers} gripper dimension(s) and the paper gives no "
            "gripper step. Pass it, or use calibrate_ternary_tokenizer, which derives it from the data."
        )
    if isinstance(gripper_step, int | float):
        gripper_steps = [float(gripper_step)] * n_grippers
    else:
        gripper_steps = [float(step) for step in gripper_step or ()]
    if len(gripper_steps) != n_grippers:
        raise ValueError(
            f"`gripper_step` must be one value or one value per gripper dimension ({n_grippers}); "
            f"got {len(gripper_steps)} values {gripper_steps}."
        )
    if not all(step > 0 and math.isfinite(step) for step in gripper_steps):
        raise ValueError(f"`gripper_step` values must be finite and > 0; got {gripper_steps}.")
    grippers = iter(gripper_steps)
    joint_step = math.radians(joint_step_deg) if joint_units == "radians" else float(joint_step_deg)
    cartesian_step = cartesian_step_mm / 1000.0
    return [
        joint_step if kind == "joint" else cartesian_step if kind == "cartesian" else next(grippers) for kind in kinds
    ]


@dataclass
class TernaryCalibration:
    """Everything the tokenizer needs, as plain JSON-serialisable lists (saved with the checkpoint).

    Args:
        step: δ per dimension, in physical units, > 0.
        deadband: per dimension, in [δ/2, δ): a gap to the reconstruction inside it is labelled 0.
        class_weights: D × 3 loss weights of the classes -1 / 0 / +1.
        speed_limit: per-dimension robust upper bound of |per-step delta|, used for the frame weights.
        dim_kinds: kind of every dimension (see `DIM_KINDS`).
        delta_actions: the dataset's actions already are per-step deltas (LIBERO-style).
        smoothing_window: odd width of the centred moving average applied before quantization (1 = off).
        joint_units: the unit the joint steps were chosen for (`JOINT_UNITS`).
        label_reproduction: share of the demonstrated arm motion the labels' reconstruction reproduces over the
            calibration data's 20-step windows (`REPRODUCTION_HORIZON`), 1 − Σ|reconstruction − target| /
            Σ|target − anchor| in steps δ (`label_reproduction`; None: not measured).
        action_min / action_max: per dimension, the range the data's absolute targets span (the executor's
            anti-windup bounds for grippers; None: delta mode, or calibrated before the range was recorded).
    """

    step: list[float]
    deadband: list[float]
    class_weights: list[list[float]]
    speed_limit: list[float]
    dim_kinds: list[str]
    delta_actions: bool = False
    smoothing_window: int = 1
    joint_units: str = "radians"
    label_reproduction: float | None = None
    action_min: list[float] | None = None
    action_max: list[float] | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def action_dim(self) -> int:
        return len(self.step)

    def validate(self) -> None:
        """Raise a ValueError naming the first inconsistent field."""
        dim = len(self.step)
        if dim == 0:
            raise ValueError("`step` must have one entry per action dimension; got an empty list.")
        for name in ("deadband", "speed_limit", "dim_kinds", "class_weights"):
            if len(getattr(self, name)) != dim:
                raise ValueError(
                    f"`{name}` must have one entry per action dimension (D={dim}, the length of `step`); "
                    f"got {len(getattr(self, name))}."
                )
        _check_kinds(self.dim_kinds)
        check_joint_units(self.joint_units)
        for j, (step, deadband, limit, weights) in enumerate(
            zip(self.step, self.deadband, self.speed_limit, self.class_weights, strict=True)
        ):
            if not (step > 0 and math.isfinite(step)):
                raise ValueError(f"`step[{j}]` must be finite and > 0 (physical units); got {step!r}.")
            if not _DEADBAND_MIN_FRACTION * step <= deadband < step:
                raise ValueError(
                    f"`deadband[{j}]` must lie in [step/2, step) = [{_DEADBAND_MIN_FRACTION * step}, {step}); "
                    f"got {deadband!r}. Recalibrate, or set it between half a step and one step."
                )
            if not (limit > 0 and math.isfinite(limit)):
                raise ValueError(f"`speed_limit[{j}]` must be finite and > 0; got {limit!r}.")
            if len(weights) != 3 or not all(w > 0 and math.isfinite(w) for w in weights):
                raise ValueError(
                    f"`class_weights[{j}]` must hold 3 finite weights > 0 (classes -1, 0, +1); got {weights!r}."
                )
        if not isinstance(self.delta_actions, bool):
            raise ValueError(f"`delta_actions` must be a bool; got {self.delta_actions!r}.")
        if (self.action_min is None) != (self.action_max is None):
            raise ValueError("`action_min` and `action_max` go together: give both (the data's range) or neither.")
        if self.action_min is not None and self.action_max is not None:
            low, high = self.action_min, self.action_max
            if len(low) != dim or len(high) != dim:
                raise ValueError(
                    f"`action_min` / `action_max` must have one entry per action dimension (D={dim}); got "
                    f"{len(low)} / {len(high)}."
                )
            bounded = [math.isfinite(a) and math.isfinite(b) and a <= b for a, b in zip(low, high, strict=True)]
            bad = [j for j, ok in enumerate(bounded) if not ok]
            if bad:
                raise ValueError(
                    f"`action_min` must be finite and <= a finite `action_max` in every dimension; dimensions {bad} "
                    f"are not (min {low}, max {high})."
                )
        window = self.smoothing_window
        if isinstance(window, bool) or not isinstance(window, int) or window < 1 or window % 2 == 0:
            raise ValueError(
                f"`smoothing_window` must be an odd int >= 1 (1 disables smoothing); got {window!r}. "
                "A centred moving average needs an odd width."
            )

    def to_dict(self) -> dict[str, object]:
        return {
            "step": [float(v) for v in self.step],
            "deadband": [float(v) for v in self.deadband],
            "class_weights": [[float(w) for w in row] for row in self.class_weights],
            "speed_limit": [float(v) for v in self.speed_limit],
            "dim_kinds": [str(kind) for kind in self.dim_kinds],
            "delta_actions": bool(self.delta_actions),
            "smoothing_window": int(self.smoothing_window),
            "joint_units": str(self.joint_units),
            "label_reproduction": None if self.label_reproduction is None else float(self.label_reproduction),
            "action_min": None if self.action_min is None else [float(v) for v in self.action_min],
            "action_max": None if self.action_max is None else [float(v) for v in self.action_max],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> TernaryCalibration:
        known = {f.name for f in fields(cls)}
        required = {"step", "deadband", "class_weights", "speed_limit", "dim_kinds"}
        unknown, missing = sorted(set(data) - known), sorted(required - set(data))
        if unknown or missing:
            raise ValueError(
                f"A ternary calibration needs the keys {sorted(required)} (optional: delta_actions, smoothing_window, "
                f"joint_units, label_reproduction, action_min, action_max); got unknown keys {unknown} and missing "
                f"keys {missing}."
            )
        return cls(
            step=[float(v) for v in data["step"]],  # type: ignore[union-attr]
            deadband=[float(v) for v in data["deadband"]],  # type: ignore[union-attr]
            class_weights=[[float(w) for w in row] for row in data["class_weights"]],  # type: ignore[union-attr]
            speed_limit=[float(v) for v in data["speed_limit"]],  # type: ignore[union-attr]
            dim_kinds=[str(kind) for kind in data["dim_kinds"]],  # type: ignore[union-attr]
            delta_actions=data.get("delta_actions", False),  # type: ignore[arg-type]
            smoothing_window=data.get("smoothing_window", 1),  # type: ignore[arg-type]
            joint_units=data.get("joint_units", "radians"),  # type: ignore[arg-type]
            label_reproduction=data.get("label_reproduction"),  # type: ignore[arg-type]
            action_min=None if data.get("action_min") is None else [float(v) for v in data["action_min"]],  # type: ignore[union-attr]
            action_max=None if data.get("action_max") is None else [float(v) for v in data["action_max"]],  # type: ignore[union-attr]
        )


@dataclass
class TernaryLabels:
    """Output of `TernaryActionTokenizer.encode`.

    Args:
        labels: (B, K, D) long in {-1, 0, +1}.
        frame_weights: (B, K) float in (0, 1]; speed spikes get < 1, padded steps 1 (the loss masks them).
        reconstruction: (B, K, D) the integrated targets anchor + cumsum(labels·δ) (from 0 in delta mode).
    """

    labels: Tensor
    frame_weights: Tensor
    reconstruction: Tensor


def moving_average(values: Tensor, window: int) -> Tensor:
    """Centred moving average along K with edge replication. (B, K, D) → (B, K, D)."""
    half = window // 2
    padded = F.pad(values.transpose(1, 2), (half, half), mode="replicate")  # (B, D, K + 2·half)
    return padded.unfold(-1, window, 1).mean(-1).transpose(1, 2)  # (B, K, D)


class TernaryActionTokenizer:
    """Encode action chunks into ternary labels with the error-feedback labeler, and decode them back."""

    def __init__(self, calibration: TernaryCalibration) -> None:
        if not isinstance(calibration, TernaryCalibration):
            raise TypeError(
                f"`calibration` must be a TernaryCalibration; got {type(calibration).__name__}. "
                "Build one with calibrate_ternary_tokenizer(...) or TernaryCalibration.from_dict(...)."
            )
        calibration.validate()
        self.calibration = calibration
        self._step = torch.tensor(calibration.step, dtype=torch.float64)  # (D,)
        self._deadband = torch.tensor(calibration.deadband, dtype=torch.float64)  # (D,)
        self._speed_limit = torch.tensor(calibration.speed_limit, dtype=torch.float64)  # (D,)

    @property
    def action_dim(self) -> int:
        return self.calibration.action_dim

    @property
    def delta_actions(self) -> bool:
        return self.calibration.delta_actions

    @property
    def step(self) -> Tensor:
        """δ per dimension, (D,) float32."""
        return self._step.to(torch.float32)

    @property
    def class_weights(self) -> Tensor:
        """Loss weights of the classes -1 / 0 / +1 per dimension, (D, 3) float32."""
        return torch.tensor(self.calibration.class_weights, dtype=torch.float32)

    def _check_anchor(self, anchor: Tensor | None, batch: int) -> Tensor:
        dim = self.action_dim
        if anchor is None:
            raise ValueError(
                f"`anchor` is required in absolute mode: expected the measured state of shape (B={batch}, D={dim}) "
                "that the chunk's targets are integrated from; got None. Pass the unnormalized observation.state "
                "(or calibrate with delta_actions=True if the actions are per-step deltas)."
            )
        anchor = check_shape(
            "anchor", anchor, f"(B={batch}, D={dim})", (batch, dim), "Pass one measured state per chunk."
        )
        check_finite("anchor", anchor, "Drop or repair those frames first.")
        return anchor

    def encode(self, actions: Tensor, anchor: Tensor | None, action_is_pad: Tensor | None = None) -> TernaryLabels:
        """Label an action chunk with the error-feedback (sigma-delta) labeler.

        r_0 = anchor; for k = 1..K: gap = target_k - r_{k-1}; y_k = sign(gap) if |gap| > deadband else 0;
        r_k = r_{k-1} + y_k·δ. Padded steps are labelled 0 and leave r unchanged. A gap must clear the deadband
        by 0.1% of δ, so that an exact tie (a gap of δ/2 with deadband δ/2) cannot flicker under rounding.

        Args:
            actions: (B, K, D) unnormalized actions: absolute targets, or per-step deltas in delta mode.
            anchor: (B, D) measured state the targets are integrated from (absolute mode; ignored in delta mode).
            action_is_pad: optional (B, K) bool, True where LeRobot padded past the episode's end.
        """
        dim = self.action_dim
        actions = check_shape(
            "actions",
            actions,
            f"(B, K, D={dim})",
            (None, None, dim),
            f"The tokenizer was calibrated for D={dim} unnormalized action dimensions; pass a batched chunk "
            "(add a batch axis with .unsqueeze(0)) or recalibrate for this dataset.",
        )
        check_finite("actions", actions, "Drop or repair those frames first.")
        batch, horizon, _ = actions.shape
        dtype = torch.promote_types(actions.dtype, torch.float32)
        device = actions.device
        actions = actions.to(dtype)
        valid = None
        if action_is_pad is not None:
            action_is_pad = check_shape(
                "action_is_pad",
                action_is_pad,
                f"(B={batch}, K={horizon})",
                (batch, horizon),
                "Pass the batch's `action_is_pad` mask.",
            )
            if action_is_pad.dtype != torch.bool:
                raise TypeError(f"`action_is_pad` must be a bool tensor; got dtype {action_is_pad.dtype}.")
            valid = ~action_is_pad.to(device)  # (B, K)

        if self.delta_actions:
            per_step = actions if valid is None else actions * valid[..., None]  # (B, K, D)
            target = per_step.cumsum(1)  # (B, K, D)
            base = torch.zeros(batch, dim, dtype=dtype, device=device)  # (B, D)
        else:
            base = self._check_anchor(anchor, batch).to(device=device, dtype=dtype)  # (B, D)
            target = actions  # (B, K, D)
            per_step = torch.diff(actions, dim=1, prepend=base[:, None])  # (B, K, D)
        if self.calibration.smoothing_window > 1:
            target = moving_average(target, self.calibration.smoothing_window)

        step = self._step.to(device=device, dtype=dtype)  # (D,)
        threshold = (self._deadband + _TIE_TOLERANCE * self._step).to(device=device, dtype=dtype)  # (D,)
        labels = torch.zeros(batch, horizon, dim, dtype=torch.long, device=device)  # (B, K, D)
        count = torch.zeros(batch, dim, dtype=torch.long, device=device)  # (B, D) integrated labels so far
        for k in range(horizon):
            gap = target[:, k] - (base + count * step)  # (B, D)
            label = torch.where(gap.abs() > threshold, gap.sign(), 0.0).long()  # (B, D)
            if valid is not None:
                label = label * valid[:, k, None]
            labels[:, k] = label
            count = count + label
        reconstruction = base[:, None] + labels.cumsum(1) * step  # (B, K, D)

        speed_limit = self._speed_limit.to(device=device, dtype=dtype)  # (D,)
        weights = (speed_limit / per_step.abs()).amin(-1).clamp(min=torch.finfo(dtype).tiny, max=1.0)  # (B, K)
        if valid is not None:
            weights = torch.where(valid, weights, 1.0)
        return TernaryLabels(labels=labels, frame_weights=weights, reconstruction=reconstruction)

    def decode(self, labels: Tensor, anchor: Tensor | None) -> Tensor:
        """Labels → physical actions. (B, K, D) → (B, K, D).

        Absolute mode: the targets anchor + cumsum(labels·δ). Delta mode: the per-step deltas labels·δ.
        """
        dim = self.action_dim
        labels = check_shape(
            "labels", labels, f"(B, K, D={dim})", (None, None, dim), "Pass batched ternary labels in {-1, 0, +1}."
        )
        if bool(((labels != -1) & (labels != 0) & (labels != 1)).any()):
            raise ValueError(
                "`labels` must only contain -1, 0 and +1; got other values. Convert class indices with "
                "classes_to_labels(...)."
            )
        labels = labels.long()
        if self.delta_actions:
            return labels * self._step.to(device=labels.device, dtype=torch.float32)  # (B, K, D)
        anchor = self._check_anchor(anchor, labels.shape[0])
        dtype = torch.promote_types(anchor.dtype, torch.float32)
        base = anchor.to(device=labels.device, dtype=dtype)  # (B, D)
        return base[:, None] + labels.cumsum(1) * self._step.to(device=labels.device, dtype=dtype)  # (B, K, D)


def _episode_tensor(name: str, value: object, dim: int) -> Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    tensor = check_shape(name, value, f"(T, D={dim})", (None, dim), "Pass one (T, D) tensor per episode.")
    if tensor.shape[0] == 0:
        raise ValueError(f"`{name}` must hold at least one frame; got shape {tuple(tensor.shape)}.")
    check_finite(name, tensor, "Drop or repair those frames first.")
    return tensor.detach().to(device="cpu", dtype=torch.float64)


def _robust_sigma(values: np.ndarray) -> float:
    """1.4826·MAD, the robust standard deviation; 0 for an empty sample."""
    if values.size == 0:
        return 0.0
    return _MAD_TO_SIGMA * float(np.median(np.abs(values - np.median(values))))


def calibrate_ternary_tokenizer(
    episodes_actions: Sequence[Tensor],
    episodes_anchor: Sequence[Tensor] | None,
    dim_kinds: Sequence[str],
    *,
    joint_step_deg: float = 1.0,
    cartesian_step_mm: float = 5.0,
    gripper_step: float | Sequence[float] | None = None,
    delta_actions: bool = False,
    class_weight_min: float = 0.5,
    class_weight_max: float = 2.0,
    chunk_size: int = 20,
    smoothing_window: int = 1,
    joint_units: str = "radians",
) -> TernaryCalibration:
    """Calibrate steps, deadbands, speed limits and class weights from a dataset's episodes, and measure the share
    of the demonstrated motion the labels reproduce (``label_reproduction``).

    Args:
        episodes_actions: one (T_i, D) tensor of unnormalized actions per episode.
        episodes_anchor: one (T_i, D) tensor per episode with the measured state at each frame, the anchor of the
            chunk that starts there (as in training). Not needed (may be None) in delta mode.
        dim_kinds: kind of every dimension (see `infer_dim_kinds`).
        joint_step_deg / cartesian_step_mm: the paper's grid (1°, 5 mm).
        gripper_step: δ of the gripper dims (one value, or one per gripper dimension); None takes 5% of each
            gripper dimension's range in the data (our choice: the paper gives none), or 1° in radians when
            the gripper never moves.
        delta_actions: the actions are per-step deltas (LIBERO-style); the trajectory is their cumulative sum.
        class_weight_min / class_weight_max: clip range of the class weights (paper: [0.5, 2]).
        chunk_size: K; class frequencies are counted over the chunks training sees (one per frame).
        smoothing_window: odd moving-average width before quantization (1 = off).
        joint_units: the unit of the joint dimensions (`JOINT_UNITS`; `infer_joint_units` guesses it).
    """
    kinds = _check_kinds(dim_kinds)
    check_joint_units(joint_units)
    dim = len(kinds)
    if isinstance(episodes_actions, Tensor) or not episodes_actions:
        raise ValueError(
            "`episodes_actions` must be a non-empty sequence of (T_i, D) tensors, one per episode; "
            f"got {type(episodes_actions).__name__}."
        )
    if not 0 < class_weight_min <= class_weight_max:
        raise ValueError(
            f"Class weights need 0 < `class_weight_min` <= `class_weight_max`; got {class_weight_min=} and "
            f"{class_weight_max=}."
        )
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"`chunk_size` must be a positive int (K); got {chunk_size!r}.")
    actions = [_episode_tensor(f"episodes_actions[{i}]", a, dim) for i, a in enumerate(episodes_actions)]
    anchors: list[Tensor | None] = [None] * len(actions)
    if not delta_actions:
        if episodes_anchor is None or len(episodes_anchor) != len(actions):
            raise ValueError(
                f"`episodes_anchor` must give the measured states of each of the {len(actions)} episodes in "
                f"absolute mode; got {'None' if episodes_anchor is None else f'{len(episodes_anchor)} episodes'}. "
                "Pass the unnormalized observation.state per episode, or set delta_actions=True."
            )
        anchors = [_episode_tensor(f"episodes_anchor[{i}]", s, dim) for i, s in enumerate(episodes_anchor)]  # type: ignore[misc]
        for i, (a, s) in enumerate(zip(actions, anchors, strict=True)):
            if s.shape != a.shape:
                raise ValueError(
                    f"`episodes_anchor[{i}]` must have the shape of `episodes_actions[{i}]` {tuple(a.shape)} "
                    f"(one state per frame); got {tuple(s.shape)}."
                )

    trajectories = [a.cumsum(0) if delta_actions else a for a in actions]  # each (T_i, D)
    deltas = torch.cat([a if delta_actions else a.diff(dim=0) for a in actions]).numpy()  # (N, D)
    gripper_steps = gripper_step
    if gripper_steps is None:
        stacked = torch.cat(trajectories)  # (sum T_i, D)
        spans = (stacked.amax(0) - stacked.amin(0)).tolist()  # (D,)
        gripper_steps = [
            _GRIPPER_RANGE_FRACTION * span if span > 0 else _FALLBACK_GRIPPER_STEP
            for span, kind in zip(spans, kinds, strict=True)
            if kind == "gripper"
        ]
    steps = default_steps(kinds, joint_step_deg, cartesian_step_mm, gripper_step=gripper_steps, joint_units=joint_units)

    deadbands, speed_limits = [], []
    for j, step in enumerate(steps):
        speed = np.abs(deltas[:, j])  # (N,)
        noise = _robust_sigma(deltas[speed < step, j])
        deadband = min(
            max(_DEADBAND_NOISE_SIGMAS * noise, _DEADBAND_MIN_FRACTION * step), _DEADBAND_MAX_FRACTION * step
        )
        moving = speed[speed >= deadband]
        limit = float(np.median(moving)) + _SPEED_LIMIT_SIGMAS * _robust_sigma(moving) if moving.size else step
        deadbands.append(deadband)
        speed_limits.append(max(limit, step))

    provisional = TernaryCalibration(
        step=steps,
        deadband=deadbands,
        class_weights=[[1.0, 1.0, 1.0] for _ in range(dim)],
        speed_limit=speed_limits,
        dim_kinds=kinds,
        delta_actions=delta_actions,
        smoothing_window=smoothing_window,
    )
    tokenizer = TernaryActionTokenizer(provisional)
    counts = torch.zeros(dim, 3, dtype=torch.float64)  # (D, 3) label counts of the classes -1 / 0 / +1
    missed = torch.zeros(dim, dtype=torch.float64)  # (D,) Σ|reconstruction − target| over REPRODUCTION_HORIZON windows
    moved = torch.zeros(dim, dtype=torch.float64)  # (D,) Σ|target − anchor|
    for episode, anchor in zip(actions, anchors, strict=True):
        for horizon in sorted({chunk_size, REPRODUCTION_HORIZON}):
            chunks, is_pad = _windows(episode, horizon)  # (T, H, D), (T, H)
            encoded = tokenizer.encode(chunks, anchor, is_pad)
            if horizon == chunk_size:  # the chunks training sees
                for c in range(3):
                    counts[:, c] += ((encoded.labels == c - 1) & ~is_pad[..., None]).sum((0, 1))
            if horizon == REPRODUCTION_HORIZON:
                valid = (~is_pad)[..., None].to(chunks.dtype)  # (T, H, 1)
                target = (chunks * valid).cumsum(1) if delta_actions else chunks  # (T, H, D)
                base = 0.0 if delta_actions else anchor[:, None]  # the window's start: (T, 1, D) or 0
                missed += ((encoded.reconstruction - target).abs() * valid).sum((0, 1))
                moved += ((target - base).abs() * valid).sum((0, 1))
    counts_np = counts.numpy()
    seen = counts_np > 0  # (D, 3)
    inverse = np.where(seen, counts_np.sum(1, keepdims=True) / np.where(seen, counts_np, 1.0), 0.0)  # (D, 3)
    mean_seen = inverse.sum(1, keepdims=True) / seen.sum(1, keepdims=True)  # (D, 1)
    weights = np.clip(np.where(seen, inverse / mean_seen, class_weight_max), class_weight_min, class_weight_max)

    return TernaryCalibration(
        step=steps,
        deadband=deadbands,
        class_weights=weights.tolist(),
        speed_limit=speed_limits,
        dim_kinds=kinds,
        delta_actions=delta_actions,
        smoothing_window=smoothing_window,
        joint_units=joint_units,
        label_reproduction=label_reproduction(missed, moved, torch.tensor(steps, dtype=torch.float64), kinds),
        action_min=None if delta_actions else torch.cat(actions).amin(0).tolist(),
        action_max=None if delta_actions else torch.cat(actions).amax(0).tolist(),
    )


def _windows(episode: Tensor, horizon: int) -> tuple[Tensor, Tensor]:
    """The (T, H, D) windows of H steps that start at each of an episode's T frames, padded past its end as
    LeRobot pads an action chunk (the last frame repeated), and the (T, H) mask of padded steps."""
    length = episode.shape[0]
    index = torch.arange(length)[:, None] + torch.arange(horizon)[None]  # (T, H)
    return episode[index.clamp(max=length - 1)], index >= length


def label_reproduction(missed: Tensor, moved: Tensor, step: Tensor, dim_kinds: Sequence[str]) -> float | None:
    """1 − Σ|reconstruction − target| / Σ|target − anchor| over the arm's dimensions (joints, Cartesian), each
    dimension's sums (D,) counted in its own steps δ so that radians and metres pool fairly; None when the arm never
    moves. Grippers are left out (all dimensions when there is nothing else): their grid rate-limits a jump on
    purpose (5 % of the range per step), which is not a unit error — the sim's expert snaps its hands and its
    grippers reproduce ~80 % (benchmarks/results/robot_units.md)."""
    arm = torch.tensor([kind != "gripper" for kind in dim_kinds])
    if not bool(arm.any()):
        arm = torch.ones_like(arm)
    moved_steps = float((moved / step)[arm].sum())
    return 1.0 - float((missed / step)[arm].sum()) / moved_steps if moved_steps > 0 else None
