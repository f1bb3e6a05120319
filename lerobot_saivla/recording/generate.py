"""Fast dataset generator: the scripted experts in the bimanual sim, written as a LeRobotDataset v3 without
real-time pacing, in exactly the format `lerobot-record --robot.type=saivla_sim` writes (same features, names, fps,
robot type and ``meta/saivla.json``), one demonstration per episode.

- Seeds: task k of the run draws from ``seed_start + k * SEED_STRIDE + i`` (≥ 1 000 000, disjoint from evaluation
  seeds); every episode's seed is stored in the meta; a seed already in the dataset is never written again.
- Only successful demonstrations are kept (failures are counted and the next seed is tried), unless
  ``keep_failures``.
- Splits are stratified by task: the last ``val_fraction`` of each task's episodes form ``val``.
- Interrupted runs keep every finished episode (LeRobot's writer is finalized on interrupt and the meta is written
  atomically); ``resume=True`` continues where it stopped.
- Pushes (``push_deg`` > 0, DART-style noise injection, Laskey et al. 2017): the env executes the expert's targets
  plus occasional smooth joint pushes the expert then recovers from, and the dataset records the expert's clean
  action, so it covers the off-path states a trained policy drifts into (clean demonstrations all follow one
  nominal path: an observation-blind replay of their mean already reaches the cube on move_by_distance).
- Expert takeover (``takeover_policy``, HG-DAgger-style, Kelly et al. 2019): a trained checkpoint drives the first
  ``takeover_steps`` (drawn per episode) of each episode unrecorded, then the expert takes over from the state the
  policy reached and only its recovery is recorded, so the dataset covers the policy's own mistakes, labelled with
  the way back. Written into a copy of the training set (``--resume``), the takeover episodes are counted apart
  from the plain ones: the aggregated dataset of a DAgger iteration.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv, check_image_size
from lerobot_saivla.envs.configs import EVAL_SEED_LIMIT
from lerobot_saivla.envs.expert import ScriptedExpert
from lerobot_saivla.envs.rerun_view import save_episode_recording
from lerobot_saivla.envs.tasks import TASKS
from lerobot_saivla.eval.runner import PolicyDriver, check_policy_path
from lerobot_saivla.recording.durable import restore_durable_point, save_durable_point
from lerobot_saivla.recording.meta import base_meta
from lerobot_saivla.recording.saivla_sim import motor_names
from lerobot_saivla.robot.model import ACTION_DIM, ACTION_MODES, ENVIRONMENT_STATE_NAMES, STATE_NAMES
from lerobot_saivla.rollout import run_episodes
from lerobot_saivla.utils.dataset import SIM_ROBOT_TYPE, load_saivla_meta, write_saivla_meta
from lerobot_saivla.utils.locks import exclusive_writer

logger = logging.getLogger(__name__)

SEED_STRIDE = 100_000  # seeds per task in one run

STANDARD_SETS: dict[str, list[str]] = {
    # The training set of the demo's full run and of the benchmarks (README results): 3 tasks of each precise suite.
    "standard": ["put_in_pot:0,1,2@50", "move_by_distance:0,1,2@50"],
}


@dataclass
class GeneratorConfig:
    root: Path
    repo_id: str = "local/saivla_bimanual"
    tasks: dict[str, list[int]] = field(default_factory=lambda: {"put_in_pot": [0]})  # suite -> task ids
    episodes_per_task: int = 50
    episodes_per_suite: dict[str, int] = field(default_factory=dict)  # per-suite override of episodes_per_task
    image_size: tuple[int, int] = (256, 256)
    wrist_cameras: bool = False
    wrist_size: int = 128
    video: bool = True
    val_fraction: float = 0.1
    seed_start: int = EVAL_SEED_LIMIT
    max_attempts_per_episode: int = 5
    keep_failures: bool = False
    workers: int = 1
    resume: bool = False
    rerun_path: Path | None = None  # save a Rerun recording of the first episode written
    push_deg: float = 0.0  # DART-style pushes: std of each arm joint's push (degrees); 0 = clean demonstrations
    push_every: int = 60  # mean control steps between the starts of two pushes
    push_steps: int = 10  # control steps each push is spread over
    environment_state: bool = False  # also record the privileged object pose + goal as observation.environment_state
    takeover_policy: str | None = None  # a checkpoint that drives each episode first; the expert's recovery is kept
    takeover_steps: tuple[int, int] = (20, 160)  # the policy's share of an episode: uniform in [lo, hi] steps
    action_mode: str = "joint"  # "end_effector": record grasp-centre poses (`SaiVLABimanualEnv` action_mode)
    durable_every: int = 10  # finalize and record a durable point every this many episodes (what kill -9 keeps)

    @property
    def takeover(self) -> tuple[str, int, int] | None:
        """(policy path, lo, hi) for `run_demonstration`, or None for the expert alone."""
        return (self.takeover_policy, *self.takeover_steps) if self.takeover_policy else None

    @property
    def perturbation(self) -> tuple[float, int, int] | None:
        """(push_deg, push_every, push_steps) for `run_demonstration`, or None for clean demonstrations."""
        return (self.push_deg, self.push_every, self.push_steps) if self.push_deg > 0 else None

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if self.seed_start < EVAL_SEED_LIMIT:
            raise ValueError(
                f"seed_start must be ≥ {EVAL_SEED_LIMIT} (evaluation seeds lie below), got {self.seed_start}."
            )
        for name, count in {"episodes_per_task": self.episodes_per_task, **self.episodes_per_suite}.items():
            if count < 1:
                raise ValueError(f"Episode counts must be ≥ 1, got {count} for {name}.")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}.")
        if self.durable_every < 1:
            raise ValueError(f"durable_every must be ≥ 1 episode, got {self.durable_every}.")
        check_image_size(self.image_size, "--image-size: the main view")  # before any file is written
        if self.wrist_cameras:
            check_image_size((self.wrist_size, self.wrist_size), "--wrist-size: the wrist view")
        for suite, ids in self.tasks.items():
            if suite not in TASKS:
                raise ValueError(f"Unknown suite {suite!r}; expected one of {list(TASKS)}.")
            bad = [i for i in ids if not 0 <= i < len(TASKS[suite])]
            if bad:
                raise ValueError(f"Suite {suite!r} has task ids 0..{len(TASKS[suite]) - 1}; got {bad}.")
        if not (self.push_deg >= 0 and math.isfinite(self.push_deg)) or self.push_every < 1 or self.push_steps < 1:
            raise ValueError(
                f"Pushes need push_deg >= 0 (0: none), push_every >= 1 and push_steps >= 1; got push_deg="
                f"{self.push_deg}, push_every={self.push_every}, push_steps={self.push_steps}."
            )
        objectless = [s for s in self.tasks if any(TASKS[s][i].obj is None for i in self.tasks[s])]
        if self.environment_state and objectless:
            raise ValueError(
                f"--environment-state records an object's pose, but suites {objectless} have tasks without one "
                "(cloth); drop them or --environment-state."
            )
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}; got {self.action_mode!r}.")
        if self.action_mode == "end_effector" and self.push_deg > 0:
            raise ValueError(
                "Pushes (--push-deg) perturb joint targets: a joint-mode remedy for now; drop them or record in "
                "--action-mode joint (takeovers, --takeover-policy, work in both modes)."
            )
        if self.takeover_policy is not None:
            self.takeover_policy = check_policy_path(self.takeover_policy)
            self.takeover_steps = tuple(int(n) for n in self.takeover_steps)
            lo, hi = self.takeover_steps
            if not 0 <= lo <= hi:
                raise ValueError(f"takeover_steps must be (lo, hi) with 0 <= lo <= hi, got {self.takeover_steps}.")
        if self.root.exists() and not self.resume:
            raise FileExistsError(
                f"{self.root} already exists. Pass --resume to continue that dataset, or choose a new --root."
            )


def parse_task_list(specs: list[str]) -> tuple[dict[str, list[int]], dict[str, int]]:
    """``["put_in_pot:0,1,2@50", "move_by_distance"]`` → ({suite: task ids}, {suite: episodes per task}).

    A bare suite means all its tasks; ``@N`` sets that suite's episodes per task (else the run's default)."""
    tasks: dict[str, list[int]] = {}
    counts: dict[str, int] = {}
    for spec in specs:
        spec, _, count = spec.partition("@")
        suite, _, ids = spec.partition(":")
        if count:
            if not count.isdigit():
                raise ValueError(f"Episode count in {spec}@{count} must be an integer, e.g. {suite}:0,1@50.")
            counts[suite] = int(count)
        if suite not in TASKS:
            raise ValueError(
                f"Unknown suite {suite!r} in {spec!r}; expected one of {list(TASKS)} (e.g. put_in_pot:0,1)."
            )
        try:
            tasks[suite] = [int(i) for i in ids.split(",")] if ids else list(range(len(TASKS[suite])))
        except ValueError:
            raise ValueError(f"Task ids in {spec!r} must be comma-separated integers, e.g. {suite}:0,1,2.") from None
    return tasks, counts


def dataset_features(
    image_size,
    wrist_cameras: bool,
    wrist_size: int,
    video: bool,
    environment_state: bool = False,
    action_mode: str = "joint",
) -> dict:
    """The LeRobot features `lerobot-record` builds from `SaiVLASim` (same function, same order, the names of the
    action mode); with ``environment_state`` also LeRobot's ``observation.environment_state`` (the env's privileged
    object pose + goal, `ENVIRONMENT_STATE_NAMES`)."""
    from lerobot.utils.constants import OBS_ENV_STATE
    from lerobot.utils.feature_utils import hw_to_dataset_features

    names = motor_names(action_mode)
    observation = dict.fromkeys(names, float)
    observation["main"] = (*image_size, 3)
    if wrist_cameras:
        observation.update({f"{arm}_wrist": (wrist_size, wrist_size, 3) for arm in ("left", "right")})
    features = {
        **hw_to_dataset_features(dict.fromkeys(names, float), "action", video),
        **hw_to_dataset_features(observation, "observation", video),
    }
    if environment_state:
        names = list(ENVIRONMENT_STATE_NAMES)
        features[OBS_ENV_STATE] = {"dtype": "float32", "shape": (len(names),), "names": names}
    return features


def push_schedule(seed: int, steps: int, perturbation: tuple[float, int, int] | None, joints: list[int]) -> np.ndarray:
    """(steps, 16) per-step offsets added to the expert's targets before the env executes them (DART-style).

    Each push starts after a pause drawn uniformly from [½, 1½]·push_every steps (from the episode start or the end
    of the previous push) and moves every arm joint by a normal draw of std push_deg, spread evenly over push_steps
    steps. The expert plans from the target the env accepted, so it recovers from each push, and the demonstration
    records its clean action: the dataset holds states off the nominal path labelled with the way back — the states
    a policy's own errors lead to. Seeded by the episode.
    """
    offsets = np.zeros((steps, ACTION_DIM))
    if perturbation is None:
        return offsets
    push_deg, every, length = perturbation
    rng = np.random.default_rng([seed, 0x5EED])
    start = int(rng.integers(every // 2, every + every // 2 + 1))
    while start < steps:
        push = np.zeros(ACTION_DIM)
        push[joints] = np.radians(push_deg) * rng.standard_normal(len(joints))
        offsets[start : start + length] += push / length
        start += length + int(rng.integers(every // 2, every + every // 2 + 1))
    return offsets


_DRIVERS: dict = {}  # (policy path, suite, image size) → PolicyDriver, loaded once per worker process


def takeover_step(seed: int, lo: int, hi: int) -> int:
    """The number of steps the policy drives episode ``seed`` before the expert takes over (uniform in [lo, hi])."""
    return int(np.random.default_rng([seed, 0x7A4E]).integers(lo, hi + 1))


def _policy_driver(path: str, suite: str, image_size):
    """The takeover checkpoint's `PolicyDriver`, loaded once per worker process."""
    import torch

    key = (path, suite, tuple(image_size))
    if key not in _DRIVERS:
        if multiprocessing.parent_process() is not None:  # a generator worker: one core each
            torch.set_num_threads(1)
        _DRIVERS[key] = PolicyDriver(path, suite, image_size)
    return _DRIVERS[key]


class DemonstrationController:
    """One demonstration as a `rollout.Controller` of one env: the takeover checkpoint drives the first
    ``policy_steps`` steps (as `saivla eval` drives it, torch seeded by the episode), then the scripted expert plans
    from the state reached and commands the rest, the env executing its targets plus the push offsets. Records the
    expert's part: states (and environment states), the expert's actions, the executed targets and the frames."""

    def __init__(self, seed: int, policy_steps: int, driver=None, offsets: np.ndarray | None = None,
                 environment_state: bool = False) -> None:  # fmt: skip
        self.seed, self.policy_steps, self.driver, self.offsets = seed, policy_steps, driver, offsets
        self.environment_state = environment_state
        self.expert = None
        self.states, self.actions, self.executed, self.pixels, self.env_states = [], [], [], [], []

    def reset(self, envs, observations, infos) -> None:
        if self.driver is not None:
            import torch

            torch.manual_seed(self.seed)
            self.driver.reset()

    def act(self, step, envs, observations, infos, running) -> np.ndarray:
        env, observation = envs[0], observations[0]
        if step < self.policy_steps:
            return self.driver.act(env, observation)[None]
        if self.expert is None:  # the expert takes over from the state the policy reached
            self.expert = ScriptedExpert(env)
            self.expert.reset()
        action = self.expert.act().astype(np.float32)
        executed = action if self.offsets is None else (action + self.offsets[step - self.policy_steps])
        self.states.append(observation["agent_pos"].copy())
        if self.environment_state:
            self.env_states.append(observation["environment_state"].copy())
        self.actions.append(action)
        self.executed.append(executed.astype(np.float32))
        self.pixels.append(observation["pixels"])
        return self.executed[-1][None]


def run_demonstration(job: tuple) -> dict:
    """One expert episode in a fresh env (worker process): frames, success, seed. With a perturbation the env
    executes the expert's targets plus `push_schedule`'s offsets; the recorded action stays the expert's. With a
    takeover (policy path, lo, hi) the policy drives first (`takeover_step` steps, unrecorded) and the expert's
    recovery from there is the episode (none when the policy's part ended it: success or diverged physics)."""
    suite, task_id, seed, image_size, wrist_cameras, wrist_size, *rest = job
    perturbation = rest[0] if rest else None
    takeover = rest[1] if len(rest) > 1 else None
    environment_state = bool(rest[2]) if len(rest) > 2 else False
    action_mode = rest[3] if len(rest) > 3 else "joint"
    os.environ.setdefault("MUJOCO_GL", "egl")

    env = SaiVLABimanualEnv(suite, task_id, *image_size, wrist_cameras=wrist_cameras, wrist_size=(wrist_size,) * 2,
                            environment_state=environment_state, action_mode=action_mode)  # fmt: skip
    horizon = env.spec_task.max_steps
    policy_steps, driver = 0, None
    if takeover is not None:
        path, lo, hi = takeover
        policy_steps, driver = takeover_step(seed, lo, hi), _policy_driver(path, suite, image_size)
    joints = [i for i, name in enumerate(STATE_NAMES) if "gripper" not in name]
    offsets = push_schedule(seed, horizon, perturbation, joints) if perturbation is not None else None
    controller = DemonstrationController(seed, policy_steps, driver, offsets, environment_state)
    (episode,) = run_episodes([env], controller, [seed], max_steps=policy_steps + horizon)
    expert_steps = len(controller.actions)
    policy_ended = takeover is not None and controller.expert is None  # ended during the policy's part
    info = episode.info if expert_steps else {}
    empty = np.zeros((0, env.action_space.shape[0]), dtype=np.float32)
    result = {
        "suite": suite,
        "task_id": task_id,
        "seed": seed,
        "success": bool(info.get("is_success", False)),
        "task": env.task_description,
        "states": np.stack(controller.states) if expert_steps else empty,
        "actions": np.stack(controller.actions) if expert_steps else empty,
        "executed": np.stack(controller.executed) if expert_steps else empty,  # = actions without pushes
        "pixels": controller.pixels,
        "meta": _sim_meta(env),
    }
    if environment_state:
        result["environment_state"] = controller.env_states
    if takeover is not None:
        steps = episode.steps - expert_steps
        result["takeover"] = {"policy_path": takeover[0], "policy_steps": steps, "policy_ended": policy_ended}
    env.close()
    return result


def _sim_meta(env) -> dict:

    return {**base_meta(env, motor_names(env.action_mode)), "action_mode": env.action_mode}


def _stratified_splits(episodes: list[dict], val_fraction: float) -> dict[str, list[int]]:
    splits: dict[str, list[int]] = {"train": [], "val": []}
    by_task: dict[tuple, list[dict]] = {}
    for episode in episodes:
        by_task.setdefault((episode["suite"], episode["task_id"]), []).append(episode)
    for group in by_task.values():
        n_val = round(val_fraction * len(group)) if len(group) > 1 else 0
        for position, episode in enumerate(group):
            episode["split"] = "val" if position >= len(group) - n_val else "train"
            splits[episode["split"]].append(episode["episode_index"])
    return {name: sorted(indices) for name, indices in splits.items()}


def generate_dataset(config: GeneratorConfig, command: str = "") -> dict:
    """Write the dataset; returns the meta it wrote (with ``generator`` statistics). One writer per dataset folder: a
    second generator on a folder another one is writing is refused (`utils.locks.exclusive_writer`)."""
    with exclusive_writer(config.root, "saivla generate"):
        return _generate_dataset(config, command)


def _generate_dataset(config: GeneratorConfig, command: str) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    features = dataset_features(
        config.image_size,
        config.wrist_cameras,
        config.wrist_size,
        config.video,
        config.environment_state,
        config.action_mode,
    )
    if config.resume and config.root.exists():
        if not (config.root / "meta" / "info.json").is_file():
            raise ValueError(
                f"{config.root} has no meta/info.json: a generator was killed while creating it, before its first "
                "episode. Delete the folder and run again without --resume."
            )
        restore_durable_point(config.root)  # a killed run's partial episodes and totals are dropped
    meta = load_saivla_meta(config.root) if config.resume and config.root.exists() else None
    if config.resume and config.root.exists():
        dataset = LeRobotDataset.resume(config.repo_id, root=config.root)
        if meta is None and dataset.meta.total_episodes:
            raise ValueError(
                f"{config.root} holds {dataset.meta.total_episodes} episodes but no meta/saivla.json, which records "
                "their seeds: a resume could record a seed twice. Restore the meta file, or write a new --root."
            )
        recorded_width = tuple(dataset.meta.features.get("action", {}).get("shape", ()))  # 16 joint / 14 EE
        if dataset.meta.features.keys() - {"timestamp", "frame_index", "episode_index", "index", "task_index"} != (
            features.keys()
        ) or recorded_width != tuple(features["action"]["shape"]):
            raise ValueError(
                f"{config.root} has features {sorted(dataset.meta.features)}, this run would write "
                f"{sorted(features)}; resume with the same --image-size / --wrist-cameras / --video / --action-mode / "
                "--environment-state."
            )
    else:
        dataset = LeRobotDataset.create(
            config.repo_id, 20, features, root=config.root, robot_type=SIM_ROBOT_TYPE, use_videos=config.video
        )
        save_durable_point(config.root)  # the empty dataset: a kill before the first durable point resumes from it
    recorded = (meta or {}).get("generator", {}).get("perturbation")
    if meta and meta.get("episodes") and recorded != _perturbation_meta(config):
        raise ValueError(
            f"{config.root} was generated with perturbation {recorded}; this run would add episodes with "
            f"{_perturbation_meta(config)}. Resume with the same --push-deg / --push-every / --push-steps, or write a "
            "new --root."
        )
    if meta is not None and "episodes" not in meta and dataset.meta.total_episodes:
        raise ValueError(
            f"{config.root} holds {dataset.meta.total_episodes} episodes that meta/saivla.json does not list (it was "
            "recorded by lerobot-record, not saivla generate), so their seeds and tasks are unknown; add episodes to a "
            "dataset written by saivla generate, or write a new --root."
        )
    meta = {"tasks": {}, "episodes": [], **(meta or {})}
    previous_generator = dict(meta.get("generator", {}))  # this run's statistics add to the earlier runs'
    episodes: list[dict] = meta["episodes"]
    used = {(e["suite"], e["task_id"], e["seed"]) for e in episodes}
    stats = {"attempts": 0, "failures": 0, "skipped_duplicate_seeds": 0, "policy_ended": 0, "written": 0}
    source = config.takeover_policy  # plain and takeover episodes (per checkpoint) are counted apart
    todo = []  # (suite, task_id, candidate seeds)
    for k, (suite, task_id) in enumerate((s, t) for s, ids in config.tasks.items() for t in ids):
        have = sum(1 for e in episodes if (e["suite"], e["task_id"]) == (suite, task_id)
                   and e.get("takeover", {}).get("policy_path") == source)  # fmt: skip
        wanted = config.episodes_per_suite.get(suite, config.episodes_per_task)
        base = config.seed_start + k * SEED_STRIDE
        candidates = []
        for seed in range(base, base + SEED_STRIDE):
            if len(candidates) >= (wanted - have) * config.max_attempts_per_episode:
                break
            if (suite, task_id, seed) in used:
                stats["skipped_duplicate_seeds"] += 1
                continue
            candidates.append(seed)
        if have < wanted:
            todo.append((suite, task_id, wanted - have, candidates))
    total = sum(need for *_, need, _ in todo)
    start = time.perf_counter()
    sim_meta = None
    interrupted = False
    since_durable = 0
    progress = tqdm(total=total, desc="episodes", unit="ep")

    def durable_point(dataset, interrupted: bool = False):
        """Finalize, write the meta file and record the durable point (`recording.durable`)."""
        dataset.finalize()
        if sim_meta is not None or meta.get("camera_calibration"):
            _update_meta(meta, config, sim_meta, stats, previous_generator, time.perf_counter() - start, command,
                         interrupted)  # fmt: skip
            write_saivla_meta(config.root, meta)
        save_durable_point(config.root)

    try:
        # Spawned workers (fork is unsafe in a process with threads, such as LeRobot's image writers); one
        # worker runs in this process.
        pool = (
            ProcessPoolExecutor(
                max_workers=config.workers, mp_context=multiprocessing.get_context("spawn"), initializer=end_with_parent
            )
            if config.workers > 1
            else None
        )
        mapper = pool.map if pool is not None else map
        with pool or contextlib.nullcontext():
            for suite, task_id, need, candidates in todo:
                written, cursor = 0, 0
                while written < need:
                    if cursor >= len(candidates):
                        raise RuntimeError(
                            f"{suite} task {task_id}: the expert failed too often ({stats['failures']} failures); "
                            f"raise --max-attempts-per-episode or check the task."
                        )
                    batch = candidates[cursor : cursor + max(1, min(2 * config.workers, need - written))]
                    cursor += len(batch)
                    jobs = [
                        (suite, task_id, s, config.image_size, config.wrist_cameras, config.wrist_size,
                         config.perturbation, config.takeover, config.environment_state, config.action_mode)
                        for s in batch
                    ]  # fmt: skip
                    for result in mapper(run_demonstration, jobs):
                        stats["attempts"] += 1
                        if written >= need:
                            break
                        if not len(result["actions"]):  # the policy's part ended the episode: nothing to record
                            stats["policy_ended"] += 1
                            continue
                        if not result["success"]:
                            stats["failures"] += 1
                            if not config.keep_failures:
                                continue
                        _write_episode(dataset, result, episodes)
                        sim_meta = result["meta"] if sim_meta is None else sim_meta
                        meta["tasks"].update(result["meta"]["tasks"])
                        if config.rerun_path is not None and len(episodes) == 1:
                            save_episode_recording(config.rerun_path, result, result["meta"]["camera_calibration"])
                        written += 1
                        stats["written"] += 1
                        progress.update(1)
                        since_durable += 1
                        if since_durable >= config.durable_every:  # what a kill -9 after this point keeps
                            durable_point(dataset)
                            dataset = LeRobotDataset.resume(config.repo_id, root=config.root)
                            since_durable = 0
    except KeyboardInterrupt:
        interrupted = True
        logger.warning("Interrupted: keeping the %d finished episodes; rerun with --resume to continue.", len(episodes))
    finally:
        progress.close()
        durable_point(dataset, interrupted)
    if interrupted:
        raise KeyboardInterrupt
    return meta


def _update_meta(meta: dict, config: GeneratorConfig, sim_meta: dict | None, stats: dict, previous: dict,
                 elapsed_s: float, command: str, interrupted: bool) -> None:  # fmt: skip
    """The meta file's sim fields, splits and generator statistics (this run's added to ``previous`` runs')."""
    meta.update({k: v for k, v in (sim_meta or {}).items() if k != "tasks"})
    meta["splits"] = _stratified_splits(meta["episodes"], config.val_fraction)
    perturbation, takeover = _perturbation_meta(config), _takeover_meta(config, stats["policy_ended"])
    this_call = {"command": command, "wall_s": elapsed_s, "attempts": stats["attempts"], "failures": stats["failures"],
                 "episodes_written": stats["written"], "perturbation": perturbation, "takeover": takeover,
                 "interrupted": interrupted}  # fmt: skip
    meta["generator"] = {
        "command": command,
        "wall_s": previous.get("wall_s", 0.0) + elapsed_s,
        "attempts": previous.get("attempts", 0) + stats["attempts"],
        "failures": previous.get("failures", 0) + stats["failures"],
        "skipped_duplicate_seeds": stats["skipped_duplicate_seeds"],
        "kept_failures": config.keep_failures,
        "perturbation": perturbation,
        "takeover": takeover,
        "interrupted": interrupted,
        "durable_every": config.durable_every,
        "calls": [*_earlier_calls(previous), this_call],  # each call's own statistics, oldest first
    }
    meta["teleoperation"] = {"source": "scripted_expert (saivla generate)", "rate_hz": 20}


def end_with_parent() -> None:
    """Worker initializer: the kernel kills this worker when the generator dies, ``kill -9`` included (Linux's
    PR_SET_PDEATHSIG; elsewhere the pool's own shutdown applies)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG


def _perturbation_meta(config: GeneratorConfig) -> dict | None:
    if config.perturbation is None:
        return None
    return {"kind": "dart_pushes", "push_deg": config.push_deg, "push_every": config.push_every,
            "push_steps": config.push_steps}  # fmt: skip


def _earlier_calls(previous: dict) -> list[dict]:
    """The call history before this call; a dataset written before the history was kept starts it with its one
    summary block (statistics summed over those calls, the last call's command)."""
    if "calls" in previous:
        return list(previous["calls"])
    if not previous:
        return []
    keys = ("command", "wall_s", "attempts", "failures", "perturbation", "takeover", "interrupted")
    return [{**{k: previous.get(k) for k in keys}, "summed_over_earlier_calls": True}]


def _takeover_meta(config: GeneratorConfig, policy_ended: int) -> dict | None:
    if config.takeover is None:
        return None
    return {"policy_path": config.takeover_policy, "policy_steps": list(config.takeover_steps),
            "policy_ended": policy_ended}  # fmt: skip


def _write_episode(dataset, result: dict, episodes: list[dict]) -> None:
    states, actions, pixels = result["states"], result["actions"], result["pixels"]
    for t in range(len(actions)):
        frame = {"observation.state": states[t], "action": actions[t], "task": result["task"]}
        if "environment_state" in result:
            frame["observation.environment_state"] = result["environment_state"][t]
        frame.update({f"observation.images.{camera}": image for camera, image in pixels[t].items()})
        dataset.add_frame(frame)
    dataset.save_episode()
    episodes.append(
        {
            "episode_index": dataset.meta.total_episodes - 1,
            "suite": result["suite"],
            "task_id": result["task_id"],
            "seed": result["seed"],
            "success": result["success"],
            "length": len(actions),
            **({"takeover": result["takeover"]} if "takeover" in result else {}),
        }
    )
