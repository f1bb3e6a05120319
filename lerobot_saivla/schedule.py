"""The dual-frequency schedule in control steps (paper §Method "Dual-frequency scheduling").

The Cerebrum's context tokens are computed once every ``period`` control steps (N · n_action_steps: once every N
Cerebellum chunks of n_action_steps executed steps) and reused by the chunks in between. Counting in control
steps rather than in chunks keeps the Cerebrum's rate the same wherever chunks are requested: by `select_action`
at chunk boundaries, or by LeRobot's async policy server every time the client's queue runs low (`serve.py`).

Synchronous (the paper's schedule): the chunk at which a new context is due waits for the Cerebrum.
Asynchronous (an option beyond the paper, ``async_cerebrum``): the call is submitted to a background executor and
the Cerebellum keeps decoding with the last context until the new one is ready; it is adopted at the first chunk
start after the call finished (or at once if it finished already). The first context of an episode always waits
(there is nothing to reuse). Each chunk's context age — control steps since the observation the context was
computed from — is recorded in `uses` and logged at DEBUG level.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass

from torch import Tensor

logger = logging.getLogger(__name__)


class InlineExecutor(Executor):
    """Runs each submitted call inside `submit` (in the caller's thread): a background call that finishes at once."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as error:  # delivered where the result is read, as from a worker thread
            future.set_exception(error)
        return future


@dataclass(frozen=True)
class ContextUse:
    """One chunk's context: at control step ``step``, computed from the observation of step ``step - age``;
    ``submitted``: a Cerebrum call was started at this step; ``pending``: one is running in the background."""

    step: int
    age: int
    submitted: bool
    pending: bool


class ContextSchedule:
    """When the Cerebrum runs and which context each chunk uses.

    Args:
        period: control steps between Cerebrum calls (≥ 1): `cerebrum_interval · n_action_steps`.
        asynchronous: compute due contexts in the background instead of waiting for them.
        executor: where background calls run (default: one worker thread, created on first use).
            `InlineExecutor` runs the call inside `submit`: the asynchronous schedule is then the synchronous one
            (the call "finishes at once"), or, with ``latency_steps``, a deterministic simulation of a slow one.
        latency_steps: adopt a background result no earlier than this many control steps after its submission:
            a Cerebrum's latency in simulated time (where the sim waits for the policy, wall-clock latency would
            not age the context). 0: as soon as it is done.
    """

    def __init__(self, period: int, asynchronous: bool = False, executor: Executor | None = None,
                 latency_steps: int = 0) -> None:  # fmt: skip
        if period < 1:
            raise ValueError(f"The Cerebrum period must be ≥ 1 control step, got {period}.")
        if latency_steps < 0:
            raise ValueError(f"latency_steps must be ≥ 0 control steps, got {latency_steps}.")
        self.period = int(period)
        self.asynchronous = asynchronous
        self.latency_steps = int(latency_steps)
        self._executor = executor
        self.uses: list[ContextUse] = []
        self.reset()

    def reset(self) -> None:
        """Forget the episode's context; the next chunk waits for a fresh one. A background call still running is
        abandoned (its result is never used)."""
        self._context: Tensor | None = None
        self._context_step = 0  # control step of the observation the context was computed from
        self._pending: Future | None = None
        self._pending_step = 0
        self.uses = []

    @property
    def pending(self) -> bool:
        return self._pending is not None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the background call (if any) has finished; True when none is left running. The result is
        adopted at the next chunk start, as when it finishes on its own."""
        if self._pending is None:
            return True
        done, _ = futures_wait([self._pending], timeout=timeout)
        return bool(done)

    def _adopt_if_done(self, step: int) -> None:
        old_enough = step - self._pending_step >= self.latency_steps
        if self._pending is not None and self._pending.done() and old_enough:
            future, self._pending = self._pending, None
            self._context = future.result()  # a failed call raises here, in the control thread
            self._context_step = self._pending_step

    def context(self, step: int, compute: Callable[[], Tensor]) -> Tensor:
        """The context for a chunk starting at control step ``step``; ``compute()`` runs the Cerebrum (and Pons) on
        this step's observation when a new context is due. (B, Nc, d)."""
        self._adopt_if_done(step)
        due = self._context is None or step - self._context_step >= self.period
        submitted = False
        if due and self._pending is None:
            submitted = True
            if self._context is None or not self.asynchronous:
                self._context, self._context_step = compute(), step
            else:
                if self._executor is None:
                    self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="saivla-cerebrum")
                self._pending, self._pending_step = self._executor.submit(compute), step
                self._adopt_if_done(step)
        use = ContextUse(step=step, age=step - self._context_step, submitted=submitted, pending=self.pending)
        self.uses.append(use)
        logger.debug("chunk at step %d: context age %d steps%s", step, use.age, " (Cerebrum pending)" * use.pending)
        return self._context
