"""Cerebellum-only reinforcement learning in the sim (paper Appendix "Cerebellum-only RL protocol").

The Cerebrum and the Pons stay frozen (no gradients, bit-identical afterwards); only the Cerebellum (or only its
ParaCAT head) is fine-tuned from a behaviour-cloned checkpoint with a clipped policy-gradient objective (PPO-style,
value-free: returns normalized across the batch of envs at each chunk) over the factorised categorical distribution
of the K×D ternary decisions, plus a KL penalty to the frozen BC policy.

Rollouts: each chunk, the policy's tempered logits (τ = temperature_end) are sampled per (step, dim); the decisions
move the joint targets by ±δ per control step from the last target (the executor's integration; exploration replaces
its hysteresis). The env enforces the safety bounds (joint limits, a maximum target change per step: a velocity
bound; with ternary steps the acceleration is bounded by 2δ per step²). The Cerebrum runs once every N chunks, as at
inference. Rewards (`RLConfig`, paper components): success bonus, progress on the task's error (position error,
distance to the pot or fold error), jerk and jitter penalties, and a mild latency cost per Cerebellum forward.

Checkpoints are written in the LeRobot format (policy + the source checkpoint's processors), so `lerobot-eval` and
`saivla eval` load them unchanged.
"""

from __future__ import annotations

import copy
import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_saivla.eval.metrics import jerk, jitter_rate

ERROR_KEYS = ("position_error", "pot_distance", "fold_error")  # the task's error in info, whichever it reports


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
    reward_success: float = 1.0
    reward_progress: float = 10.0  # per metre of error reduction
    reward_jerk: float = 1e-4  # per rad/s³ of mean |jerk|
    reward_jitter: float = 0.5  # per sign flip per step and dim
    reward_latency: float = 0.01  # per second of Cerebellum forward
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


def chunk_penalties(targets: np.ndarray, previous: np.ndarray, dt: float, joint_dims: list[int]) -> tuple:
    """Mean |jerk| (rad/s³) and jitter rate (`lerobot_saivla.eval.metrics`, the evaluation's own definitions) of
    one env's chunk of targets (T, D), continued from its ``previous`` 3 targets."""
    from lerobot_saivla.eval.runner import JITTER_DEADBAND

    path = np.concatenate([previous, targets])
    return jerk(path, dt, joint_dims)["mean_abs"], jitter_rate(path, JITTER_DEADBAND, joint_dims)


class CerebellumRL:
    """One RL run (`RLConfig`); `run()` does every iteration and returns the per-iteration log."""

    def __init__(self, config: RLConfig) -> None:
        from lerobot_saivla.envs.configs import SaiVLABimanualEnvConfig
        from lerobot_saivla.eval.runner import EvalConfig, load_policy, needs_environment_state

        self.config = config
        eval_config = EvalConfig(policy_path=config.policy_path, output_dir=config.output_dir, device=config.device)
        env_config = SaiVLABimanualEnvConfig(task=config.suite)
        self.policy, self.preprocessor, _, self.env_pre, _ = load_policy(eval_config, env_config)
        if getattr(self.policy.config, "type", None) != "saivla":
            raise ValueError(f"Cerebellum-only RL fine-tunes saivla checkpoints; {config.policy_path} is "
                             f"{self.policy.config.type!r}.")  # fmt: skip
        self.policy.eval()  # no dropout; gradients still flow into the trainable parameters
        self.environment_state = needs_environment_state(self.policy.config)  # privileged-state checkpoints
        self.reference = copy.deepcopy(self.policy.cerebellum).requires_grad_(False)  # the BC policy, for the KL
        self.parameters = trainable_parameters(self.policy, config.head_only)
        self.optimizer = torch.optim.AdamW(self.parameters, lr=config.learning_rate, weight_decay=0.0)
        self.temperature = float(self.policy.config.temperature_end)
        self.step_size = self.policy.tokenizer.step.to(config.device)  # (D,) δ per dim
        self.generator = torch.Generator().manual_seed(config.seed)

    def _envs(self, task_id: int) -> list:
        from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv

        height, width = self.config.image_size
        return [SaiVLABimanualEnv(self.config.suite, task_id, height, width, environment_state=self.environment_state)
                for _ in range(self.config.num_envs)]  # fmt: skip

    def _batch(self, observations: list[dict], envs: list, tasks: list[str]) -> dict:
        """The policy's batch at a chunk boundary; an ROI policy also gets each hand's visibility, rendered here
        (the only step that reads it) rather than on every env step."""
        from lerobot_saivla.eval.runner import policy_inputs

        stacked = {"pixels": {"main": np.stack([o["pixels"]["main"] for o in observations])},
                   "agent_pos": np.stack([o["agent_pos"] for o in observations])}  # fmt: skip
        if self.environment_state:
            stacked["environment_state"] = np.stack([o["environment_state"] for o in observations])
        info = {"roi_visibility": np.stack([env.hand_visibility() for env in envs])} if self.policy.use_roi else {}
        return policy_inputs(stacked, tasks, info, self.preprocessor, self.env_pre)

    def rollout(self, task_id: int, iteration: int) -> dict:
        """``num_envs`` episodes of up to ``chunks`` chunks; returns the stored chunks and episode statistics."""
        from lerobot_saivla.envs.model import CONTROL_FPS, STATE_NAMES

        config, policy = self.config, self.policy
        envs = self._envs(task_id)
        seeds = [config.seed + 1000 * iteration + 100 * task_id + e for e in range(len(envs))]
        observations, infos = zip(*(env.reset(seed=s) for env, s in zip(envs, seeds, strict=True)), strict=True)
        observations, infos = list(observations), list(infos)
        tasks = [env.task_description for env in envs]
        joint_dims = [i for i, name in enumerate(STATE_NAMES) if "gripper" not in name]
        n = len(envs)
        targets = torch.as_tensor(np.stack([o["agent_pos"] for o in observations]), dtype=torch.float32)
        history = [np.repeat(targets[b : b + 1].numpy(), 3, axis=0) for b in range(n)]
        errors = [_task_error(info) for info in infos]
        alive = np.ones(n, dtype=bool)
        success = np.zeros(n, dtype=bool)
        stats = {"jerk": [[] for _ in range(n)], "jitter": [[] for _ in range(n)]}
        chunks, context = [], None
        for c in range(config.chunks):
            if not alive.any():
                break
            batch = self._batch(observations, envs, tasks)
            with torch.no_grad():
                if c % int(policy.config.cerebrum_interval) == 0:
                    context = policy._context_tokens(batch)
                start = time.perf_counter()
                logits = policy._chunk_logits(batch, context) / self.temperature  # (B, K, D, 3)
                forward_s = time.perf_counter() - start
                reference = policy._chunk_logits(batch, context, cerebellum=self.reference) / self.temperature
            probs = torch.softmax(logits, -1)
            decisions = torch.multinomial(probs.reshape(-1, 3), 1, generator=self.generator).reshape(probs.shape[:-1])
            steps = (decisions - 1).float() * self.step_size  # (B, K, D): −δ, 0, +δ
            chunk_targets = targets[:, None] + steps.cumsum(dim=1)
            rewards = np.full(n, -config.reward_latency * forward_s)
            was_alive = alive.copy()
            for k in range(chunk_targets.shape[1]):
                for b, env in enumerate(envs):
                    if not alive[b]:
                        continue
                    observations[b], _, terminated, truncated, infos[b] = env.step(chunk_targets[b, k].numpy())
                    error = _task_error(infos[b])
                    if error is not None and errors[b] is not None:
                        rewards[b] += config.reward_progress * (errors[b] - error)
                    errors[b] = error
                    if infos[b].get("is_success"):
                        success[b] = True
                        rewards[b] += config.reward_success
                    if terminated or truncated:
                        alive[b] = False
            for b in np.flatnonzero(was_alive):
                executed = chunk_targets[b].numpy()
                chunk_jerk, chunk_jitter = chunk_penalties(executed, history[b], 1.0 / CONTROL_FPS, joint_dims)
                history[b] = np.concatenate([history[b], executed])[-3:]
                rewards[b] -= config.reward_jerk * chunk_jerk + config.reward_jitter * chunk_jitter
                stats["jerk"][b].append(chunk_jerk)
                stats["jitter"][b].append(chunk_jitter)
            # Integrate on the commanded targets (the executor's anchor), re-anchored to the env's clipped ones.
            targets = torch.as_tensor(np.stack([env.commanded_target for env in envs]), dtype=torch.float32)
            chunks.append({"batch": batch, "context": context, "decisions": decisions, "reference": reference,
                           "log_probs": decision_log_probs(logits, decisions), "rewards": rewards,
                           "mask": torch.as_tensor(was_alive)})  # fmt: skip
        for env in envs:
            env.close()
        return {
            "chunks": chunks,
            "success": float(success.mean()),
            "jerk": float(np.mean([np.mean(v) for v in stats["jerk"] if v])),
            "jitter": float(np.mean([np.mean(v) for v in stats["jitter"] if v])),
            "final_error": float(np.mean(known)) if (known := [e for e in errors if e is not None]) else None,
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
                logits = self.policy._chunk_logits(chunk["batch"], chunk["context"]) / self.temperature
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
        """The policy + the source checkpoint's processors at ``output_dir/checkpoints/<name>/pretrained_model``."""
        from lerobot_saivla.hub import CONFIG_FILE, WEIGHTS_FILE, required_files

        target = self.config.output_dir / "checkpoints" / name / "pretrained_model"
        self.policy.save_pretrained(target)
        source = Path(self.config.policy_path)
        for file in required_files(source):
            if file not in (CONFIG_FILE, WEIGHTS_FILE):  # the processors and their state, unchanged
                shutil.copy2(source / file, target / file)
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

        from lerobot_saivla.recording.meta import atomic_write_json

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
        atomic_write_json(config.output_dir / "rl_config.json", {k: str(v) if isinstance(v, Path) else v
                                                                 for k, v in asdict(config).items()})  # fmt: skip
        plot_log(log, config.output_dir / "rl_curves.png")
        return log


def _task_error(info: dict) -> float | None:
    for key in ERROR_KEYS:
        if info.get(key) is not None:
            return float(info[key])
    return None


def plot_log(log: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = ("return", "success", "jitter", "jerk", "kl", "final_error")
    figure, axes = plt.subplots(1, len(metrics), figsize=(3 * len(metrics), 2.8))
    for axis, metric in zip(axes, metrics, strict=True):
        values = [(e["iteration"], e[metric]) for e in log if e.get(metric) is not None]
        if values:
            axis.plot(*zip(*values, strict=True), marker="o", markersize=3)
        axis.set_title(metric)
        axis.set_xlabel("iteration")
        axis.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
