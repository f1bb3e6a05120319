"""Execution policy of the ternary ParaCAT head (paper §Cerebellum (ParaCAT), §Execution Policy and Scheduling).

One Cerebellum forward yields logits for K steps × D dimensions; the executor plays them back step by step
without re-forwarding (execute-and-reuse) and turns the per-step class probabilities into smooth targets:

- temperature: p = softmax(o / τ), with the inference τ at the end of the paper's 1.5 → 0.7 anneal;
- hysteresis (paper): Δ̂_t = +1 if p(+1) - p(0) > θ↑, -1 if p(-1) - p(0) > θ↓, else Δ̂_{t-1};
- return to 0 (our departure): the paper's rule read literally never leaves ±1 once it moved, so an arm that
  started moving would never stop; we output 0 when p(0) - max(p(+1), p(-1)) > return_to_zero_margin;
- entropy cap (paper: Hmax = 0.9 nats; ln 3 ≈ 1.10 is the maximum for 3 classes): the paper calls a step with a
  higher entropy uncertain without saying what to do; our executor holds (Δ̂ = 0 for that dimension and
  step) rather than trusting the hysteresis memory;
- EMA (paper): u_t = α·u_{t-1} + (1 - α)·Δ̂_t ⊙ δ. It lags a constant-speed motion by α/(1-α)·δ (4δ at
  α = 0.8) and leaves no final error once the decisions return to 0;
- integration: absolute targets x_t = x_{t-1} + u_t (delta mode returns u_t, the per-step delta).

Decoding (``decoding``): "hysteresis" is the paper's rule above. "sigma_delta" (our departure) demodulates
instead: the labels are sigma-delta encoded (`tokenizer.py`: a motion of a fraction f of δ per step is a pattern
of ±1 and 0 whose mean is f), and a trained head cannot know the pattern's phase, so it predicts the duty cycle,
p(+1) ≈ f. Hysteresis and argmax are bang-bang on such probabilities: a dimension rests or moves a full δ every
step depending on whether p(+1) beats p(0), so every speed between 0 and δ per step is executed as one of the two
(which one depends on the class weights, below). The sigma-delta decoder keeps the expected decision e_t = p(+1) −
p(−1) and re-modulates it with error feedback: r_t = r_{t−1} + e_t, Δ̂_t = +1 if r_t ≥ ½, −1 if r_t ≤ −½, else 0,
and r_t −= Δ̂_t. The decisions stay ternary and deterministic, their mean is the predicted speed, and a sign flip
needs the expectation itself to flip (the anti-flicker that hysteresis buys). The entropy cap still holds
uncertain steps (e_t = 0); θ↑ / θ↓ and the return-to-0 margin are not used (under low ROI confidence only the
conservative τ and EMA apply). The residual r restarts at every chunk in absolute mode (the new chunk's labels
start from the measured state). A head trained with the loss's class weights w (`loss.py`) predicts p ∝ w ⊙ (the
label frequencies), which overstates motion wherever moving classes are up-weighted; given the weights, the
decoder divides them out (q ∝ p / w) before taking e_t. (Label smoothing ε leaves e_t scaled by 1 − ε; the
re-anchoring on the measured state absorbs that 5 %.)

Anchoring (DESIGN.md): the labels are anchored on the measured state (`TernaryActionTokenizer.encode`), so a
chunk's decisions say how to move from where the robot is. At every chunk the executor therefore brings each
dimension's target back to within ``reanchor_tolerance``·δ of the measured state (a clamp, not a reset), and
integrates from there. Arm joints use 0 by default: the target restarts on the measured state, as the labels do;
integrating on the last command instead adds the tracking lag twice (the labels already catch it up), which the
ternary oracle measures as the largest loss of the interface (`experiments/ternary_oracle.py`). Grippers use 0 too
(``gripper_reanchor_tolerance``): a closed hand holding an object stays open by the object's width, and the labels
of every chunk of a grasp step down from that width to the "closed" command again; keeping part of the squeeze on
top (the earlier 5δ) counted it twice and wound the target up (below). Paid over ``reanchor_steps`` steps, the
re-anchoring and those labels cancel, so the squeeze holds; re-anchored at once (``reanchor_steps`` 0) it would
let go for a moment at every chunk. The EMA's debt
(the α/(1-α)·u it would still execute) is cancelled too (``restart_ema``): it is in the new chunk's labels, which
start from the measured state; carried over, it would be executed twice. Rather than stepping the target back at
once, both corrections are paid over the chunk's first ``reanchor_steps`` steps, so target and speed stay
continuous.

Anti-windup (our departure): R1 (docs/experiments.md) carried the object onto its target and never let go
(`experiments/set_down.py`): with 5δ of the squeeze kept on top of the labels' steps down to "closed", a holding
hand's target sat ~10 mm below the fully closed command, and the release it predicted (a ramp from "closed" past the
object's width) ended below the width. Besides re-anchoring grippers as the labels do, ``target_bounds`` clamps the
integrated targets of the bounded dimensions after every step (the policy passes the grippers' range in the
training data), so extra "close" steps cannot wind a target beyond what the hand can do.

Decision memory Δ̂, EMA state u and the commanded target persist across chunks within an episode; call
`reset` between episodes. Class index c in {0, 1, 2} is the decision c - 1 in {-1, 0, +1}.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_saivla.utils.validation import check_finite, check_shape

DECODINGS: tuple[str, ...] = ("hysteresis", "sigma_delta")
"""Ways `TernaryExecutor` turns a step's class probabilities into a decision (see the module docstring)."""


def check_decoding(decoding: str) -> None:
    """Raise a ValueError naming the choices unless ``decoding`` is one of `DECODINGS`."""
    if decoding not in DECODINGS:
        raise ValueError(
            f'`decoding` must be one of {list(DECODINGS)} ("hysteresis": the paper\'s rule; "sigma_delta": '
            f"error-feedback re-modulation of p(+1) - p(-1)); got {decoding!r}."
        )


@dataclass
class ExecutorConfig:
    """Settings of `TernaryExecutor` (defaults: the paper's inference settings).

    Args:
        temperature: τ of the softmax at inference (paper: 0.7, the end of the 1.5 → 0.7 anneal).
        hysteresis_up / hysteresis_down: θ↑ / θ↓ of the hysteresis rule (paper: 0.2 / 0.2).
        return_to_zero_margin: decide 0 when p(0) - max(p(+1), p(-1)) exceeds it (our departure; None
            gives the paper's literal rule, which never returns to 0).
        ema_alpha: α of the EMA on the executed step (paper: 0.8; 0 disables the EMA).
        entropy_cap: Hmax in nats; a step with a higher entropy holds (Δ̂ = 0). None disables the cap.
        reanchor_tolerance: at every chunk, clamp each non-gripper dimension's target to within this many steps δ
            of the measured state (0: restart on the measured state, as the labels do; inf: never after the first
            chunk).
        gripper_reanchor_tolerance: the same for gripper dimensions (`dim_kinds`); 0 as the labels are anchored
            (with ``reanchor_steps`` > 0 a holding hand keeps squeezing; more winds the target up, above).
        restart_ema: cancel the EMA's debt at every chunk (absolute mode; the new labels include it): u restarts
            at 0, or with ``reanchor_steps`` the debt α/(1-α)·u is paid with the re-anchoring; False executes it
            on top (the double count of the executor before this one).
        reanchor_steps: M > 0 (default 10) keeps the target and the EMA continuous at a chunk start and pays the
            correction in M equal parts over the chunk's first M steps; 0 moves the target to its re-anchored
            value at once (a step back by the tracking lag at every chunk: 2.5× the jitter in the ternary oracle).
        delta_actions: output per-step deltas u_t instead of absolute targets (LIBERO-style datasets).
        decoding: "hysteresis" (the paper's rule) or "sigma_delta" (re-modulate the expected decision
            p(+1) − p(−1) with error feedback, so speeds between 0 and δ per step are executed as predicted; see
            above).
        steps_per_chunk: steps executed from each chunk before the next one is needed (LeRobot's
            ``n_action_steps``); None executes all K (the paper's execute-and-reuse).
    """

    temperature: float = 0.7
    hysteresis_up: float = 0.2
    hysteresis_down: float = 0.2
    return_to_zero_margin: float | None = 0.2
    ema_alpha: float = 0.8
    entropy_cap: float | None = 0.9
    reanchor_tolerance: float = 0.0
    gripper_reanchor_tolerance: float = 0.0
    restart_ema: bool = True
    reanchor_steps: int = 10
    delta_actions: bool = False
    decoding: str = "hysteresis"
    steps_per_chunk: int | None = None

    def __post_init__(self) -> None:
        check_decoding(self.decoding)
        if self.steps_per_chunk is not None and (
            isinstance(self.steps_per_chunk, bool)
            or not isinstance(self.steps_per_chunk, int)
            or self.steps_per_chunk < 1
        ):
            raise ValueError(
                "`steps_per_chunk` must be an int >= 1 (n_action_steps), or None for all K; got "
                f"{self.steps_per_chunk!r}."
            )
        if not (self.temperature > 0 and math.isfinite(self.temperature)):
            raise ValueError(f"`temperature` must be finite and > 0 (paper: 0.7); got {self.temperature!r}.")
        for name in ("hysteresis_up", "hysteresis_down"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(
                    f"`{name}` is a threshold on a difference of probabilities and must be in [0, 1) "
                    f"(paper: 0.2); got {value!r}."
                )
        if self.return_to_zero_margin is not None and not 0.0 <= self.return_to_zero_margin < 1.0:
            raise ValueError(
                "`return_to_zero_margin` is a threshold on a difference of probabilities and must be in [0, 1), "
                f"or None for the paper's literal hysteresis; got {self.return_to_zero_margin!r}."
            )
        if not 0.0 <= self.ema_alpha < 1.0:
            raise ValueError(f"`ema_alpha` must be in [0, 1) (paper: 0.8; 0 disables the EMA); got {self.ema_alpha!r}.")
        if self.entropy_cap is not None and not 0.0 < self.entropy_cap <= math.log(3):
            raise ValueError(
                f"`entropy_cap` is in nats and must be in (0, ln 3 = {math.log(3):.4f}] (paper: 0.9), or None to "
                f"disable it; got {self.entropy_cap!r}."
            )
        for name in ("reanchor_tolerance", "gripper_reanchor_tolerance"):
            if not getattr(self, name) >= 0:
                raise ValueError(
                    f"`{name}` is in steps δ and must be >= 0 (0: restart on the measured state at every chunk, "
                    f"math.inf: never re-anchor); got {getattr(self, name)!r}."
                )
        if isinstance(self.reanchor_steps, bool) or not isinstance(self.reanchor_steps, int) or self.reanchor_steps < 0:
            raise ValueError(
                f"`reanchor_steps` must be an int >= 0 (0: re-anchor at once); got {self.reanchor_steps!r}."
            )
        for name in ("restart_ema", "delta_actions"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"`{name}` must be a bool; got {getattr(self, name)!r}.")


def _checked_bounds(bounds, dim: int) -> tuple[Tensor, Tensor]:
    """(low, high) as float64 (D,) tensors with low <= high and no NaN, or a ValueError saying what was given."""
    if not isinstance(bounds, tuple | list) or len(bounds) != 2:
        raise ValueError(f"`target_bounds` must be a (low, high) pair of (D={dim},) tensors; got {bounds!r}.")
    low, high = (
        check_shape(name, torch.as_tensor(value, dtype=torch.float64), f"(D={dim},)", (dim,), "Use ±inf to leave a "
                    "dimension unbounded.")
        for name, value in zip(("target_bounds[0]", "target_bounds[1]"), bounds, strict=True)
    )  # fmt: skip
    if bool(low.isnan().any() or high.isnan().any() or (low > high).any()):
        raise ValueError(
            f"`target_bounds` must have low <= high and no NaN; got low {low.tolist()}, high {high.tolist()}."
        )
    return low.clone(), high.clone()


class TernaryExecutor:
    """Turn chunks of ParaCAT logits into per-step targets with hysteresis, return-to-0, entropy cap and EMA.

    Args:
        step: (D,) ternary step δ per dimension in physical units (the tokenizer's `step`).
        config: the execution settings.
        conservative: the settings for batch elements flagged by `set_conservative` (low ROI confidence).
        dim_kinds: kind of every dimension (the tokenizer's ``calibration.dim_kinds``); gripper dimensions
            re-anchor with ``gripper_reanchor_tolerance``. None: no dimension is a gripper.
        class_weights: (D, 3) the training loss's class weights (the tokenizer's `class_weights`); sigma-delta
            decoding divides them out of the probabilities. None: the head's probabilities are taken as they are.
        target_bounds: (low, high), each (D,) in physical units (±inf: unbounded): absolute targets are clamped to
            them after every step (anti-windup, above). None: no bound.
    """

    def __init__(
        self,
        step: Tensor,
        config: ExecutorConfig,
        conservative: ExecutorConfig | None = None,
        dim_kinds: Sequence[str] | None = None,
        class_weights: Tensor | None = None,
        target_bounds: tuple[Tensor, Tensor] | None = None,
    ) -> None:
        step = check_shape("step", step, "(D,)", (None,), "Pass the tokenizer's per-dimension step δ.")
        check_finite("step", step)
        self._target_bounds = None if target_bounds is None else _checked_bounds(target_bounds, step.numel())
        if class_weights is not None:
            class_weights = check_shape(
                "class_weights", class_weights, f"(D={step.numel()}, 3)", (step.numel(), 3),
                "Pass the tokenizer's class_weights (one weight per dimension and class -1 / 0 / +1), or None.",
            )  # fmt: skip
            check_finite("class_weights", class_weights)
            if not bool((class_weights > 0).all()):
                raise ValueError(f"`class_weights` must be > 0 (loss weights); got {class_weights.tolist()}.")
            class_weights = class_weights.detach().to(torch.float32).clone()
        self._class_weights = class_weights  # (D, 3) or None
        if step.numel() == 0 or not bool((step > 0).all()):
            raise ValueError(f"`step` must hold D >= 1 steps δ > 0 in physical units; got {step.tolist()}.")
        if not isinstance(config, ExecutorConfig):
            raise TypeError(f"`config` must be an ExecutorConfig; got {type(config).__name__}.")
        self.config = config
        # Low ROI confidence (paper §ROI): these settings (higher τ, stronger hysteresis / EMA) replace `config`
        # for the batch elements flagged by `set_conservative`.
        self.conservative_config = conservative
        self._step = step.detach().to(torch.float32).clone()  # (D,)
        if dim_kinds is not None and len(dim_kinds) != step.numel():
            raise ValueError(
                f"`dim_kinds` must name the kind of each of the D={step.numel()} dimensions; got {len(dim_kinds)} "
                f"({list(dim_kinds)}). Pass the tokenizer's calibration.dim_kinds."
            )
        gripper = torch.tensor([kind == "gripper" for kind in dim_kinds or [""] * step.numel()])  # (D,) bool
        # (D,) re-anchoring bound in physical units (inf never re-anchors); the settings are fixed per executor.
        tolerance = torch.where(
            gripper,
            torch.tensor(config.gripper_reanchor_tolerance, dtype=torch.float64),
            torch.tensor(config.reanchor_tolerance, dtype=torch.float64),
        )
        self._reanchor_bound = self._step.double() * tolerance  # float64: one rounding when cast to the chunk's dtype
        self.conservative: Tensor | None = None  # (B,) bool, set by set_conservative; None: all normal
        self.reset()

    def set_conservative(self, mask: Tensor | None) -> None:
        """(B,) bool: decode these batch elements with the conservative settings from now on (None: none).
        The temperature applies from the next chunk; hysteresis and EMA from the next step."""
        if mask is not None and self.conservative_config is None:
            raise ValueError("This executor has no conservative settings; pass `conservative=` at construction.")
        self.conservative = None if mask is None else torch.as_tensor(mask, dtype=torch.bool).reshape(-1)

    def _per_sample(self, name: str, batch: int, device, dtype) -> Tensor | float:
        """A setting as a (B, 1) tensor mixing normal and conservative values, or the plain float."""
        normal = getattr(self.config, name)
        if self.conservative is None or not bool(self.conservative.any()):
            return normal
        if self.conservative.numel() != batch:
            raise ValueError(f"set_conservative got {self.conservative.numel()} flags for a batch of {batch}.")
        strict = getattr(self.conservative_config, name)
        mask = self.conservative.to(device)[:, None]
        return torch.where(
            mask, torch.tensor(strict, dtype=dtype, device=device), torch.tensor(normal, dtype=dtype, device=device)
        )

    @property
    def action_dim(self) -> int:
        return self._step.numel()

    def reset(self) -> None:
        """Forget the episode: decision memory, EMA state, commanded target and the current chunk."""
        self._decision: Tensor | None = None  # (B, D) Δ̂ of the previous step
        self._ema: Tensor | None = None  # (B, D) u of the previous step
        self._target: Tensor | None = None  # (B, D) last commanded absolute target
        self._probs: Tensor | None = None  # (B, K, D, 3) probabilities of the current chunk
        self._chunk_step: Tensor | None = None  # (D,) δ on the chunk's device and dtype
        self._index = 0  # next step of the current chunk
        self._correction: Tensor | None = None  # (B, D) per-step share of a spread re-anchoring
        self._correction_left = 0  # steps of it still to pay
        self._residual: Tensor | None = None  # (B, D) sigma-delta decoding: expected decisions not yet executed

    _CARRIED_STATE = ("_decision", "_ema", "_target", "_correction", "_correction_left", "_residual")

    def snapshot(self) -> dict:
        """The state carried from one step to the next (decision memory, EMA, commanded target, re-anchoring and
        sigma-delta residuals), copied; the current chunk is not part of it. See `restore`."""
        return {
            name: value.clone() if isinstance(value, Tensor) else value
            for name in self._CARRIED_STATE
            for value in [getattr(self, name)]
        }

    def restore(self, snapshot: dict) -> None:
        """Continue from a `snapshot` taken after some step, as if that step had been the last one executed (a
        policy server whose client executed only part of a chunk). The current chunk is dropped: start the next."""
        missing = [name for name in self._CARRIED_STATE if name not in snapshot]
        if missing:
            raise ValueError(f"Not an executor snapshot (missing {missing}); pass what `snapshot()` returned.")
        for name in self._CARRIED_STATE:
            value = snapshot[name]
            setattr(self, name, value.clone() if isinstance(value, Tensor) else value)
        self._probs = None
        self._chunk_step = None
        self._index = 0

    @property
    def remaining(self) -> int:
        """Steps of the current chunk left to execute before the next chunk is needed: of its K steps, the first
        ``steps_per_chunk`` (all K when None) are executed; 0 when none was started."""
        if self._probs is None:
            return 0
        executed = self._probs.shape[1] if self.config.steps_per_chunk is None else self.config.steps_per_chunk
        return max(0, min(executed, self._probs.shape[1]) - self._index)

    @property
    def needs_chunk(self) -> bool:
        """True when the next `step` needs a new chunk (after reset or once the chunk is exhausted)."""
        return self.remaining == 0

    def probabilities(self, logits: Tensor) -> Tensor:
        """softmax(logits / τ) over the last axis. (..., 3) → (..., 3)."""
        if not isinstance(logits, Tensor):
            raise TypeError(f"`logits` must be a torch.Tensor of shape (..., 3); got {type(logits).__name__}.")
        if logits.ndim == 0 or logits.shape[-1] != 3:
            raise ValueError(
                f"`logits` must have shape (..., 3) for the classes -1 / 0 / +1; got shape {tuple(logits.shape)}."
            )
        logits = logits.to(torch.promote_types(logits.dtype, torch.float32))
        temperature = self.config.temperature
        if logits.ndim == 4:  # a chunk (B, K, D, 3): per-sample temperature under low ROI confidence
            temperature = self._per_sample("temperature", logits.shape[0], logits.device, logits.dtype)
            if isinstance(temperature, Tensor):
                temperature = temperature[:, :, None, None]  # (B, 1, 1, 1)
        return torch.softmax(logits / temperature, dim=-1)

    def decide(self, probs: Tensor, prev: Tensor) -> Tensor:
        """One step of decisions from the class probabilities. (B, D, 3), (B, D) → (B, D) in {-1, 0, +1}.

        Hysteresis (paper): +1 if p(+1) - p(0) > θ↑; -1 if p(-1) - p(0) > θ↓; otherwise keep `prev`.
        Return to 0 (our departure): 0 if p(0) - max(p(+1), p(-1)) > return_to_zero_margin.
        Entropy cap: where the entropy of p exceeds Hmax the step is uncertain and the executor holds (0),
        whatever the hysteresis memory says. With ``decoding="sigma_delta"`` the decision re-modulates the expected
        decision p(+1) − p(−1) instead (`prev` is not used; each call advances the executor's residual, so call it
        once per executed step).
        """
        probs = check_shape(
            "probs", probs, f"(B, D={self.action_dim}, 3)", (None, self.action_dim, 3), "Pass one step's probabilities."
        )
        prev = check_shape(
            "prev",
            prev,
            f"(B={probs.shape[0]}, D={self.action_dim})",
            tuple(probs.shape[:2]),
            "Pass Δ̂ of the last step.",
        )
        config = self.config
        if config.decoding == "sigma_delta":
            return self._sigma_delta_decide(probs)
        batch, device, dtype = probs.shape[0], probs.device, probs.dtype
        up = self._per_sample("hysteresis_up", batch, device, dtype)
        down = self._per_sample("hysteresis_down", batch, device, dtype)
        p_neg, p_zero, p_pos = probs.unbind(-1)  # each (B, D)
        decision = torch.where(
            p_pos - p_zero > up,
            1.0,
            torch.where(p_neg - p_zero > down, -1.0, prev.to(probs.dtype)),
        )  # (B, D)
        if config.return_to_zero_margin is not None:
            decision = torch.where(p_zero - torch.maximum(p_pos, p_neg) > config.return_to_zero_margin, 0.0, decision)
        return self._hold_uncertain(probs, decision)

    def _hold_uncertain(self, probs: Tensor, values: Tensor) -> Tensor:
        """Entropy cap: 0 where the entropy of the head's probabilities exceeds Hmax.
        (..., D, 3), (..., D) → (..., D)."""
        if self.config.entropy_cap is None:
            return values
        entropy = torch.special.entr(probs).sum(-1)  # (..., D) nats
        return torch.where(entropy > self.config.entropy_cap, 0.0, values)

    def expected_decision(self, probs: Tensor) -> Tensor:
        """The predicted speed in steps δ that sigma-delta decoding executes: p(+1) − p(−1) after dividing the
        class weights out (the weighted loss's optimum is p ∝ w ⊙ frequency), 0 where the entropy cap holds (the
        cap reads the head's own probabilities). (..., D, 3) → (..., D) in [-1, 1]."""
        frequencies = probs
        if self._class_weights is not None:
            frequencies = probs / self._class_weights.to(probs)
            frequencies = frequencies / frequencies.sum(-1, keepdim=True)  # (..., D, 3)
        p_neg, _, p_pos = frequencies.unbind(-1)  # each (..., D)
        return self._hold_uncertain(probs, p_pos - p_neg)

    def _sigma_delta_decide(self, probs: Tensor) -> Tensor:
        """Sigma-delta decoding of one step. (B, D, 3) → (B, D) in {-1, 0, +1}; updates the residual r."""
        expected = self.expected_decision(probs)  # (B, D)
        residual = expected if self._residual is None else self._residual.to(expected) + expected  # (B, D)
        decision = torch.where(residual >= 0.5, 1.0, torch.where(residual <= -0.5, -1.0, 0.0))  # (B, D)
        self._residual = residual - decision
        return decision

    def start_chunk(self, logits: Tensor, measured_state: Tensor | None) -> None:
        """Store a new chunk of logits (B, K, D, 3) and anchor the integration (absolute mode).

        Steps left over from the previous chunk are dropped; the decision memory carries over, the EMA too,
        except that with ``restart_ema`` its debt is cancelled (u = 0, or paid with a spread re-anchoring).

        Args:
            logits: (B, K, D, 3) ParaCAT logits of one forward.
            measured_state: (B, D) unnormalized measured state, required in absolute mode (ignored in
                delta mode). It anchors the first chunk after `reset`, and afterwards any dimension that
                is brought back to within its re-anchor tolerance·δ of it (a clamp).
        """
        dim = self.action_dim
        correction = None  # (B, D) re-anchoring spread over `reanchor_steps` steps
        logits = check_shape(
            "logits",
            logits,
            f"(B, K, D={dim}, 3)",
            (None, None, dim, 3),
            "Pass the ParaCAT logits of one forward (batch, chunk steps, action dims, classes).",
        )
        check_finite("logits", logits)
        batch = logits.shape[0]
        if self._decision is not None and self._decision.shape[0] != batch:
            raise ValueError(
                f"`logits` has batch size {batch} but this episode ran with batch size {self._decision.shape[0]}; "
                "call reset() before starting a different batch."
            )
        probs = self.probabilities(logits)  # (B, K, D, 3)
        dtype, device = probs.dtype, probs.device
        step = self._step.to(device=device, dtype=dtype)  # (D,)
        if not self.config.delta_actions:
            if measured_state is None:
                raise ValueError(
                    f"`measured_state` of shape (B={batch}, D={dim}) is required in absolute mode to anchor the "
                    "targets; got None. Pass the unnormalized observation.state, or set delta_actions=True."
                )
            state = check_shape(
                "measured_state",
                measured_state,
                f"(B={batch}, D={dim})",
                (batch, dim),
                "Pass the unnormalized measured state of every batch element.",
            )
            check_finite("measured_state", state)
            state = state.to(device=device, dtype=dtype)  # (B, D)
            if self._target is None:
                self._target = state.clone()
            else:
                target = self._target.to(device=device, dtype=dtype)  # (B, D)
                bound = self._reanchor_bound.to(device=device, dtype=dtype)  # (D,)
                anchored = torch.maximum(torch.minimum(target, state + bound), state - bound)  # (B, D)
                if self.config.reanchor_steps:
                    correction = target - anchored  # (B, D) paid over the first reanchor_steps steps
                else:
                    self._target = anchored
        restart = self.config.restart_ema and not self.config.delta_actions
        if self._decision is None or self._ema is None:
            self._decision = torch.zeros(batch, dim, dtype=dtype, device=device)  # (B, D)
            self._ema = torch.zeros(batch, dim, dtype=dtype, device=device)  # (B, D)
        else:
            self._decision = self._decision.to(device=device, dtype=dtype)
            self._ema = self._ema.to(device=device, dtype=dtype)
            if restart and correction is not None:  # the EMA's debt α/(1-α)·u, paid with the re-anchoring
                alpha = self._per_sample("ema_alpha", batch, device, dtype)
                correction = correction + self._ema * alpha / (1.0 - alpha)
            elif restart:
                self._ema = torch.zeros(batch, dim, dtype=dtype, device=device)  # (B, D) the labels re-cover its debt
        self._correction = None if correction is None else correction / self.config.reanchor_steps  # (B, D)
        self._correction_left = 0 if correction is None else self.config.reanchor_steps
        if not self.config.delta_actions:
            self._residual = None  # sigma-delta decoding restarts with the chunk's anchor (the measured state)
        self._probs = probs
        self._chunk_step = step
        self._index = 0

    def step(self, decision: Tensor | None = None) -> Tensor:
        """Execute the next step of the chunk: (B, D) absolute targets, or per-step deltas in delta mode.

        ``decision`` (B, D) in {-1, 0, +1} replaces the decoded one (hysteresis / sigma-delta / entropy cap) for
        this step, e.g. a decision sampled by RL exploration; the EMA, integration, re-anchoring and anti-windup
        apply to it as to a decoded one."""
        if self._probs is None:
            raise RuntimeError("No chunk to execute: call start_chunk(logits, measured_state) first.")
        if self._index >= self._probs.shape[1]:
            raise RuntimeError(
                f"The chunk's {self._probs.shape[1]} steps are all executed; call start_chunk(...) with the next "
                "forward's logits (see `needs_chunk`)."
            )
        probs = self._probs[:, self._index]  # (B, D, 3)
        if decision is None:
            decision = self.decide(probs, self._decision)  # (B, D)
        else:
            decision = check_shape("decision", decision, f"(B={probs.shape[0]}, D={self.action_dim})",
                                   tuple(probs.shape[:2]), "Pass one decision in {-1, 0, +1} per batch element and "
                                   "dimension.").to(probs.dtype)  # fmt: skip
        alpha = self._per_sample("ema_alpha", probs.shape[0], probs.device, probs.dtype)
        self._ema = alpha * self._ema + (1.0 - alpha) * decision * self._chunk_step  # (B, D)
        self._decision = decision
        self._index += 1
        if self.config.delta_actions:
            return self._ema.clone()
        self._target = self._target + self._ema  # (B, D)
        if self._correction_left > 0:
            self._target = self._target - self._correction
            self._correction_left -= 1
        if self._target_bounds is not None:  # anti-windup
            low, high = (bound.to(self._target) for bound in self._target_bounds)  # (D,) each
            self._target = torch.minimum(torch.maximum(self._target, low), high)
        return self._target.clone()

    def rollout_chunk(self, logits: Tensor, measured_state: Tensor | None) -> Tensor:
        """Start a chunk and execute all its K steps (whatever ``steps_per_chunk``: the whole decoded chunk, as
        LeRobot's `predict_action_chunk` returns it). (B, K, D, 3) → (B, K, D)."""
        self.start_chunk(logits, measured_state)
        return torch.stack([self.step() for _ in range(logits.shape[1])], dim=1)  # (B, K, D)
