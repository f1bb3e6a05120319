"""Rerun logging of evaluation rollouts (behind ``--rerun``): the main view, executed deltas per action dim (joint or
end-effector layout), chunk boundaries, Cerebrum calls and, for saivla, the per-dimension ternary probabilities of
the executed step, the wrist ROI boxes on the main view with their confidences, and whether the executor decodes
conservatively."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_saivla.envs.rerun_view import EE_COLORS
from lerobot_saivla.robot.model import ARMS, action_names


class RolloutLogger:
    """Logs env 0 of each rolled-out batch to a Rerun recording saved at ``path`` (one recording per evaluation;
    episodes are separated by the ``episode`` entity prefix)."""

    def __init__(self, path: str | Path, max_episodes: int = 1) -> None:
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.recording = rr.RecordingStream("saivla_eval")
        self.recording.save(str(self.path))
        self.max_episodes = max_episodes
        self.episodes = 0
        self._prefix = None
        self._calls = {"cerebrum": 0, "cerebellum": 0}

    @property
    def active(self) -> bool:
        return self._prefix is not None

    def start_episode(self, name: str) -> bool:
        if self.episodes >= self.max_episodes:
            self._prefix = None
            return False
        self.episodes += 1
        self._prefix = f"episodes/{name}"
        return True

    def log_step(self, step: int, image: np.ndarray, delta: np.ndarray, probe, policy, rois=None) -> None:
        """``rois``: (boxes (2, 4) u, v, half width, half height in main-view pixels, confidences (2,)) or None."""
        if not self.active:
            return
        rr, rec, prefix = self._rr, self.recording, self._prefix
        rec.set_time("step", sequence=step)
        rec.log(f"{prefix}/main", rr.Image(image))
        if rois is not None:
            boxes, confidence = (np.asarray(x.cpu() if hasattr(x, "cpu") else x, dtype=float) for x in rois)
            rec.log(
                f"{prefix}/main/rois",
                rr.Boxes2D(centers=boxes[:, :2], half_sizes=boxes[:, 2:], colors=[EE_COLORS[arm] for arm in ARMS],
                           labels=[f"{arm} ROI {c:.2f}" for arm, c in zip(ARMS, confidence, strict=True)]),
            )  # fmt: skip
            for arm, value in zip(ARMS, confidence, strict=True):
                rec.log(f"{prefix}/roi_confidence/{arm}", rr.Scalars(float(value)))
            conservative = getattr(getattr(policy, "executor", None), "conservative", None)
            if conservative is not None:
                rec.log(f"{prefix}/executor/conservative", rr.Scalars(float(conservative[0])))
        names = action_names(len(delta))  # joint or end-effector layout
        for index, name in enumerate(names):
            rec.log(f"{prefix}/executed_delta/{name}", rr.Scalars(float(delta[index])))
        for role in ("cerebrum", "cerebellum"):
            if probe.calls[role] != self._calls[role]:
                self._calls[role] = probe.calls[role]
                label = "Cerebrum call" if role == "cerebrum" else "chunk boundary (Cerebellum forward)"
                rec.log(f"{prefix}/events/{role}", rr.TextLog(label))
        executor = getattr(policy, "executor", None)
        probs = getattr(executor, "_probs", None)
        if probs is not None and executor._index > 0:
            current = probs[0, executor._index - 1].float().cpu().numpy()  # (D, 3): p(-1), p(0), p(+1)
            for index, name in enumerate(names[: current.shape[0]]):
                for value, label in zip(current[index], ("minus", "zero", "plus"), strict=True):
                    rec.log(f"{prefix}/probabilities/{name}/{label}", rr.Scalars(float(value)))

    def close(self) -> None:
        self.recording.flush()
        self.recording.disconnect()
