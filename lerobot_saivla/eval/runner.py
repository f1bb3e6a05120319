"""Compute-aware evaluation of a LeRobot checkpoint (saivla, ACT, diffusion, ...) on the bimanual sim suites.

R randomized runs per task (default 5; the paper averages 5 and reports no dispersion, we report mean ± std over
runs), batched vector envs, resumable: every finished episode is appended to ``episodes.jsonl`` and a rerun skips
it. Writes ``results.json``, ``results.md`` and PNG plots (success and SR_cn per task, jitter histogram, latency
breakdown) to the output folder.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import ACTION

from lerobot_saivla.envs.configs import EVAL_SEED_LIMIT, SaiVLABimanualEnvConfig
from lerobot_saivla.eval.metrics import (
    CLAMP_KEYS,
    PROGRESS_KEYS,
    EpisodeMetrics,
    compute_budget,
    compute_normalized_success,
    mean_std,
    success_rate,
)
from lerobot_saivla.eval.probe import PolicyProbe
from lerobot_saivla.eval.rerun_log import RolloutLogger
from lerobot_saivla.eval.showcase import FIRST_SUCCESS_FILE, EpisodeRecorder, save_first_success
from lerobot_saivla.robot.model import ARM_JOINT_DIMS, CONTROL_FPS, STATE_NAMES, action_mode_of
from lerobot_saivla.roi import ROI_BOXES_KEY, ROI_CONFIDENCE_KEY, ROI_VISIBILITY_KEY
from lerobot_saivla.rollout import run_episodes, stack_observations
from lerobot_saivla.utils.io import atomic_savefig, atomic_write, atomic_write_json
from lerobot_saivla.utils.locks import exclusive_writer

logger = logging.getLogger(__name__)

# Per-episode values summarised as a median over each run's episodes (None where a task has none).
MEDIAN_KEYS = ("position_error", "orientation_error", *(name for name, _ in PROGRESS_KEYS.values()))

EPISODES_FILE = "episodes.jsonl"
SETTINGS_FILE = "eval_settings.json"  # what the episodes in EPISODES_FILE were produced with (checked on resume)


@dataclass
class EvalConfig:
    policy_path: str  # checkpoint folder (…/pretrained_model) or Hub id
    output_dir: Path
    suites: dict[str, list[int]] = field(default_factory=lambda: {"put_in_pot": [0]})
    runs: int = 5
    episodes: int = 10  # per task and run
    batch_size: int = 2  # vector envs per task
    image_size: tuple[int, int] = (256, 256)
    seed: int = 0
    episode_length: int | None = None  # horizon override (steps)
    revision: str | None = None
    device: str = "cpu"
    policy_overrides: dict = field(default_factory=dict)  # config fields changed before the policy is built
    rerun_path: Path | None = None  # save a Rerun recording of the first ``rerun_episodes`` episodes (env 0)
    rerun_episodes: int = 1
    first_success_dir: Path | None = None  # keep the first successful episode run here (strip PNG + Rerun, `showcase`)
    roi_occlusion: bool = True  # saivla with ROIs: the sim's depth + segmentation buffers give the occlusion term

    def __post_init__(self) -> None:
        self.output_dir = Path(self.output_dir)
        if self.runs < 1 or self.episodes < 1 or self.batch_size < 1:
            raise ValueError(f"runs, episodes and batch_size must be ≥ 1, got {self.runs}, {self.episodes}, "
                             f"{self.batch_size}.")  # fmt: skip
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(
                f"episode_length must be ≥ 1 step, got {self.episode_length}; leave it unset for the task's horizon."
            )
        if self.seed + 1000 * self.runs + self.episodes >= EVAL_SEED_LIMIT:
            raise ValueError(f"Evaluation seeds must stay below {EVAL_SEED_LIMIT} (the generators' range).")

    def episode_seed(self, run: int, episode: int) -> int:
        return self.seed + 1000 * run + episode


def check_policy_path(path) -> str:
    """``path`` as a string if it is a checkpoint folder (made absolute) or may be a Hub repo id; else a clear error."""
    path = str(path)
    if Path(path).exists():
        return str(Path(path).resolve())
    if path.startswith((".", "/", "~")) or path.count("/") != 1:
        raise FileNotFoundError(
            f"No checkpoint folder at {path!r} (and it is not a Hub repo id <user>/<name>). Pass the "
            "`pretrained_model` folder of a training run, e.g. outputs/train/<run>/checkpoints/last/pretrained_model."
        )
    return path


def needs_environment_state(policy_config) -> bool:
    """Whether a policy (its config) reads `observation.environment_state`: the env must then provide it."""
    from lerobot.utils.constants import OBS_ENV_STATE

    return OBS_ENV_STATE in (policy_config.input_features or {})


def checkpoint_action_mode(config: EvalConfig) -> str:
    """The sim action mode a checkpoint acts in, from its action width: 14 → "end_effector", else "joint"."""
    import lerobot.policies  # noqa: F401  (registers LeRobot's own policy configs: an ACT checkpoint's type)
    from lerobot.configs.policies import PreTrainedConfig

    check_policy_path(config.policy_path)
    action = (PreTrainedConfig.from_pretrained(config.policy_path, revision=config.revision).output_features or {}).get(
        ACTION
    )
    return "joint" if action is None or len(action.shape) != 1 else action_mode_of(action.shape[0])


def load_policy(config: EvalConfig, env_config):
    """Policy + its processors + the env processors, as lerobot-eval builds them."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    check_policy_path(config.policy_path)
    policy_config = PreTrainedConfig.from_pretrained(config.policy_path, revision=config.revision)
    policy_config.pretrained_path = config.policy_path
    policy_config.pretrained_revision = config.revision
    policy_config.device = config.device
    for name, value in config.policy_overrides.items():
        if not hasattr(policy_config, name):
            raise ValueError(f"{type(policy_config).__name__} has no field {name!r} to override.")
        setattr(policy_config, name, tuple(value) if isinstance(getattr(policy_config, name), tuple) else value)
    policy = make_policy(policy_config, env_cfg=env_config)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=policy_config,
        pretrained_path=config.policy_path,
        pretrained_revision=config.revision,
        preprocessor_overrides={"device_processor": {"device": config.device}},
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_config, policy_cfg=policy_config)
    return policy, preprocessor, postprocessor, env_pre, env_post


def episode_key(record: dict) -> tuple:
    """What identifies an evaluated episode: (suite, task id, run, episode)."""
    return record.get("suite"), record.get("task_id"), record.get("run"), record.get("episode")


def read_episodes(path: Path) -> list[dict]:
    """The finished episodes, each once: a last line cut by a kill is dropped (that episode is evaluated again), and
    an episode recorded twice (by two evaluations that wrote one folder before it had a writer lock) counts once."""
    if not path.exists():
        return []
    records, seen, repeated = [], set(), 0
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            logger.warning("Ignoring a damaged line of %s (an interrupted write): %.60s", path, line)
            continue
        if episode_key(record) in seen:
            repeated += 1
            continue
        seen.add(episode_key(record))
        records.append(record)
    if repeated:
        logger.warning("%s records %d episodes more than once; each counts once (the first record).", path, repeated)
    return records


def _check_settings(config: EvalConfig) -> None:
    """Refuse to resume ``output_dir`` with other settings than its episodes were produced with."""
    local = Path(config.policy_path)  # a local checkpoint by its real folder: `checkpoints/last` moves on
    resolved = str(local.resolve()) if local.exists() else str(config.policy_path)
    settings = json.loads(json.dumps({"policy_path": str(config.policy_path), "policy_resolved": resolved,
                                      "revision": config.revision,
                                      "policy_overrides": config.policy_overrides, "seed": config.seed,
                                      "image_size": list(config.image_size),
                                      "episode_length": config.episode_length}))  # fmt: skip
    path = config.output_dir / SETTINGS_FILE
    if path.is_file():
        saved = json.loads(path.read_text())
        # Settings a folder's file predates are not compared (it was written before they were recorded).
        changed = {k: (saved[k], v) for k, v in settings.items() if k in saved and saved[k] != v}
        if "policy_resolved" in saved and "policy_resolved" not in changed:
            changed.pop("policy_path", None)  # the same checkpoint folder by another name (`last` vs its step)
        if changed and (config.output_dir / EPISODES_FILE).exists():
            differences = "; ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in changed.items())
            raise ValueError(
                f"{config.output_dir} holds episodes evaluated with other settings ({differences}); a resume would "
                f"mix them. Use another --output-dir, or delete {EPISODES_FILE} there to start over."
            )
    atomic_write_json(path, settings)


def _repair(path: Path) -> list[dict]:
    """Rewrite ``path`` with its whole records only, so that appends start on a fresh line."""
    records = read_episodes(path)
    if path.exists():
        atomic_write(path, lambda file: file.write("".join(json.dumps(r) + "\n" for r in records)))
    return records


def _append(path: Path, records: list[dict]) -> None:
    with open(path, "a") as file:
        for record in records:
            file.write(json.dumps(record) + "\n")
        file.flush()
        os.fsync(file.fileno())


def policy_inputs(observation: dict, tasks: list[str], info: dict, preprocessor, env_pre) -> dict:
    """A batched env observation → the policy's preprocessed batch, as lerobot-eval builds it, plus the sim's ROI
    visibility (B, 2) when the env reports it (the occlusion term of the ROI confidence)."""
    from lerobot.envs.utils import preprocess_observation

    batch = preprocess_observation(observation)
    batch["task"] = tasks
    if "roi_visibility" in info:
        batch[ROI_VISIBILITY_KEY] = torch.as_tensor(np.asarray(info["roi_visibility"]), dtype=torch.float32)
    return preprocessor(env_pre(batch))


def decodes_next_step(policy) -> bool:
    """Whether the policy's next `select_action` decodes a new chunk (saivla: its executor's chunk is used up;
    policies without that state are assumed to decode on every step)."""
    executor = getattr(policy, "executor", None)
    return bool(getattr(executor, "needs_chunk", True))


def inference_context(policy) -> contextlib.ExitStack:
    """`torch.inference_mode`, plus autocast on the policy's device when its config asks for mixed precision
    (``use_amp``), as `lerobot-eval` runs a policy: a checkpoint trained with ``--policy.use_amp=true`` is evaluated
    at the precision it was trained in."""
    stack = contextlib.ExitStack()
    stack.enter_context(torch.inference_mode())
    if getattr(policy.config, "use_amp", False):
        stack.enter_context(torch.autocast(device_type=torch.device(policy.config.device or "cpu").type))
    return stack


def batch_of_one(observation: dict) -> dict:
    """One env's observation → a batch of one (nested dicts kept)."""
    return {key: batch_of_one(value) if isinstance(value, dict) else value[None] for key, value in observation.items()}


class PolicyDriver:
    """A checkpoint (saivla, ACT, …) driving one unwrapped `SaiVLABimanualEnv` step by step, processed exactly as
    `rollout_batch` processes a vector env (policy and env processors; the sim's ROI visibility where saivla decodes a
    chunk). Used where the policy shares an episode with something else (the expert taking over, DAgger labels).
    A checkpoint that reads the environment state (`needs_environment_state`) needs an env built with
    ``environment_state=True``.

    Args:
        policy_path: a `pretrained_model` folder or Hub id.
        suite: the env suite (its env processors).
        image_size: the env's main-view size (H, W) the policy is fed.
        policy_overrides: config fields changed before the policy is built (as `saivla eval --policy-override`).
    """

    def __init__(self, policy_path, suite: str, image_size=(256, 256), device: str = "cpu",
                 policy_overrides: dict | None = None) -> None:  # fmt: skip
        config = EvalConfig(policy_path=str(policy_path), output_dir=Path("unused"), suites={suite: [0]},
                            device=device, policy_overrides=dict(policy_overrides or {}))  # fmt: skip
        env_config = SaiVLABimanualEnvConfig(task=suite, observation_height=image_size[0],
                                             observation_width=image_size[1],
                                             action_mode=checkpoint_action_mode(config))  # fmt: skip
        self.policy, *self.processors = load_policy(config, env_config)
        self.roi_visibility = config.roi_occlusion and bool(getattr(self.policy, "use_roi", False))

    def reset(self) -> None:
        self.policy.reset()

    def act(self, env, observation: dict) -> np.ndarray:
        """The (16,) target the policy sends for ``observation`` (``env``'s latest)."""
        preprocessor, postprocessor, env_pre, env_post = self.processors
        info = {}
        if self.roi_visibility and decodes_next_step(self.policy):
            info["roi_visibility"] = env.hand_visibility()[None]  # (1, 2)
        with inference_context(self.policy):
            batch = policy_inputs(batch_of_one(observation), [env.task_description], info, preprocessor, env_pre)
            action = env_post({"action": postprocessor(self.policy.select_action(batch))})["action"]
        return action[0].to("cpu", torch.float32).numpy()


class PolicyController:
    """A policy and its processors as a `rollout.Controller` for a batch of sim envs, processed as `lerobot-eval`
    processes a vector env (one batched `select_action` per step for all envs, ended ones included as placeholder
    rows, as a vector env would keep stepping them).

    ``roi_visibility``: ask the sim for each hand's unoccluded fraction (depth + segmentation renders, ~4× an env
    step) on the steps that need it only: where the policy decodes a chunk, the only time it reads the ROI
    confidence, and every step of a Rerun-logged episode (its confidence plot). ``rerun`` (a `RolloutLogger`) logs
    env 0."""

    def __init__(self, policy, processors, probe: PolicyProbe | None = None, rerun=None,
                 roi_visibility: bool = False) -> None:  # fmt: skip
        self.policy, self.processors, self.probe = policy, processors, probe
        self.rerun, self.roi_visibility = rerun, roi_visibility
        self._last_target = None  # env 0's previous target (the Rerun log's executed delta)

    def reset(self, envs, observations, infos) -> None:
        self.policy.reset()
        self._last_target = np.asarray(observations[0]["agent_pos"], dtype=np.float64)

    def act(self, step, envs, observations, infos, running) -> np.ndarray:
        preprocessor, postprocessor, env_pre, env_post = self.processors
        logging_step = self.rerun is not None and self.rerun.active and bool(running[0])
        info = {}
        if self.roi_visibility and (logging_step or decodes_next_step(self.policy)):
            info["roi_visibility"] = np.stack([env.get_wrapper_attr("hand_visibility")() for env in envs])  # (B, 2)
        tasks = [env.get_wrapper_attr("task_description") for env in envs]
        batch = policy_inputs(stack_observations(observations), tasks, info, preprocessor, env_pre)
        with inference_context(self.policy):
            action = self.policy.select_action(batch)
        action = env_post({"action": postprocessor(action)})["action"]
        action = action.to("cpu", torch.float32).numpy()  # float32 also from a bf16-autocast policy
        if logging_step:
            image = np.asarray(observations[0]["pixels"]["main"])
            rois = (batch[ROI_BOXES_KEY][0], batch[ROI_CONFIDENCE_KEY][0]) if ROI_BOXES_KEY in batch else None
            self.rerun.log_step(step, image, action[0] - self._last_target, self.probe, self.policy, rois)
            self._last_target = action[0].astype(np.float64)
        return action


def rollout_batch(
    env,
    policy,
    processors,
    seeds: list[int],
    probe: PolicyProbe,
    joint_dims,
    fps: int,
    rerun=None,
    roi_visibility: bool = False,
    observers=(),
) -> list[dict]:
    """Run one batch of episodes of a vector env (its ``envs``, stepped by `rollout.run_episodes`) to the end;
    per-episode metrics (`EpisodeMetrics`). ``rerun`` (a `RolloutLogger`) logs env 0; ``roi_visibility``: see
    `PolicyController`; ``observers`` also see every step (e.g. `showcase.EpisodeRecorder`)."""
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION

    envs = list(env.envs)
    controller = PolicyController(policy, processors, probe, rerun, roi_visibility)
    metrics = EpisodeMetrics(len(envs), joint_dims, fps)
    episodes = run_episodes(envs, controller, seeds, max_steps=env.call("_max_episode_steps")[0],
                            options={NEW_ROLLOUT_OPTION: True}, observers=[metrics, *observers])  # fmt: skip
    return metrics.records(episodes)


def evaluate(config: EvalConfig, progress: bool = True) -> dict:
    """Run (or resume) the evaluation and write its reports; returns the results dict. One writer per output folder:
    a second evaluation into a folder another one is writing is refused (`utils.locks.exclusive_writer`)."""
    with exclusive_writer(config.output_dir, "saivla eval"):
        return _evaluate(config, progress)


def _evaluate(config: EvalConfig, progress: bool) -> dict:
    from tqdm import tqdm

    os.environ.setdefault("MUJOCO_GL", "egl")
    config.output_dir.mkdir(parents=True, exist_ok=True)
    episodes_path = config.output_dir / EPISODES_FILE
    _check_settings(config)
    done = {episode_key(r) for r in _repair(episodes_path)}
    action_mode = checkpoint_action_mode(config)  # the envs act in the checkpoint's action layout
    env_config = SaiVLABimanualEnvConfig(
        task=",".join(config.suites), observation_height=config.image_size[0],
        observation_width=config.image_size[1], episode_length=config.episode_length, action_mode=action_mode,
    )  # fmt: skip
    policy, *processors = load_policy(config, env_config)
    environment_state = needs_environment_state(policy.config)  # the envs below then provide it
    roi_visibility = config.roi_occlusion and bool(getattr(policy, "use_roi", False))
    probe = PolicyProbe(policy)
    jobs = [
        (suite, task_id, run, list(range(first, min(first + config.batch_size, config.episodes))))
        for suite, ids in config.suites.items()
        for task_id in ids
        for run in range(config.runs)
        for first in range(0, config.episodes, config.batch_size)
    ]
    jobs = [(s, t, r, [e for e in eps if (s, t, r, e) not in done]) for s, t, r, eps in jobs]
    jobs = [job for job in jobs if job[3]]
    total = config.runs * config.episodes * sum(len(ids) for ids in config.suites.values())
    bar = tqdm(total=total, initial=total - sum(len(j[3]) for j in jobs), desc="eval episodes", disable=not progress)
    envs_cache = {}
    timing = {"env_steps": 0, "wall_s": 0.0}
    rerun = None
    if config.rerun_path is not None:
        rerun = RolloutLogger(config.rerun_path, config.rerun_episodes)
    first_success = _first_success(config)
    for suite, task_id, run, episodes in jobs:
        key = (suite, task_id, len(episodes))
        if key not in envs_cache:
            one = SaiVLABimanualEnvConfig(task=suite, task_ids=[task_id], observation_height=config.image_size[0],
                         observation_width=config.image_size[1], episode_length=config.episode_length,
                         environment_state=environment_state, action_mode=action_mode)  # fmt: skip
            envs_cache[key] = one.create_envs(len(episodes))[suite][task_id]
        env = envs_cache[key]
        seeds = [config.episode_seed(run, e) for e in episodes]
        start = time.perf_counter()
        if rerun is not None:
            rerun.start_episode(f"{suite}_{task_id}_run{run}_seed{seeds[0]}")
        recorder = EpisodeRecorder(len(episodes)) if config.first_success_dir and first_success is None else None
        records = rollout_batch(
            env, policy, processors, seeds, probe, ARM_JOINT_DIMS, CONTROL_FPS, rerun, roi_visibility,
            observers=[recorder] if recorder else (),
        )  # fmt: skip
        timing["wall_s"] += time.perf_counter() - start
        timing["env_steps"] += sum(r["steps"] for r in records)
        for b, (record, episode) in enumerate(zip(records, episodes, strict=True)):
            record.update(suite=suite, task_id=task_id, run=run, episode=episode)
            if recorder is not None and first_success is None and record["success"]:
                first_success = save_first_success(
                    config.first_success_dir, record, recorder.episode(b), recorder.calibrations[b]
                )
        _append(episodes_path, records)
        bar.update(len(records))
    bar.close()
    if rerun is not None:
        rerun.close()
    for env in envs_cache.values():
        env.close()
    previous = config.output_dir / "results.json"
    previous_compute = json.loads(previous.read_text())["compute"] if previous.is_file() else None
    results = aggregate(config, policy, probe, CONTROL_FPS, previous_compute)
    results["probe_wall"] = timing
    if config.first_success_dir is not None:
        results["first_success"] = first_success  # None: no episode run with the recorder on succeeded
    write_reports(config.output_dir, results)
    return results


def _first_success(config: EvalConfig) -> dict | None:
    """The first successful episode already kept in ``config.first_success_dir`` (by an interrupted run of this
    evaluation), else None. Only episodes run with the recorder on are kept: a resumed evaluation does not replay
    the successes it skips."""
    if config.first_success_dir is None:
        return None
    path = Path(config.first_success_dir) / FIRST_SUCCESS_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def aggregate(config: EvalConfig, policy, probe: PolicyProbe, fps: int, previous_compute: dict | None = None) -> dict:
    """Per task and suite: mean ± std over runs of success, jitter, jerk, interventions, errors; latency, FLOPs,
    f_fwd, f_eff, C and SR_cn. FLOPs and latency are measured by ``probe`` on this invocation's forwards; when a
    resumed evaluation had nothing left to run, they are ``previous_compute`` (the last report's)."""
    records = read_episodes(config.output_dir / EPISODES_FILE)
    records = [r for r in records if r["suite"] in config.suites and r["task_id"] in config.suites[r["suite"]]]
    older = sum("hand_saturation_rate" not in r for r in records)
    if older:
        logger.warning(
            "%d of %d episodes of %s were recorded before safety interventions and the hands' saturation were "
            "counted apart: their intervention_rate includes hands clipped at fully open / closed. Evaluate into a "
            "fresh --output-dir for one definition throughout.", older, len(records), config.output_dir,
        )  # fmt: skip
    policy_config = policy.config
    steps_per_forward = int(getattr(policy_config, "n_action_steps", 1) or 1)
    interval = int(policy_config.cerebrum_interval) if probe.is_saivla else None
    f_fwd = fps / steps_per_forward
    if previous_compute is not None and not any(probe.calls.values()):
        compute = previous_compute  # every episode was already evaluated: nothing was measured now
    else:
        flops_brain = float(probe.flops_per_sample["cerebrum"] or 0.0)
        flops_cere = float(probe.flops_per_sample["cerebellum"] or 0.0)
        budget = compute_budget(f_fwd, interval, flops_brain, flops_cere, fps)
        latency = {
            role: {
                "median_ms_per_call": 1000 * statistics.median(values) if values else None,
                "calls": probe.calls[role],
                "batch": statistics.median(probe.batch[role]) if probe.batch[role] else None,
            }
            for role, values in probe.latency_s.items()
        }
        compute = {
            "f_fwd": f_fwd,
            "f_eff": steps_per_forward * f_fwd,
            "steps_per_forward": steps_per_forward,
            "cerebrum_interval": interval,
            "flops_brain_once": flops_brain,
            "flops_cere_per_fwd": flops_cere,
            **budget,
            "latency": latency,
        }
    tasks = {}
    for suite, ids in config.suites.items():
        for task_id in ids:
            mine = [r for r in records if r["suite"] == suite and r["task_id"] == task_id]
            per_run = {}
            for run in sorted({r["run"] for r in mine}):
                episodes = [r for r in mine if r["run"] == run]
                per_run[run] = {
                    "success": success_rate([r["success"] for r in episodes]),
                    "jitter": statistics.mean(r["jitter"] for r in episodes),
                    "jerk": statistics.mean(r["jerk"]["mean_abs"] for r in episodes),
                    "intervention_rate": statistics.mean(r["intervention_rate"] for r in episodes),
                    # Recorded since the safety / saturation split; None for episodes of an older evaluation.
                    "hand_saturation_rate": _mean(episodes, "hand_saturation_rate"),
                    **{f"{key}_median": _median(episodes, key) for key in MEDIAN_KEYS},
                    "episodes": len(episodes),
                }
            metrics = ["success", "jitter", "jerk", "intervention_rate", "hand_saturation_rate",
                       *(f"{key}_median" for key in MEDIAN_KEYS)]  # fmt: skip
            summary = {metric: mean_std([run[metric] for run in per_run.values()]) for metric in metrics}
            summary["error_distribution"] = _error_distribution(mine)
            summary["safety_clamps_per_dim"] = _clamps_per_dim(mine)
            budget = compute["C_flops_per_s"]
            sr_cn = (
                [compute_normalized_success(run["success"], budget) for run in per_run.values()] if budget > 0 else []
            )
            summary["sr_cn"] = mean_std(sr_cn)
            tasks[f"{suite}/{task_id}"] = {"suite": suite, "task_id": task_id, "runs": per_run, "summary": summary}
    return {
        "policy": config.policy_path,
        "policy_type": policy_config.type,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
        "policy_overrides": config.policy_overrides,
        "compute": compute,
        "tasks": tasks,
        "jitter_per_episode": [r["jitter"] for r in records],
        "episodes_before_saturation_split": older,
    }


def _mean(episodes: list[dict], key: str) -> float | None:
    return _over(episodes, key, statistics.mean)


def _median(episodes: list[dict], key: str) -> float | None:
    return _over(episodes, key, statistics.median)


def _over(episodes: list[dict], key: str, statistic) -> float | None:
    """``statistic`` of ``key`` over the episodes that recorded it; None where none did."""
    values = [r[key] for r in episodes if r.get(key) is not None]
    return statistic(values) if values else None


def _clamps_per_dim(episodes: list[dict]) -> dict:
    """Per safety clip (joint limit, speed bound): {dimension name: mean over episodes of its rate of steps}, for
    the episodes that recorded it (evaluations since the per-dimension split; empty before)."""
    clamps = {}
    for name in CLAMP_KEYS.values():
        rates = [r[name] for r in episodes if r.get(name) is not None]
        if rates:
            clamps[name] = dict(zip(STATE_NAMES, np.mean(rates, axis=0).tolist(), strict=True))
    return clamps


def _error_distribution(episodes: list[dict]) -> dict:
    """Position (m) and orientation (rad) errors of all episodes of a precision task: p10 / p50 / p90 / max."""
    distribution = {}
    for key in ("position_error", "orientation_error"):
        values = np.array([r[key] for r in episodes if r.get(key) is not None], dtype=float)
        if len(values):
            p10, p50, p90 = np.percentile(values, [10, 50, 90])
            distribution[key] = {"p10": p10, "p50": p50, "p90": p90, "max": float(values.max()), "n": len(values)}
    return distribution


def format_mean_std(stat: dict, scale: float = 1.0, digits: int = 2) -> str:
    """``mean ± std`` of a `mean_std` dict times ``scale``, or "–" when it has no (finite) values."""
    if not stat or stat.get("n", 0) == 0 or stat["mean"] != stat["mean"]:
        return "–"
    return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['std']:.{digits}f}"


def write_reports(output_dir: Path, results: dict) -> None:
    atomic_write_json(output_dir / "results.json", results)
    compute = results["compute"]
    lines = [
        f"# Evaluation of `{results['policy']}` ({results['policy_type']})",
        "",
        f"{results['config']['runs']} runs × {results['config']['episodes']} episodes per task, main view "
        f"{results['config']['image_size'][0]}×{results['config']['image_size'][1]}; mean ± std over runs.",
        "",
        "| task | success % | jitter | jerk rad/s³ | interventions % | position error cm (median) "
        "| yaw error ° (median) | SR_cn per TFLOP/s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, task in results["tasks"].items():
        s = task["summary"]
        cells = [
            format_mean_std(s["success"], 100, 1),
            format_mean_std(s["jitter"], 1, 3),
            format_mean_std(s["jerk"], 1, 1),
            format_mean_std(s["intervention_rate"], 100, 1),
            format_mean_std(s["position_error_median"], 100, 2),
            format_mean_std(s["orientation_error_median"], 57.29578, 2),
            format_mean_std(s["sr_cn"], 1, 3),
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Progress short of success (medians over episodes, cm): the closer grasp centre's closest approach to the "
        "object, how far the object moved on the table and how high it was lifted.",
        "",
        "| task | closest approach cm | object moved cm | object lifted cm |",
        "| --- | --- | --- | --- |",
    ]
    for name, task in results["tasks"].items():
        cells = [
            format_mean_std(task["summary"].get(f"{name}_median", {}), 100, 1) for name, _ in PROGRESS_KEYS.values()
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += _clamp_lines(results)
    latency = compute["latency"]

    def ms(role):
        value = latency[role]["median_ms_per_call"]
        if value is None:
            return "–"
        return f"{value:.1f} ms (batch {latency[role]['batch']:.0f}, {latency[role]['calls']} calls)"

    lines += [
        "",
        "| compute | value |",
        "| --- | --- |",
        f"| f_fwd (forwards / s of control) | {compute['f_fwd']:.2f} Hz |",
        f"| f_eff ≈ K · f_fwd | {compute['f_eff']:.1f} Hz |",
        f"| Cerebrum once-call latency | {ms('cerebrum')} |",
        f"| Cerebellum per-forward latency | {ms('cerebellum')} |",
        f"| FLOPs per Cerebrum call (per sample) | {compute['flops_brain_once'] / 1e9:.3f} GFLOP |",
        f"| FLOPs per Cerebellum forward (per sample) | {compute['flops_cere_per_fwd'] / 1e9:.3f} GFLOP |",
        f"| C = (f_fwd / N) · FLOPs_brain + f_fwd · FLOPs_cere | {compute['C_flops_per_s'] / 1e9:.3f} GFLOP/s |",
        f"| paper's literal C = FLOPs_brain / N + f · FLOPs_cere_per_step | {compute['C_paper_literal'] / 1e9:.3f} "
        "(GFLOP, mixed units) |",
    ]
    atomic_write(output_dir / "results.md", lambda file: file.write("\n".join(lines) + "\n"))
    plot_results(output_dir, results)


def _clamp_lines(results: dict, threshold: float = 0.01) -> list[str]:
    """Markdown: per task, the dimensions the safety clip held on ≥ ``threshold`` of the steps (mean over
    episodes), largest first — which joint runs into its limit, which one moves at its speed bound."""
    lines = ["", "Safety clamps by dimension (% of steps, mean over episodes; ≥ 1 % shown):", "",
             "| task | at a joint limit | at the speed bound |", "| --- | --- | --- |"]  # fmt: skip
    rows = 0
    for name, task in results["tasks"].items():
        clamps = task["summary"].get("safety_clamps_per_dim") or {}
        if not clamps:
            continue
        cells = []
        for key in CLAMP_KEYS.values():
            rates = sorted(clamps.get(key, {}).items(), key=lambda item: -item[1])
            cells.append(", ".join(f"{dim} {100 * rate:.1f}" for dim, rate in rates if rate >= threshold) or "–")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        rows += 1
    return lines if rows else []


def plot_results(output_dir: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["tasks"])
    summaries = [results["tasks"][n]["summary"] for n in names]
    figure, axes = plt.subplots(1, 2, figsize=(max(6, 1.2 * len(names) + 4), 3.5))
    x = np.arange(len(names))
    axes[0].bar(x, [100 * s["success"]["mean"] for s in summaries], yerr=[100 * s["success"]["std"] for s in summaries])
    axes[0].set(xticks=x, xticklabels=names, ylabel="success % (mean ± std over runs)", ylim=(0, 105))
    axes[1].bar(x, [s["sr_cn"]["mean"] for s in summaries], yerr=[s["sr_cn"]["std"] for s in summaries], color="C2")
    axes[1].set(xticks=x, xticklabels=names, ylabel="SR_cn (success per TFLOP/s)")
    for axis in axes:
        axis.tick_params(axis="x", rotation=30)
    figure.tight_layout()
    atomic_savefig(figure, output_dir / "success.png", dpi=80)
    plt.close(figure)

    figure, axis = plt.subplots(figsize=(5, 3.5))
    axis.hist(results["jitter_per_episode"], bins=20, color="C1")
    axis.set(xlabel="jitter rate (sign flips per step and joint)", ylabel="episodes")
    figure.tight_layout()
    atomic_savefig(figure, output_dir / "jitter_hist.png", dpi=80)
    plt.close(figure)

    compute = results["compute"]
    latency = compute["latency"]
    labels, per_call, per_step = [], [], []
    for role, every in (("cerebrum", (compute["cerebrum_interval"] or 0) * compute["steps_per_forward"]),
                        ("cerebellum", compute["steps_per_forward"])):  # fmt: skip
        value = latency[role]["median_ms_per_call"]
        if value is None:
            continue
        labels.append(role)
        per_call.append(value)
        per_step.append(value / every if every else 0.0)
    figure, axes = plt.subplots(1, 2, figsize=(7, 3.2))
    axes[0].bar(labels, per_call, color=["C4", "C0"][: len(labels)])
    axes[0].set(ylabel="ms per call (batched envs)", title="latency per call")
    axes[1].bar(labels, per_step, color=["C4", "C0"][: len(labels)])
    axes[1].set(ylabel="ms per control step", title="amortized per control step")
    figure.tight_layout()
    atomic_savefig(figure, output_dir / "latency.png", dpi=80)
    plt.close(figure)
