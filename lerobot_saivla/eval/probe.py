"""Counts, times and FLOP-counts a policy's Cerebrum calls and Cerebellum forwards during rollouts.

For `SaiVLAPolicy` the Cerebrum side is `context_tokens` (frozen VLM + Pons, run once every N chunks) and the
Cerebellum side `chunk_logits` (one forward per chunk); for any other LeRobot policy the forward is
`predict_action_chunk` and there is no Cerebrum. FLOPs are measured once per role (per sample), on a repeat of its
first call: the steady-state cost, without one-off work a policy memoises (saivla's frozen text encoder encodes
each instruction once)."""

from __future__ import annotations

import functools
import time

from lerobot_saivla.eval.flops import count_flops


class PolicyProbe:
    def __init__(self, policy, count_flops_once: bool = True) -> None:
        self.policy = policy
        self.is_saivla = type(policy).__name__ == "SaiVLAPolicy"
        self.calls = {"cerebrum": 0, "cerebellum": 0}
        self.latency_s = {"cerebrum": [], "cerebellum": []}
        self.batch = {"cerebrum": [], "cerebellum": []}
        self.flops_per_sample: dict[str, float | None] = {"cerebrum": None, "cerebellum": None}  # None: not seen
        self._count = count_flops_once
        if self.is_saivla:
            self._wrap("context_tokens", "cerebrum")
            self._wrap("chunk_logits", "cerebellum")
        else:
            self._wrap("predict_action_chunk", "cerebellum")

    def _wrap(self, name: str, role: str) -> None:
        original = getattr(self.policy, name)

        @functools.wraps(original)
        def timed(batch, *args, **kwargs):
            size = _batch_size(batch)
            start = time.perf_counter()
            result = original(batch, *args, **kwargs)
            self.latency_s[role].append(time.perf_counter() - start)
            self.calls[role] += 1
            self.batch[role].append(size)
            if self._count and self.flops_per_sample[role] is None:
                # Counted on a repeat of the first call, so what a policy computes once and memoises (saivla's frozen
                # text encoder: once per instruction) is not charged to every forward, nor divided by the batch.
                flops, _ = count_flops(original, batch, *args, **kwargs)
                self.flops_per_sample[role] = flops / max(size, 1)
            return result

        setattr(self.policy, name, timed)

    def reset(self) -> None:
        for role in self.calls:
            self.calls[role] = 0
            self.latency_s[role].clear()
            self.batch[role].clear()


def _batch_size(batch) -> int:
    for value in batch.values():
        if hasattr(value, "shape") and len(value.shape) > 0:
            return int(value.shape[0])
    return 1
