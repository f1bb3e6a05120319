"""The Cerebellum-only RL reward (paper Appendix "Cerebellum-only RL protocol"): success, progress on the task's
error, jerk and jitter penalties and a mild compute cost, as one pure function of a chunk.

`chunk_reward` reads only what it is given: the env's per-step ``info`` of the chunk's executed steps (the task's
error, ``is_success`` and the accepted joint targets ``joint_target``, which the sim reports in every action mode),
the last accepted targets before the chunk, and a deterministic compute measure (the GFLOP of the forwards that
chose the chunk, counted once by `eval.flops.count_flops`: not wall-clock time, which is noise on shared cores).
Its weights are `rl.RLConfig`'s ``reward_*`` fields. The safety bounds stay in the env (joint limits, the maximum
target change per step), so the reward never sees an action the robot was not allowed to take.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lerobot_saivla.eval.metrics import JITTER_DEADBAND, jerk, jitter_rate
from lerobot_saivla.robot.model import ARM_JOINT_DIMS, CONTROL_FPS

ERROR_KEYS = ("position_error", "pot_distance", "fold_error")  # the task's error in info (metres), whichever it has
HISTORY_STEPS = 3  # accepted targets carried across a chunk boundary: what a third difference needs


class RewardWeights(Protocol):
    """The ``reward_*`` fields of `rl.RLConfig` (any object with them)."""

    reward_success: float  # once, the first step the env reports success
    reward_progress: float  # per metre the task's error shrinks
    reward_jerk: float  # per rad/s³ of mean |jerk| of the accepted arm joint targets
    reward_jitter: float  # per sign flip per step and dimension of the accepted arm joint targets
    reward_compute: float  # per GFLOP of the forwards that chose the chunk


@dataclass(frozen=True)
class ChunkReward:
    """One env's reward for one chunk, term by term (each already weighted and signed), and what the next chunk
    continues from."""

    success: float
    progress: float
    jerk: float
    jitter: float
    compute: float
    error: float | None  # the task's error after the chunk (the last step that reported one)
    succeeded: bool  # the episode has succeeded by the chunk's end
    history: np.ndarray  # (HISTORY_STEPS, 16) the last accepted joint targets
    mean_abs_jerk: float  # rad/s³, unweighted (for the logs)
    jitter_rate: float  # unweighted

    @property
    def total(self) -> float:
        return self.success + self.progress + self.jerk + self.jitter + self.compute


def task_error(info: Mapping) -> float | None:
    """The task's error in ``info`` (position error, distance to the pot or fold error), None if it reports none."""
    for key in ERROR_KEYS:
        if info.get(key) is not None:
            return float(info[key])
    return None


def initial_history(reset_info: Mapping) -> np.ndarray:
    """(HISTORY_STEPS, 16): the reset's accepted joint target repeated (the robot at rest before the first chunk)."""
    target = _joint_target(reset_info, "the reset's info")
    return np.repeat(target[None], HISTORY_STEPS, axis=0)


def chunk_reward(
    infos: Sequence[Mapping],
    history: np.ndarray,
    previous_error: float | None,
    already_succeeded: bool,
    gflop: float,
    weights: RewardWeights,
    dt: float = 1.0 / CONTROL_FPS,
    joint_dims: Sequence[int] = ARM_JOINT_DIMS,
) -> ChunkReward:
    """The reward of one env's chunk from the ``infos`` of its executed steps (T ≥ 1, in order; an episode that
    ended mid-chunk passes only the steps it ran), the ``history`` (HISTORY_STEPS, 16) of accepted joint targets
    before it, the task's error before it, whether the episode had already succeeded, and the GFLOP spent choosing
    it. Progress telescopes: the sum over a chunk's steps of (error before − error after) is the first known error
    minus the last, so it is computed once; steps that report no error are skipped."""
    if len(infos) == 0:
        raise ValueError("chunk_reward needs the info of at least one executed step; got none.")
    history = np.asarray(history, dtype=np.float64)
    targets = np.stack([_joint_target(info, f"step {t}'s info") for t, info in enumerate(infos)])  # (T, 16)
    if history.ndim != 2 or history.shape[1] != targets.shape[1] or len(history) < HISTORY_STEPS:
        raise ValueError(
            f"history must be the last {HISTORY_STEPS} accepted joint targets, shape ({HISTORY_STEPS}, "
            f"{targets.shape[1]}); got {history.shape}. Start an episode with initial_history(reset_info)."
        )
    if gflop < 0 or not np.isfinite(gflop):
        raise ValueError(f"gflop must be a finite count ≥ 0 (the chunk's forwards); got {gflop}.")
    errors = [error for error in (task_error(info) for info in infos) if error is not None]
    error = errors[-1] if errors else previous_error
    progress = 0.0
    if errors:
        start = previous_error if previous_error is not None else errors[0]
        progress = weights.reward_progress * (start - errors[-1])
    succeeded = already_succeeded or any(bool(info.get("is_success")) for info in infos)
    path = np.concatenate([history[-HISTORY_STEPS:], targets])
    mean_abs_jerk = jerk(path, dt, joint_dims)["mean_abs"]  # T third differences, each reaching into the chunk
    flips = jitter_rate(path[1:], JITTER_DEADBAND, joint_dims)  # T pairs of deltas, each ending in the chunk
    return ChunkReward(
        success=weights.reward_success if succeeded and not already_succeeded else 0.0,
        progress=float(progress),
        jerk=-weights.reward_jerk * mean_abs_jerk,
        jitter=-weights.reward_jitter * flips,
        compute=-weights.reward_compute * float(gflop),
        error=error,
        succeeded=succeeded,
        history=path[-HISTORY_STEPS:],
        mean_abs_jerk=mean_abs_jerk,
        jitter_rate=flips,
    )


def _joint_target(info: Mapping, where: str) -> np.ndarray:
    if "joint_target" not in info:
        raise KeyError(
            f"{where} has no 'joint_target' (the accepted joint targets jerk and jitter are measured on); the "
            f"bimanual sim reports it at reset and every step in both action modes. Keys present: {sorted(info)}."
        )
    return np.asarray(info["joint_target"], dtype=np.float64)
