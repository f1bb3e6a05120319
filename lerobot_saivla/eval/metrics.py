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

from lerobot_saivla.robot.model import ARM_JOINT_DIMS, CONTROL_FPS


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


# Per-episode records of a rollout (`lerobot_saivla.rollout.run_episodes` observer).

JITTER_DEADBAND = 1e-4  # rad: executed deltas below this count as "holding still" (float noise is not jitter)
CLAMP_KEYS = {  # env info key ((D,) bool every step) → episode record (per-dimension rate of steps)
    "joint_limit_clamped": "joint_limit_rate_per_dim",
    "speed_limit_clamped": "speed_limit_rate_per_dim",
}
PROGRESS_KEYS = {  # env info key (m, every step) → (episode record, how the episode's steps fold into it)
    "hand_object_distance": ("closest_approach", min),
    "object_displacement": ("object_moved", max),
    "object_lift": ("object_lifted", max),
}
FINAL_KEYS = ("position_error", "orientation_error", "fold_error", "physics_diverged")
"""Task errors read from the info of an episode's last step."""


def _item(value):
    return value.item() if hasattr(value, "item") else value


class EpisodeMetrics:
    """Folds the steps of a batch of episodes into `saivla eval`'s per-episode records: success, steps, jitter and
    jerk of the accepted targets, intervention and hand-saturation rates, per-dimension clamp rates, the task's
    final errors and its progress short of success (closest approach, object moved / lifted).

    Pass it as an observer to `run_episodes`, then call `records` with the episodes it returned. The target path
    follows the joint targets the env accepted after its safety layer (``info["joint_target"]``, from the reset's),
    in every action mode, so jitter and jerk are joint-space quantities of what the robot was told to do, comparable
    between the joint and end-effector modes and with ACT. An env without that key: the path starts at the measured
    state of the first observation (``agent_pos``) and follows the actions sent.

    Args:
        num_envs: B, the batch's size.
        joint_dims: the action dimensions jitter and jerk are measured on (default: the bimanual sim's arm joints).
        fps: control rate (jerk's dt = 1 / fps; default: the sim's `CONTROL_FPS`).
    """

    def __init__(
        self, num_envs: int, joint_dims: Sequence[int] | None = ARM_JOINT_DIMS, fps: float = CONTROL_FPS
    ) -> None:
        self.num_envs, self.joint_dims, self.fps = num_envs, joint_dims, fps
        self.targets: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.flags: list[list[bool]] = [[] for _ in range(num_envs)]  # per step: a safety intervention
        self.saturated: list[list[bool]] = [[] for _ in range(num_envs)]  # per step: a hand clipped at open / closed
        self.clamp_steps: dict[str, list] = {key: [None] * num_envs for key in CLAMP_KEYS}
        self.progress: list[dict] = [{} for _ in range(num_envs)]  # best progress short of success so far
        self.final: list[dict | None] = [None] * num_envs
        self.accepted_path = [False] * num_envs  # per env: the path follows the env's accepted joint targets

    def _fold_progress(self, b: int, info: dict) -> None:
        for key, (name, keep) in PROGRESS_KEYS.items():
            if key in info:
                value, best = float(info[key]), self.progress[b].get(name)
                self.progress[b][name] = value if best is None else keep(best, value)

    def __call__(self, transition) -> None:
        for b in np.flatnonzero(transition.running):
            info = transition.infos[b]
            action = np.asarray(transition.actions[b], dtype=np.float64)
            self._fold_progress(b, info)
            if "joint_target" in info:  # accepted joint targets (the sim, any action mode)
                self.accepted_path[b] = True
                self.targets[b].append(np.asarray(info["joint_target"], dtype=np.float64))
            else:
                if not self.targets[b]:
                    self.targets[b].append(np.asarray(transition.observations[b]["agent_pos"], dtype=np.float64))
                self.targets[b].append(action)
            self.flags[b].append(bool(info["safety_clamped"] or info["workspace_violation"] or info["action_rejected"]))
            self.saturated[b].append(bool(info["hand_saturated"]))
            for key in CLAMP_KEYS:
                clamped = np.asarray(info[key], dtype=bool)
                total = self.clamp_steps[key][b]
                self.clamp_steps[key][b] = clamped.astype(float) if total is None else total + clamped
            if transition.terminated[b] or transition.truncated[b]:
                self.final[b] = {k: _item(info[k]) for k in ("is_success", *FINAL_KEYS) if k in info}
                self.final[b]["steps"] = len(self.flags[b])

    def records(self, episodes) -> list[dict]:
        """One record per episode (`run_episodes`' list, same order as the envs)."""
        records = []
        for b, episode in enumerate(episodes):
            self._fold_progress(b, episode.reset_info)
            steps = len(self.flags[b])
            # Cut by `max_steps` without the env ending it (a bare env has no time limit): its last info holds the
            # task's errors; success would have ended the episode.
            info = episode.info if steps else {}
            last = {k: _item(info[k]) for k in ("is_success", *FINAL_KEYS) if k in info}
            end = self.final[b] or {"is_success": False, **last, "steps": steps}
            start = episode.reset_info.get("joint_target") if self.accepted_path[b] else None
            path = np.array(self.targets[b] if start is None else [np.asarray(start, np.float64), *self.targets[b]])
            record = {
                "seed": episode.seed,
                "success": bool(end.get("is_success", False)),
                "steps": end["steps"],
                "jitter": jitter_rate(path, JITTER_DEADBAND, self.joint_dims),
                "jerk": jerk(path, 1.0 / self.fps, self.joint_dims),
                "intervention_rate": intervention_rate(self.flags[b]),
                "hand_saturation_rate": intervention_rate(self.saturated[b]),
            }
            for key, name in CLAMP_KEYS.items():  # per dimension: fraction of steps the safety clip held it
                total = self.clamp_steps[key][b]
                record[name] = (total / max(1, steps)).tolist() if total is not None else None
            record.update({k: end.get(k) for k in FINAL_KEYS})
            record.update({name: self.progress[b].get(name) for name, _ in PROGRESS_KEYS.values()})
            records.append(record)
        return records
