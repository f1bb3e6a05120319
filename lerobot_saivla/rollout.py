"""The one episode loop: a controller drives a batch of Gymnasium envs in lock-step until each episode ends.

Evaluation (`eval.runner`), dataset generation and DAgger takeovers (`recording.generate`), RL rollouts (`rl`) and
the diagnostic benchmarks and experiments all step their episodes here, so they agree on what an episode is:

- each env is reset with its seed (``options`` passed on), then ``controller.reset`` runs once;
- every control step the controller returns one action per env, (B, D); only envs whose episode is still running
  are stepped (an ended env keeps its last observation and info, as the batch's placeholder row);
- an episode ends when its env reports ``terminated`` or ``truncated``, or after ``max_steps`` steps;
- observers see every step (`Transition`), e.g. to fold metrics or record frames.

The loop knows nothing of policies, experts or the sim: a `Controller` is anything with ``reset`` and ``act``;
`PerEnvController` turns a function of one env's observation into one. Envs may be wrapped (a vector env's
``envs``); nothing here unwraps them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


@dataclass
class Transition:
    """One control step of the batch, as observers see it (B envs; rows of ended envs are placeholders)."""

    step: int  # index of this step in the episode, from 0
    envs: Sequence[Any]
    observations: list[dict]  # per env, before the step
    actions: np.ndarray  # (B, D) what the controller chose (ended envs' rows were not sent)
    next_observations: list[dict]  # per env, after the step
    infos: list[dict]  # per env, after the step
    running: np.ndarray  # (B,) bool: the envs stepped this step
    terminated: np.ndarray  # (B,) bool: ended by the env this step (success or failure)
    truncated: np.ndarray  # (B,) bool: cut by the env's time limit this step


@dataclass
class Episode:
    """How one env's episode went."""

    seed: int | None
    steps: int  # control steps taken
    terminated: bool
    truncated: bool
    info: dict  # the last step's info (the reset info when no step was taken)
    reset_info: dict


class Controller(Protocol):
    """Chooses the actions of a batch of envs; `run_episodes` calls ``reset`` after the envs are reset, then
    ``act`` once per control step."""

    def reset(self, envs: Sequence[Any], observations: list[dict], infos: list[dict]) -> None: ...

    def act(self, step: int, envs: Sequence[Any], observations: list[dict], infos: list[dict],
            running: np.ndarray) -> np.ndarray: ...  # fmt: skip


class PerEnvController:
    """A `Controller` from ``act(env, observation, step) -> (D,)`` applied to each running env (an expert, an
    open-loop replay, a single-env policy driver); ``reset(env)`` runs for each env after its reset."""

    def __init__(self, act: Callable[[Any, dict, int], Any], reset: Callable[[Any], None] | None = None) -> None:
        self._act = act
        self._reset = reset

    def reset(self, envs: Sequence[Any], observations: list[dict], infos: list[dict]) -> None:
        if self._reset is not None:
            for env in envs:
                self._reset(env)

    def act(self, step, envs, observations, infos, running) -> np.ndarray:
        actions = [np.asarray(self._act(env, observations[b], step), dtype=np.float32) if running[b] else None
                   for b, env in enumerate(envs)]  # fmt: skip
        width = next(a.shape for a in actions if a is not None)
        return np.stack([a if a is not None else np.zeros(width, dtype=np.float32) for a in actions])


def stack_observations(observations: Sequence[dict]) -> dict:
    """Per-env observations (nested dicts of arrays) → one batched observation, as a vector env returns it."""
    first = observations[0]
    return {key: stack_observations([o[key] for o in observations]) if isinstance(first[key], dict)
            else np.stack([np.asarray(o[key]) for o in observations]) for key in first}  # fmt: skip


def run_episodes(
    envs: Sequence[Any],
    controller: Controller,
    seeds: Sequence[int | None],
    *,
    max_steps: int | None = None,
    options: dict | None = None,
    observers: Sequence[Callable[[Transition], None]] = (),
) -> list[Episode]:
    """Reset ``envs`` (env b with ``seeds[b]``, ``options``), let ``controller`` drive them in lock-step until every
    episode has ended (terminated, truncated, or ``max_steps`` steps), calling each observer on every step.
    Returns one `Episode` per env."""
    if len(seeds) != len(envs):
        raise ValueError(f"run_episodes needs one seed per env: got {len(seeds)} seeds for {len(envs)} envs.")
    if max_steps is not None and max_steps < 0:
        raise ValueError(f"max_steps must be >= 0 (or None: until the envs end the episodes); got {max_steps}.")
    resets = [env.reset(seed=seed, options=options) for env, seed in zip(envs, seeds, strict=True)]
    observations = [observation for observation, _ in resets]
    infos = [info for _, info in resets]
    reset_infos = list(infos)
    controller.reset(envs, observations, infos)
    n = len(envs)
    running = np.ones(n, dtype=bool)
    terminated_at, truncated_at = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    steps = np.zeros(n, dtype=int)
    step = 0
    while running.any() and (max_steps is None or step < max_steps):
        actions = np.asarray(controller.act(step, envs, observations, infos, running.copy()))
        if actions.shape[0] != n:
            raise ValueError(f"The controller returned {actions.shape[0]} actions for {n} envs (expected (B, D)).")
        next_observations, next_infos = list(observations), list(infos)
        terminated, truncated = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        for b in np.flatnonzero(running):
            next_observations[b], _, terminated[b], truncated[b], next_infos[b] = envs[b].step(actions[b])
            steps[b] += 1
        transition = Transition(step, envs, observations, actions, next_observations, next_infos, running.copy(),
                                terminated, truncated)  # fmt: skip
        for observer in observers:
            observer(transition)
        terminated_at |= terminated
        truncated_at |= truncated
        running &= ~(terminated | truncated)
        observations, infos = next_observations, next_infos
        step += 1
    return [
        Episode(seeds[b], int(steps[b]), bool(terminated_at[b]), bool(truncated_at[b]), infos[b], reset_infos[b])
        for b in range(n)
    ]


def run_episode(
    env,
    act: Callable[[Any, dict, int], Any],
    seed: int | None,
    *,
    max_steps: int | None = None,
    reset: Callable[[Any], None] | None = None,
    options: dict | None = None,
    observers: Sequence[Callable[[Transition], None]] = (),
) -> Episode:
    """One episode of one env driven by ``act(env, observation, step) -> (D,)`` (`run_episodes` with a
    `PerEnvController`); ``reset(env)`` runs after the env's reset (an expert's planning, a policy's reset)."""
    controller = PerEnvController(act, reset)
    return run_episodes([env], controller, [seed], max_steps=max_steps, options=options, observers=observers)[0]
