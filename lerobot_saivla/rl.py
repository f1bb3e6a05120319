"""Cerebellum-only reinforcement learning in the sim (paper Appendix "Cerebellum-only RL protocol").

The Cerebrum and the Pons stay frozen (no gradients, bit-identical afterwards); only the Cerebellum (or only its
ParaCAT head) is fine-tuned from a behaviour-cloned checkpoint with a clipped policy-gradient objective (PPO-style,
value-free: returns normalized across the batch of envs at each chunk) over the factorised categorical distribution
of the K×D ternary decisions, plus a KL penalty to the frozen BC policy.

Rollouts (``RLConfig.rollout``): each chunk, one ternary decision per (step, dim) is sampled and executed in the
checkpoint's action mode (joint targets, or grasp-centre poses the env maps by IK). ``"executor"`` (default) samples
from the head's class frequencies, softmax(o / τ − log w) with the loss's class weights w divided out (the
distribution whose mean the deployed sigma-delta decoder executes), and plays the sampled decisions through the
policy's own `TernaryExecutor` (anchoring on the measured state, EMA, anti-windup): the rollouts are the deployed
controller with exploration (``exploration_temperature`` < 1 sharpens the sampling: at 1, i.i.d. samples of every
dimension at every step make the policy fail where it deploys well). ``"integrate"`` (the first version) samples
softmax(o / τ) and moves the targets by ±δ per step from the last accepted command, without the executor.
The env enforces the safety bounds (joint limits, a maximum target change per step: a velocity bound; with ternary
steps the acceleration is bounded by 2δ per step²). The Cerebrum runs once every N chunks, as at inference. Rewards:
`reward.chunk_reward` (success bonus, progress on the task's error, jerk and jitter penalties on the accepted joint
targets, a mild cost per GFLOP of the forwards), weighted by `RLConfig`'s ``reward_*`` fields.

Checkpoints are written in the LeRobot format (policy + the source checkpoint's processors), so `lerobot-eval` and
`saivla eval` load them unchanged.
"""

from __future__ import annotations

import copy
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_saivla.checkpoint import CONFIG_FILE, RL_CONFIG_FILE, TRAIN_CONFIG_FILE, WEIGHTS_FILE, required_files
from lerobot_saivla.configuration_saivla import episode_memory_options
from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
from lerobot_saivla.eval.probe import PolicyProbe
from lerobot_saivla.eval.runner import (
    EvalConfig,
    checkpoint_action_mode,
    load_policy,
    needs_environment_state,
    policy_inputs,
)
from lerobot_saivla.reward import chunk_reward, initial_history, task_error
from lerobot_saivla.rollout import run_episodes
from lerobot_saivla.utils.io import atomic_savefig, atomic_write_json

ROLLOUTS = ("executor", "integrate")
REWARD_TERMS = ("success", "progress", "jerk", "jitter", "compute")  # `reward.ChunkReward`'s weighted terms

logger = logging.getLogger(__name__)


@dataclass
class RLConfig:
    policy_path: str  # a behaviour-cloned saivla checkpoint folder (…/pretrained_model)
    output_dir: Path
    suite: str = "move_by_distance"
    task_ids: list[int] = field(default_factory=lambda: [0])
    iterations: int = 20
    num_envs: int = 4  # episodes per iteration and task (the group a return is normalized over)
    chunks: int = 10  # rollout length in chunks of K steps (an episode ends earlier on success)
    image_size: tuple[int, int] = (256, 256)
    learning_rate: float = 1e-5
    epochs: int = 2  # optimisation passes over each iteration's rollouts
    clip: float = 0.2
    kl_coef: float = 0.1  # KL(π || π_BC) per decision
    gamma: float = 0.95  # per chunk
    head_only: bool = False  # train only the ParaCAT head (else the whole Cerebellum)
    rollout: str = "executor"  # "executor": sampled decisions through the deployed executor; "integrate": ±δ sums
    exploration_temperature: float = 0.5  # divides the sampling logits: 1 samples the head's own distribution
    reward_success: float = 1.0
    reward_progress: float = 10.0  # per metre of error reduction
    reward_jerk: float = 1e-4  # per rad/s³ of mean |jerk|
    reward_jitter: float = 0.5  # per sign flip per step and dim
    reward_compute: float = 0.01  # per GFLOP of the chunk's forwards (Cerebellum, + Cerebrum when it ran)
    seed: int = 2_000_000  # rollout seeds start here (the generators' range: evaluation seeds stay unseen)
    save_every: int = 5
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.output_dir = Path(self.output_dir)
        self.image_size = tuple(self.image_size)
        if min(self.iterations, self.num_envs, self.chunks, self.epochs) < 1:
            raise ValueError("iterations, num_envs, chunks and epochs must be ≥ 1.")
        if not 0 < self.clip < 1 or self.kl_coef < 0 or not 0 < self.gamma <= 1:
            raise ValueError(f"Need 0 < clip < 1, kl_coef ≥ 0 and 0 < gamma ≤ 1; got {self.clip}, {self.kl_coef}, "
                             f"{self.gamma}.")  # fmt: skip
        if not self.exploration_temperature > 0:
            raise ValueError(f"exploration_temperature must be > 0 (1: the head's own distribution, < 1 sharper); "
                             f"got {self.exploration_temperature}.")  # fmt: skip
        if self.rollout not in ROLLOUTS:
            raise ValueError(f"rollout must be one of {ROLLOUTS} (the deployed executor, or plain ±δ integration); got "
                             f"{self.rollout!r}.")  # fmt: skip


def trainable_parameters(policy, head_only: bool) -> list[torch.nn.Parameter]:
    """Freeze everything, then unfreeze the Cerebellum (or its head): the Cerebrum is outside the module tree and
    the Pons, text encoder and buffers get no gradient."""
    for parameter in policy.parameters():
        parameter.requires_grad_(False)
    module = policy.cerebellum.head if head_only else policy.cerebellum
    parameters = list(module.parameters())
    for parameter in parameters:
        parameter.requires_grad_(True)
    return parameters


def decision_log_probs(logits: Tensor, decisions: Tensor) -> Tensor:
    """(B, K, D) log-probabilities of ternary decisions (class indices 0, 1, 2 = −1, 0, +1) under (B, K, D, 3)."""
    return torch.log_softmax(logits, dim=-1).gather(-1, decisions.unsqueeze(-1)).squeeze(-1)


def kl_to_reference(logits: Tensor, reference: Tensor) -> Tensor:
    """(B,) mean over K×D of KL(π || π_ref) of the factorised categoricals."""
    log_p, log_q = torch.log_softmax(logits, -1), torch.log_softmax(reference, -1)
    return (log_p.exp() * (log_p - log_q)).sum(-1).mean(dim=(1, 2))


class ChunkSampler:
    """The RL rollout's `rollout.Controller` (and observer, `observe`): every K steps it samples a ternary chunk from
    the trainable Cerebellum (`CerebellumRL.exploration_logits`; the Cerebrum's context reused for N chunks), turns
    it into targets (through the policy's executor, or ±δ sums from the accepted command: ``RLConfig.rollout``), and
    stores what the update needs (batch, context, decisions, reference logits, log-probs); each step it keeps the
    envs' infos, each chunk's end turns them into the chunk's reward (`chunk_reward`)."""

    def __init__(self, run: CerebellumRL) -> None:
        self.run, self.config, self.policy = run, run.config, run.policy
        self.chunk_steps = int(self.policy.config.chunk_size)
        self.chunks: list[dict] = []
        self.context = None
        self.current: dict | None = None  # the chunk being executed

    def reset(self, envs, observations, infos) -> None:
        n = len(envs)
        self.envs, self.tasks = envs, [env.task_description for env in envs]
        self.targets = torch.as_tensor(np.stack([o["agent_pos"] for o in observations]), dtype=torch.float32)
        self.history = [initial_history(info) for info in infos]  # accepted joint targets, in both action modes
        self.errors = [task_error(info) for info in infos]
        self.success = np.zeros(n, dtype=bool)
        self.step_infos: list[list[dict]] = [[] for _ in range(n)]  # the current chunk's executed steps
        self.executor = self.policy.new_executor() if self.config.rollout == "executor" else None
        self.stats = {"jerk": [[] for _ in range(n)], "jitter": [[] for _ in range(n)]}
        self.terms = {term: [] for term in REWARD_TERMS}

    def act(self, step, envs, observations, infos, running) -> np.ndarray:
        k = step % self.chunk_steps
        if k == 0:
            self._sample_chunk(step // self.chunk_steps, observations, running)
        return self.current["targets"][:, k].numpy()

    def _sample_chunk(self, index: int, observations, running) -> None:
        policy, run = self.policy, self.run
        batch = run._batch(observations, self.envs, self.tasks)
        cerebrum_ran = index % int(policy.config.cerebrum_interval) == 0
        with torch.no_grad():
            if cerebrum_ran:
                self.context = policy.context_tokens(batch)
            raw = policy.chunk_logits(batch, self.context)  # (B, K, D, 3)
            logits = run.exploration_logits(raw)
            reference = run.exploration_logits(policy.chunk_logits(batch, self.context, cerebellum=run.reference))
        probs = torch.softmax(logits, -1)
        decisions = torch.multinomial(probs.reshape(-1, 3), 1, generator=run.generator).reshape(probs.shape[:-1])
        if self.executor is not None:  # the deployed executor plays the sampled decisions
            self.executor.start_chunk(raw, policy.physical_state(batch))
            targets = torch.stack([self.executor.step(decisions[:, k] - 1) for k in range(decisions.shape[1])], 1)
        else:
            targets = self.targets[:, None] + ((decisions - 1).float() * run.step_size).cumsum(dim=1)  # ±δ steps
        self.current = {
            "batch": batch, "context": self.context, "decisions": decisions, "reference": reference,
            "log_probs": decision_log_probs(logits, decisions), "mask": torch.as_tensor(running.copy()),
            "rewards": np.zeros(len(self.envs)),
            "gflop": run.gflop_per_sample["cerebellum"] + (run.gflop_per_sample["cerebrum"] if cerebrum_ran else 0.0),
            "targets": targets,  # (B, K, D)
        }  # fmt: skip

    def observe(self, transition) -> None:
        for b in np.flatnonzero(transition.running):
            self.step_infos[b].append(transition.infos[b])
        if transition.step % self.chunk_steps == self.chunk_steps - 1:
            self.finish_chunk()

    def finish_chunk(self) -> None:
        """Close the chunk being executed (at its K-th step, or when every episode ended before): its reward from
        the executed steps' infos; the ``integrate`` rollout then re-anchors on the env's accepted command (clipped
        by the env; in end-effector mode the pose its accepted joint targets reach), the executor anchors itself on
        the measured state at the next chunk."""
        if self.current is None:
            return
        chunk, self.current = self.current, None
        for b in np.flatnonzero(chunk["mask"].numpy()):
            reward = chunk_reward(self.step_infos[b], self.history[b], self.errors[b], bool(self.success[b]),
                                  chunk["gflop"], self.config)  # fmt: skip
            chunk["rewards"][b] = reward.total
            self.history[b], self.errors[b], self.success[b] = reward.history, reward.error, reward.succeeded
            self.stats["jerk"][b].append(reward.mean_abs_jerk)
            self.stats["jitter"][b].append(reward.jitter_rate)
            for term in REWARD_TERMS:
                self.terms[term].append(getattr(reward, term))
            self.step_infos[b] = []
        if self.executor is None:
            self.targets = torch.as_tensor(np.stack([env.commanded_action for env in self.envs]), dtype=torch.float32)
        del chunk["targets"]
        self.chunks.append(chunk)


def inference_only_options(config) -> list[str]:
    """``NAME=VALUE`` of the options of ``config`` that act in `select_action` only (`episode_memory_options`: they
    hold per-episode state a rollout recomputed from stored batches would not see)."""
    return [f"{name}={str(value).lower() if isinstance(value, bool) else value}"
            for name, value in episode_memory_options(config).items()]  # fmt: skip


class CerebellumRL:
    """One RL run (`RLConfig`); `run()` does every iteration and returns the per-iteration log."""

    def __init__(self, config: RLConfig) -> None:

        self.config = config
        eval_config = EvalConfig(policy_path=config.policy_path, output_dir=config.output_dir, device=config.device)
        self.action_mode = checkpoint_action_mode(eval_config)  # the envs act in the checkpoint's action layout
        env_config = SaiVLABimanualEnvConfig(task=config.suite, action_mode=self.action_mode)
        self.policy, self.preprocessor, _, self.env_pre, _ = load_policy(eval_config, env_config)
        if getattr(self.policy.config, "type", None) != "saivla":
            raise ValueError(f"Cerebellum-only RL fine-tunes saivla checkpoints; {config.policy_path} is "
                             f"{self.policy.config.type!r}.")  # fmt: skip
        self.policy.eval()  # no dropout; gradients still flow into the trainable parameters
        episode_memory = inference_only_options(self.policy.config)
        if episode_memory:
            logger.warning(
                "%s: %s act in evaluation only; the rollouts and updates read the estimator on every chunk's view "
                "(the saved checkpoints keep the options for evaluation).",
                config.policy_path,
                ", ".join(episode_memory),
            )
        self.environment_state = needs_environment_state(self.policy.config)  # privileged-state checkpoints
        self.reference = copy.deepcopy(self.policy.cerebellum).requires_grad_(False)  # the BC policy, for the KL
        self.parameters = trainable_parameters(self.policy, config.head_only)
        self.optimizer = torch.optim.AdamW(self.parameters, lr=config.learning_rate, weight_decay=0.0)
        self.temperature = float(self.policy.config.temperature_end)
        self.step_size = self.policy.tokenizer.step.to(config.device)  # (D,) δ per dim
        self.generator = torch.Generator().manual_seed(config.seed)
        self.probe = PolicyProbe(self.policy)  # FLOPs of the Cerebrum and Cerebellum forwards, counted once each

    def exploration_logits(self, logits: Tensor) -> Tensor:
        """(B, K, D, 3) the logits of the sampling distribution: o / τ, minus log w (the loss's class weights,
        divided out as the deployed decoder does) in the ``executor`` rollout, divided by the exploration
        temperature (< 1: closer to the distribution's mode, so closer to the deployed decoder's choices)."""
        logits = logits / self.temperature
        if self.config.rollout == "executor":
            logits = logits - torch.log(self.policy.class_weights).to(logits)
        return logits / self.config.exploration_temperature

    @property
    def gflop_per_sample(self) -> dict[str, float]:
        """GFLOP per env of one Cerebrum call and one Cerebellum forward (`eval.probe.PolicyProbe`: counted once per
        role, on a repeat of its first call; fixed shapes afterwards, so the compute term is deterministic; 0 before
        the first)."""
        return {role: (flops or 0.0) / 1e9 for role, flops in self.probe.flops_per_sample.items()}

    def _envs(self, task_id: int) -> list:
        height, width = self.config.image_size
        return [SaiVLABimanualEnv(self.config.suite, task_id, height, width, environment_state=self.environment_state,
                                  action_mode=self.action_mode) for _ in range(self.config.num_envs)]  # fmt: skip

    def _batch(self, observations: list[dict], envs: list, tasks: list[str]) -> dict:
        """The policy's batch at a chunk boundary; an ROI policy also gets each hand's visibility, rendered here
        (the only step that reads it) rather than on every env step."""
        stacked = {"pixels": {"main": np.stack([o["pixels"]["main"] for o in observations])},
                   "agent_pos": np.stack([o["agent_pos"] for o in observations])}  # fmt: skip
        if self.environment_state:
            stacked["environment_state"] = np.stack([o["environment_state"] for o in observations])
        info = {"roi_visibility": np.stack([env.hand_visibility() for env in envs])} if self.policy.use_roi else {}
        return policy_inputs(stacked, tasks, info, self.preprocessor, self.env_pre)

    def rollout(self, task_id: int, iteration: int) -> dict:
        """``num_envs`` episodes of up to ``chunks`` chunks (`rollout.run_episodes`, `ChunkSampler` choosing the
        targets); returns the stored chunks and episode statistics."""
        config = self.config
        envs = self._envs(task_id)
        seeds = [config.seed + 1000 * iteration + 100 * task_id + e for e in range(len(envs))]
        sampler = ChunkSampler(self)
        chunk_steps = int(self.policy.config.chunk_size)
        run_episodes(envs, sampler, seeds, max_steps=config.chunks * chunk_steps, observers=[sampler.observe])
        sampler.finish_chunk()
        for env in envs:
            env.close()
        known = [error for error in sampler.errors if error is not None]
        return {
            "chunks": sampler.chunks,
            "success": float(sampler.success.mean()),
            "jerk": float(np.mean([np.mean(v) for v in sampler.stats["jerk"] if v])),
            "jitter": float(np.mean([np.mean(v) for v in sampler.stats["jitter"] if v])),
            "final_error": float(np.mean(known)) if known else None,
            **{f"reward_{term}": float(np.mean(values)) for term, values in sampler.terms.items() if values},
        }

    def update(self, chunks: list[dict]) -> dict:
        """Clipped factorised policy gradient on group-normalized returns + KL to the BC policy."""
        config = self.config
        rewards = np.stack([chunk["rewards"] * chunk["mask"].numpy() for chunk in chunks])  # (C, B)
        returns = np.zeros_like(rewards)
        running = np.zeros(rewards.shape[1])
        for c in reversed(range(len(chunks))):
            running = rewards[c] + config.gamma * running
            returns[c] = running
        losses, kls = [], []
        for _ in range(config.epochs):
            for c, chunk in enumerate(chunks):
                mask = chunk["mask"]
                if mask.sum() < 2:
                    continue
                alive = returns[c][mask.numpy()]
                advantage = torch.zeros(len(mask))
                advantage[mask] = torch.as_tensor((alive - alive.mean()) / (alive.std() + 1e-6), dtype=torch.float32)
                logits = self.exploration_logits(self.policy.chunk_logits(chunk["batch"], chunk["context"]))
                ratio = (decision_log_probs(logits, chunk["decisions"]) - chunk["log_probs"]).exp()  # (B, K, D)
                weight = advantage[:, None, None]
                surrogate = torch.minimum(ratio * weight, ratio.clamp(1 - config.clip, 1 + config.clip) * weight)
                kl = kl_to_reference(logits, chunk["reference"])
                loss = (-(surrogate.mean(dim=(1, 2))) + config.kl_coef * kl)[mask].mean()
                self.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.parameters, 1.0)
                self.optimizer.step()
                losses.append(float(loss.detach()))
                kls.append(float(kl.detach()[mask].mean()))
        return {"loss": float(np.mean(losses)) if losses else None, "kl": float(np.mean(kls)) if kls else None,
                "return": float(returns[0].mean())}  # fmt: skip

    def save(self, name: str) -> Path:
        """The policy + the source checkpoint's processors at ``output_dir/checkpoints/<name>/pretrained_model``,
        with how it was made: the source's `train_config.json` (its behaviour cloning) and this run's settings
        (`RL_CONFIG_FILE`, which `saivla publish` puts on the model card)."""
        target = self.config.output_dir / "checkpoints" / name / "pretrained_model"
        self.policy.save_pretrained(target)
        record_provenance(Path(self.config.policy_path), target, self.config)
        return target

    def _resume(self) -> list[dict]:
        """Continue an interrupted run from its latest saved checkpoint: load its weights and keep the log up to it
        (the optimizer's moments restart; the KL reference stays the original BC policy)."""
        from safetensors.torch import load_model

        saved = sorted((self.config.output_dir / "checkpoints").glob("[0-9]*"))
        log_path = self.config.output_dir / "rl_log.jsonl"
        if not saved or not log_path.is_file():
            return []
        done = int(saved[-1].name)
        load_model(self.policy, saved[-1] / "pretrained_model" / "model.safetensors", strict=True)
        log = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
        log = [entry for entry in log if entry["iteration"] < done]
        log_path.write_text("".join(json.dumps(entry) + "\n" for entry in log))
        return log

    def run(self, progress: bool = True) -> list[dict]:
        from tqdm import tqdm

        config = self.config
        config.output_dir.mkdir(parents=True, exist_ok=True)
        log = self._resume()
        first = log[-1]["iteration"] + 1 if log else 0
        bar = tqdm(range(first, config.iterations), desc="RL iterations", disable=not progress,
                   initial=first, total=config.iterations)  # fmt: skip
        for iteration in bar:
            for task_id in config.task_ids:
                start = time.perf_counter()
                rollout = self.rollout(task_id, iteration)
                update = self.update(rollout["chunks"])
                entry = {"iteration": iteration, "task_id": task_id, "wall_s": time.perf_counter() - start,
                         **{k: v for k, v in rollout.items() if k != "chunks"}, **update}  # fmt: skip
                log.append(entry)
                with open(config.output_dir / "rl_log.jsonl", "a") as file:
                    file.write(json.dumps(entry) + "\n")
            if (iteration + 1) % config.save_every == 0 or iteration + 1 == config.iterations:
                self.save(f"{iteration + 1:06d}")
        atomic_write_json(config.output_dir / RL_CONFIG_FILE, rl_settings(config, with_output_dir=True))
        plot_log(log, config.output_dir / "rl_curves.png")
        return log


def rl_settings(config: RLConfig, with_output_dir: bool = False) -> dict:
    """The run's settings as JSON; the output folder (a machine path, not a setting) only ``with_output_dir``."""
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(config).items()}
    if not with_output_dir:
        settings.pop("output_dir")
    return settings


def record_provenance(source: Path, target: Path, config: RLConfig) -> None:
    """Next to an RL checkpoint's config and weights in ``target``: the BC ``source``'s processors and their state
    (unchanged), its `train_config.json` when it has one, and this run's settings (`RL_CONFIG_FILE`)."""
    for file in required_files(source):
        if file not in (CONFIG_FILE, WEIGHTS_FILE):
            shutil.copy2(source / file, target / file)
    if (source / TRAIN_CONFIG_FILE).is_file():
        shutil.copy2(source / TRAIN_CONFIG_FILE, target / TRAIN_CONFIG_FILE)
    atomic_write_json(target / RL_CONFIG_FILE, rl_settings(config))


def plot_log(log: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = ("return", "success", "jitter", "jerk", "kl", "final_error")
    tasks = sorted({e["task_id"] for e in log})
    figure, axes = plt.subplots(1, len(metrics), figsize=(3 * len(metrics), 2.8))
    for axis, metric in zip(axes, metrics, strict=True):
        by_iteration: dict[int, list[float]] = {}
        for task in tasks:  # one line per task, and their mean when there are several
            values = [(e["iteration"], e[metric]) for e in log if e["task_id"] == task and e.get(metric) is not None]
            for iteration, value in values:
                by_iteration.setdefault(iteration, []).append(value)
            if values:
                axis.plot(*zip(*values, strict=True), marker="o", markersize=3, alpha=0.5, label=f"task {task}")
        if len(tasks) > 1 and by_iteration:
            iterations = sorted(by_iteration)
            axis.plot(iterations, [float(np.mean(by_iteration[i])) for i in iterations], color="black", label="mean")
        axis.set_title(metric)
        axis.set_xlabel("iteration")
        axis.grid(alpha=0.3)
    if len(tasks) > 1:
        axes[0].legend(fontsize=7)
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=90)
    plt.close(figure)
