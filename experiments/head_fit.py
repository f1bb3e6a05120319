"""Question: how well does a `saivla` checkpoint's ParaCAT head predict the expert's next chunk — on its training
frames, on live sim observations along the expert's path, and along the policy's own closed-loop path?

Result: the head fits its training distribution but not the states its own chunks lead to: at step 2 050 (74
CPU-minutes) arm-joint R² 0.79 on dataset frames, 0.72 along the expert's path in the live sim, −0.20 along its own
path (correlation 0.07, direction right on 56 % of the moving cells; experiments/results/head_fit.md); one DAgger
round raises the own-path correlation from 0.06 to 0.21 (head_fit_dagger.md), DART pushes do not (0.13 clean vs −0.11
pushed, head_fit_dart.md).

    python -m experiments.head_fit --dataset-root $RUNS/standard_256 --repo-id local/saivla_standard \
        --policy-path <run>/checkpoints/002050/pretrained_model --frames 128 \
        --source dataset env_expert env_policy --episodes 2

How well a saivla checkpoint's ParaCAT head predicts the expert's next chunk, on three kinds of observations.

Closed-loop evaluations of 5 episodes per task are noisy (± 8–21 cm in closest approach) and mix what the head
learnt with what the executor and the sim make of it. This measures the head alone: for each observation, the
ternary labels of the expert's next K targets (the checkpoint's tokenizer, anchored on the measured state, as
training labels them) against the expected decision the sigma-delta decoder executes, e_k = p(+1) − p(−1) after
dividing the class weights out, at the inference temperature. Sources (``--source``):

- ``dataset``: frames of the training dataset, the Cerebrum from the Stage-A cache or live (``--cerebrum``);
- ``env_expert``: live sim observations (the evaluation's render and processors) along the scripted expert's
  trajectory on the evaluation seeds — the same states as the dataset's, observed as in closed loop;
- ``env_policy``: live observations along the policy's own closed-loop trajectory (driven exactly as `saivla
  eval` drives it), each labelled with what the expert would do from there (a DAgger label, planned in a shadow
  copy of the sim).

Per arm-joint dimension and chunk:

    T = Σ_k y_k (the chunk's labelled displacement, in steps δ)     P = Σ_k e_k (the predicted one)

and over all (frame, dimension) cells: the regression slope of P on T (Σ P·T / Σ T²: 1 = the labelled speed,
< 1 = the head moves slower than the demonstrations), the correlation, R² (1 − Σ (P − T)² / Σ (T − T̄)²), and the
direction agreement sign(P) = sign(T) on cells that move by ≥ 2δ. The gap between ``env_expert`` and
``dataset`` is an observation mismatch between training and closed loop; between ``env_policy`` and ``env_expert``
the compounding error of the policy's own states.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")
SOURCES = ("dataset", "env_expert", "env_policy")


def _decoder(policy):
    """A `TernaryExecutor` with the policy's inference settings and class weights: its `expected_decision` is the
    speed sigma-delta decoding executes."""
    from lerobot_saivla.executor import TernaryExecutor
    from lerobot_saivla.modeling_saivla import executor_config

    return TernaryExecutor(
        policy.tokenizer.step,
        executor_config(policy.config),
        dim_kinds=policy.tokenizer.calibration.dim_kinds,
        class_weights=policy.class_weights,
    )


@torch.no_grad()
def chunk_displacements(policy, preprocessor, dataset, frames: list[int], batch_size: int, live: bool) -> tuple:
    """(labelled T, predicted P), each (N, D) in steps δ, for the dataset frames. ``live``: the Cerebrum runs on the
    frames (as in closed loop) instead of the Stage-A cache training read."""
    from lerobot.utils.constants import ACTION

    policy.eval()
    policy.use_cache(bool(policy.config.cerebrum_cache) and not live)  # the Stage-A features by frame index, or live
    decoder = _decoder(policy)
    labelled, predicted = [], []
    for start in range(0, len(frames), batch_size):
        items = [dataset[i] for i in frames[start : start + batch_size]]
        batch = {key: torch.stack([item[key] for item in items]) for key in items[0]
                 if isinstance(items[0][key], torch.Tensor)}  # fmt: skip
        batch["task"] = [item["task"] for item in items]
        batch = preprocessor(batch)
        targets = policy.tokenizer.encode(batch[ACTION], policy.physical_state(batch), batch["action_is_pad"])
        if live:
            batch.pop("index")  # no cache lookup: the frozen Cerebrum on the frames and the prompt
        logits = policy.chunk_logits(batch, policy.context_tokens(batch))  # (B, K, D, 3)
        expected = decoder.expected_decision(decoder.probabilities(logits))  # (B, K, D) in [-1, 1]
        valid = (~batch["action_is_pad"]).float()[..., None]  # (B, K, 1)
        labelled.append((targets.labels.float() * valid).sum(1))
        predicted.append((expected * valid).sum(1))
    return torch.cat(labelled), torch.cat(predicted)


@torch.no_grad()
def env_displacements(
    path: Path, tasks: list[tuple[str, int]], episodes: int, driver: str, image_size=(256, 256), max_steps=None
) -> tuple:
    """(labelled T, predicted P), each (N, D) in steps δ, one row per chunk of every episode: live observations
    (``image_size``, the evaluation's 256² by default) processed as `saivla eval` processes them, along the expert's
    (``driver="expert"``) or the policy's own (``"policy"``) trajectory; labels from the expert's plan of the next K
    targets from the current state. ``max_steps``: episode horizon (default: the task's)."""
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.eval.runner import EvalConfig, PolicyDriver

    labelled, predicted, loaded = [], [], {}
    for suite, task_id in tasks:
        config = EvalConfig(policy_path=str(path), output_dir=Path("unused"), suites={suite: [task_id]})
        if suite not in loaded:  # the policy and its processors, once per suite (the env processors follow it)
            policy_driver = PolicyDriver(path, suite, image_size)
            preprocessor, _, env_pre, _ = policy_driver.processors
            loaded[suite] = policy_driver.policy, preprocessor, env_pre, _decoder(policy_driver.policy)
        env, shadow = SaiVLABimanualEnv(suite, task_id, *image_size), SaiVLABimanualEnv(suite, task_id, 16, 16)
        for episode in range(episodes):
            chunks = _episode_chunks(env, shadow, config.episode_seed(0, episode), driver, *loaded[suite], max_steps)
            labelled += chunks[0]
            predicted += chunks[1]
        env.close()
        shadow.close()
    return torch.cat(labelled), torch.cat(predicted)


def _episode_chunks(env, shadow, seed: int, driver: str, policy, preprocessor, env_pre, decoder, max_steps) -> tuple:
    """One episode of ``env`` on ``seed`` driven by the expert's plan or the policy (``driver``); at each chunk start
    the labelled (1, D) and predicted (1, D) displacements of the chunk, as two lists."""
    from experiments.ternary_oracle import lookahead  # the expert's plan from the env's state
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.eval.runner import batch_of_one, policy_inputs
    from lerobot_saivla.rollout import run_episode

    horizon = policy.config.chunk_size
    labelled, predicted = [], []
    planner, plan = None, None  # the expert in the shadow sim; its plan of the current chunk (1, K, 16)

    def reset(env) -> None:
        nonlocal planner
        shadow.reset(seed=seed)
        planner = ScriptedExpert(shadow)
        planner.reset()
        policy.reset()

    def act(env, observation: dict, step: int) -> np.ndarray:
        nonlocal plan
        chunk_start = step % horizon == 0 if driver == "expert" else policy.executor.needs_chunk
        if chunk_start or driver == "policy":
            info = {"roi_visibility": env.hand_visibility()[None]} if policy.use_roi else {}
            batch = policy_inputs(batch_of_one(observation), [env.task_description], info, preprocessor, env_pre)
        if chunk_start:
            plan = torch.as_tensor(lookahead(env, shadow, planner, horizon))[None]  # (1, K, 16)
            measured = torch.as_tensor(observation["agent_pos"], dtype=torch.float64)[None]
            labelled.append(policy.tokenizer.encode(plan, measured).labels.float().sum(1))
            logits = policy.chunk_logits(batch, policy.context_tokens(batch))  # (1, K, D, 3)
            predicted.append(decoder.expected_decision(decoder.probabilities(logits)).sum(1))
        return plan[0, step % horizon].numpy() if driver == "expert" else policy.select_action(batch)[0]

    run_episode(env, act, seed, max_steps=max_steps or env.spec_task.max_steps, reset=reset)
    return labelled, predicted


def fit_statistics(labelled: torch.Tensor, predicted: torch.Tensor) -> dict:
    """Slope, correlation, R² and direction agreement of predicted on labelled displacements (cells flattened)."""
    t, p = labelled.flatten().double(), predicted.flatten().double()
    moving = t.abs() >= 2
    return {
        "cells": t.numel(),
        "slope": float((p * t).sum() / (t * t).sum().clamp_min(1e-12)),
        "correlation": float(torch.corrcoef(torch.stack([t, p]))[0, 1]),
        "r2": float(1 - ((p - t) ** 2).sum() / ((t - t.mean()) ** 2).sum().clamp_min(1e-12)),
        "direction_agreement": float((p[moving].sign() == t[moving].sign()).double().mean()) if moving.any() else None,
        "mean_abs_labelled": float(t.abs().mean()),
        "mean_abs_predicted": float(p.abs().mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-root", type=Path, required=True)
    parser.add_argument("--repo-id", default="local/saivla_standard")
    parser.add_argument("--policy-path", type=Path, nargs="+", required=True, help="saivla pretrained_model folders.")
    parser.add_argument("--labels", nargs="+", help="One row label per --policy-path (default: the run/step).")
    parser.add_argument("--frames", type=int, default=256, help="Dataset frames sampled (the same for every path).")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--cerebrum", choices=("cache", "live"), nargs="+", default=["cache"],
                        help="Source dataset: context from the Stage-A cache (as in training) and / or the live "
                        "Cerebrum (as in closed loop); one row each.")  # fmt: skip
    parser.add_argument("--source", choices=SOURCES, nargs="+", default=["dataset"])
    parser.add_argument("--tasks", nargs="+", default=["put_in_pot:0,1,2", "move_by_distance:0,1,2"],
                        help="Sources env_*: SUITE:ID,ID,... (the evaluation seeds of run 0).")  # fmt: skip
    parser.add_argument("--episodes", type=int, default=2, help="Sources env_*: episodes per task.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="head_fit")
    args = parser.parse_args()
    if args.labels and len(args.labels) != len(args.policy_path):
        parser.error(f"--labels needs one label per --policy-path ({len(args.policy_path)}); got {len(args.labels)}.")
    torch.set_num_threads(1)

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from tqdm import tqdm

    from lerobot_saivla.modeling_saivla import executor_config
    from lerobot_saivla.recording.generate import parse_task_list
    from lerobot_saivla.robot.model import STATE_NAMES

    meta = LeRobotDatasetMetadata(args.repo_id, root=args.dataset_root)
    frames = torch.randperm(meta.total_frames, generator=torch.Generator().manual_seed(args.seed))[: args.frames]
    datasets = {}  # chunk size → the dataset with that action horizon (built only for the dataset source)
    tasks = [(suite, i) for suite, ids in parse_task_list(args.tasks)[0].items() for i in ids]
    joints = [j for j, name in enumerate(STATE_NAMES) if "gripper" not in name]
    grippers = [j for j, name in enumerate(STATE_NAMES) if "gripper" in name]
    measurements = [(f"dataset, Cerebrum {cerebrum}", "dataset", cerebrum) for cerebrum in args.cerebrum
                    if "dataset" in args.source]  # fmt: skip
    measurements += [(source.replace("_", ", "), source, "live") for source in args.source if source != "dataset"]
    rows = []
    for index, path in enumerate(tqdm(args.policy_path, desc="checkpoints")):
        config = PreTrainedConfig.from_pretrained(path)
        if config.type != "saivla":
            raise SystemExit(f"{path} holds a {config.type!r} checkpoint; this measures saivla's ternary head only.")
        config.pretrained_path, config.device = str(path), "cpu"
        policy = make_policy(config, ds_meta=meta)
        preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(path))
        label = args.labels[index] if args.labels else f"{path.parents[2].name}/{path.parent.name}"
        for source_label, source, cerebrum in measurements:
            if source == "dataset":
                if config.chunk_size not in datasets:
                    horizon = [k / meta.fps for k in range(config.chunk_size)]
                    datasets[config.chunk_size] = LeRobotDataset(args.repo_id, root=args.dataset_root,
                                                                 delta_timestamps={"action": horizon})  # fmt: skip
                labelled, predicted = chunk_displacements(
                    policy,
                    preprocessor,
                    datasets[config.chunk_size],
                    frames.tolist(),
                    args.batch_size,
                    live=cerebrum == "live",
                )
            else:
                labelled, predicted = env_displacements(path, tasks, args.episodes, source.removeprefix("env_"))
            rows.append({"label": label, "source": source_label, "cells": labelled.shape[0], "policy_path": str(path),
                         "step": int(policy.optimizer_step), "label_window": getattr(config, "label_window", 1),
                         "decoding": config.decoding, "temperature": executor_config(policy.config).temperature,
                         "arm_joints": fit_statistics(labelled[:, joints], predicted[:, joints]),
                         "grippers": fit_statistics(labelled[:, grippers], predicted[:, grippers])})  # fmt: skip

    lines = [
        f"# {args.name}: teacher-forced chunk displacement, predicted vs labelled",
        "",
        f"Command: `{command_line()}`  ",
        f"Sources: {' '.join(args.source)} ({args.frames} dataset frames of `{args.dataset_root}`, seed "
        f"{args.seed}, the same for every checkpoint; env sources: {args.episodes} episodes per task of "
        f"{' '.join(args.tasks)}, one row cell per chunk). T = Σ_k y_k, "
        "the labelled displacement of a chunk in steps δ; P = Σ_k (p(+1) − p(−1)) with the class weights divided out "
        "at the inference temperature (what sigma-delta decoding executes). Slope of P on T: 1 = the demonstrations' "
        "speed. Direction: sign agreement on cells moving ≥ 2δ.",
        "",
        "| checkpoint | observations | chunks | step | label window | arm slope | arm corr | arm R² "
        "| arm direction % | mean abs T / P | gripper slope | gripper R² |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        arm, grip = row["arm_joints"], row["grippers"]
        direction = "–" if arm["direction_agreement"] is None else f"{100 * arm['direction_agreement']:.0f}"
        lines.append(
            f"| {row['label']} | {row['source']} | {row['cells']} | {row['step']} | {row['label_window']} | "
            f"{arm['slope']:.2f} | {arm['correlation']:.2f} | {arm['r2']:.2f} | {direction} | "
            f"{arm['mean_abs_labelled']:.2f} / {arm['mean_abs_predicted']:.2f} | {grip['slope']:.2f} | "
            f"{grip['r2']:.2f} |"
        )
    write_report(args.output_dir, args.name, {"command": command_line(), "rows": rows}, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
