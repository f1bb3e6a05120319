"""Question: with a perfectly trained ParaCAT head, how often does `saivla`'s action interface (ternary grid, tokenizer,
executor) succeed in closed loop in the sim — and with a head that knows a motion's speed but not its labels' phase?

Result: 97 % with the current executor (the expert's own targets: 100 %; the executor before re-anchoring on the
measured state: 38 %, experiments/results/ternary_oracle.md); a phase-blind head succeeds in 7 % with the paper's
hysteresis decoding and 87 % with sigma-delta decoding (experiments/results/ternary_oracle_decoding.md). In the
sim's end-effector mode 77 % (expert 100 %; every failure a missed grasp;
experiments/results/ternary_oracle_end_effector.md), 100 % with the EMA off (its 2 cm lag on the 5 mm grid closes the
hand beside the object; experiments/results/ternary_oracle_end_effector_ema.md) and 100 % at α 0.7, 0.6 or 0.5
(ternary_oracle_end_effector_ema_sweep.md); with the fast CPU preset's calibrated defaults (α 0.7 on Cartesian
actions) 100 % (ternary_oracle_end_effector_default.md).

    python -m experiments.ternary_oracle --policy-path <saivla checkpoint>/pretrained_model --seeds 10
    python -m experiments.ternary_oracle --policy-path <saivla checkpoint>/pretrained_model --seeds 5 \
        --variants ternary ternary_sigma_delta ternary_phase_blind ternary_phase_blind_sigma_delta \
        --name ternary_oracle_decoding

The ceiling of saivla's action interface: a perfectly trained ParaCAT head, in closed loop in the sim.

At every chunk boundary the scripted expert plans its next K targets from the current sim state (in a shadow copy of
the env, so the real episode is untouched); they are labelled by the checkpoint's calibrated ternary tokenizer exactly
as training labels them (`TernaryActionTokenizer.encode`, anchored on the measured state) and turned into one-hot
logits, which the `TernaryExecutor` with the checkpoint's inference settings executes. The success rate of that
loop bounds what any trained policy with these settings can reach: a trained head can only match its labels. Rows
vary one setting at a time against the raw expert (paper §Action Labeling, §ParaCAT stability: EMA, re-anchoring).

With a checkpoint calibrated on an end-effector dataset (14-D actions, `saivla generate --action-mode end_effector`)
the sim runs in its end-effector mode: the expert plans poses, the tokenizer labels them on the 5 mm / 1° grids, and
jitter and jerk are measured on the joint targets the env accepted.

Resumable: every finished episode is appended to ``--episodes-file`` (JSON lines, keyed by row, task and seed) and
skipped when the command runs again; the tables are rebuilt from that file (delete it after changing a row).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report

os.environ.setdefault("MUJOCO_GL", "egl")

SEED_BASE = 7_000_000  # disjoint from the data generators' and the evaluation seeds
ONE_HOT_LOGIT = 20.0  # a label's logit; the others 0: p(label) ≈ 1 at τ = 0.7
PHASE_BLIND_WINDOW = 5  # steps averaged into the phase-blind head's probabilities
PHASE_BLIND_FLOOR = 1e-3  # smallest class probability of the phase-blind head (keeps its logits finite)
VARIANTS = {
    "expert": "the scripted expert's own targets (no tokenizer, no executor)",
    "ternary": "labels anchored on the measured state (as trained); this version's executor: the checkpoint's "
    "τ / hysteresis / entropy cap / EMA; at every chunk arm targets re-anchor on the measured state and the EMA's "
    "debt is cancelled, both paid over the first 10 steps (target and speed continuous); gripper targets re-anchor "
    "within gripper_reanchor_tolerance·δ of the measured opening (the anchoring above) and stay within the data's "
    "action range where the calibration records it",
    "ternary_at_once": "as `ternary`, the re-anchoring done at once: the target steps back to the measured state "
    "and the EMA restarts (reanchor_steps 0)",
    "ternary_no_ema": "as `ternary_at_once`, EMA off (ema_alpha 0)",
    "ternary_ema_carry": "as `ternary_at_once`, the EMA state carried over between chunks (restart_ema false)",
    "ternary_anchor_2": "as `ternary_at_once`, arm targets clamped within 2δ of the measured state "
    "(reanchor_tolerance 2)",
    "ternary_lagged_anchor": "the previous executor: arm targets integrate on the last command within 5δ of the "
    "measured state (reanchor_tolerance 5), EMA carried over",
    "ternary_gripper_reset": "as `ternary_at_once`, gripper targets restart on the measured opening too "
    "(gripper_reanchor_tolerance 0)",
    "ternary_command_anchor": "as `ternary_at_once`, labels anchored on the last commanded target instead of the "
    "measured state",
    "ternary_half_step": "as `ternary_at_once` with half the tokenizer's steps δ and deadbands (0.5° joints)",
    "ternary_sigma_delta": "as `ternary`, decoded by the sigma-delta executor (decoding sigma_delta) instead of "
    "hysteresis",
    "ternary_phase_blind": "as `ternary`, the one-hot labels replaced by what a head that cannot see the labels' "
    "sigma-delta phase predicts: each step's class frequencies are the labels' mean over a centred window of "
    f"{PHASE_BLIND_WINDOW} steps (their duty cycle), weighted by the checkpoint's loss class weights as the weighted "
    "cross-entropy's optimum is; hysteresis decoding",
    "ternary_phase_blind_sigma_delta": "as `ternary_phase_blind`, decoded by the sigma-delta executor",
    **{
        f"ternary_ema_{alpha}": f"as `ternary`, EMA α {alpha} (lags a constant speed by {alpha / (1 - alpha):.2g}δ)"
        for alpha in (0.5, 0.6, 0.7, 0.8)
    },
}
AT_ONCE = {"reanchor_steps": 0}
CHANGED = {  # row -> executor settings changed from `ternary`'s
    "ternary_at_once": AT_ONCE,
    "ternary_no_ema": {**AT_ONCE, "ema_alpha": 0.0},
    "ternary_ema_carry": {**AT_ONCE, "restart_ema": False},
    "ternary_anchor_2": {**AT_ONCE, "reanchor_tolerance": 2.0},
    "ternary_lagged_anchor": {**AT_ONCE, "reanchor_tolerance": 5.0, "restart_ema": False},
    "ternary_gripper_reset": {**AT_ONCE, "gripper_reanchor_tolerance": 0.0},
    "ternary_command_anchor": AT_ONCE,
    "ternary_half_step": AT_ONCE,
    "ternary_sigma_delta": {"decoding": "sigma_delta"},
    "ternary_phase_blind_sigma_delta": {"decoding": "sigma_delta"},
    **{f"ternary_ema_{alpha}": {"ema_alpha": alpha} for alpha in (0.5, 0.6, 0.7, 0.8)},
}
ANCHORING = ("reanchor_tolerance", "gripper_reanchor_tolerance", "restart_ema", "reanchor_steps")  # ExecutorConfig


def _executor_config(policy_config, variant: str):
    """The checkpoint's inference settings (`executor_config`, as the policy builds them) with this version's
    anchoring defaults (a checkpoint saved earlier stores the old ones), then one change for the ablation rows."""
    from lerobot_saivla.executor import ExecutorConfig
    from lerobot_saivla.modeling_saivla import executor_config

    defaults = ExecutorConfig()
    anchoring = {name: getattr(defaults, name) for name in ANCHORING}
    return dataclasses.replace(executor_config(policy_config), **{**anchoring, **CHANGED.get(variant, {})})


def lookahead(env, shadow, planner, horizon: int) -> np.ndarray:
    """(K, 16) the next ``horizon`` targets of ``planner`` (an expert bound to ``shadow``), planned from ``env``'s
    current state: the shadow is synced to it first, then stepped along the planner's targets. The planner keeps
    its phase progress between chunks, as a demonstration's phases advance along its own targets."""
    shadow.copy_state_from(env)  # the planner continues from the sim state and the target the env accepted
    targets = []
    for _ in range(horizon):
        action = planner.act()
        targets.append(action)
        shadow.step(action)
    return np.stack(targets)


def _scaled_tokenizer(tokenizer, factor: float):
    """The same tokenizer with its steps δ and deadbands scaled by ``factor`` (the step-size ablation)."""
    from lerobot_saivla.tokenizer import TernaryActionTokenizer, TernaryCalibration

    calibration = tokenizer.calibration.to_dict()
    for key in ("step", "deadband"):
        calibration[key] = [factor * value for value in calibration[key]]
    return TernaryActionTokenizer(TernaryCalibration.from_dict(calibration))


def phase_blind_logits(
    labels: torch.Tensor, temperature: float, class_weights: torch.Tensor, window: int = PHASE_BLIND_WINDOW
) -> torch.Tensor:
    """(B, K, D) ternary labels → (B, K, D, 3) logits of a head that knows the speed but not the phase.

    A motion of a fraction f of δ per step is labelled as a ±1 / 0 pattern whose phase depends on sub-δ offsets a
    trained head cannot resolve; the best it can predict is the pattern's duty cycle. Each step's frequencies are
    the one-hot labels averaged over a centred window (edges replicated), floored at `PHASE_BLIND_FLOOR`; the
    probabilities are those frequencies times the (D, 3) loss class weights, normalised (the optimum of the weighted
    cross-entropy); the logits are τ·log p, so the executor's softmax(logits / τ) returns exactly those probabilities.
    """
    from lerobot_saivla.loss import soft_labels
    from lerobot_saivla.tokenizer import labels_to_classes

    # (B, K, D, 3): the labels' mean over the (odd) window, edges replicated — the loss's label_window target
    probs = soft_labels(labels_to_classes(labels), window).double()
    probs = probs.clamp_min(PHASE_BLIND_FLOOR) * class_weights.double()
    probs = probs / probs.sum(-1, keepdim=True)
    return (temperature * probs.log()).float()


def checkpoint_action_mode(tokenizer) -> str:
    """The sim action mode of the checkpoint's tokenizer: 14 dims are the end-effector layout."""
    from lerobot_saivla.robot.model import action_mode_of

    return action_mode_of(len(tokenizer.step))


def run_episode(suite: str, task_id: int, seed: int, variant: str, tokenizer, policy_config) -> dict:
    from lerobot_saivla.envs.bimanual_env import SaiVLABimanualEnv
    from lerobot_saivla.envs.expert import ScriptedExpert
    from lerobot_saivla.eval.metrics import JITTER_DEADBAND, jerk, jitter_rate
    from lerobot_saivla.executor import TernaryExecutor
    from lerobot_saivla.modeling_saivla import executor_target_bounds
    from lerobot_saivla.robot.model import CONTROL_FPS, STATE_NAMES
    from lerobot_saivla.rollout import run_episode as run
    from lerobot_saivla.tokenizer import labels_to_classes

    mode = checkpoint_action_mode(tokenizer)
    env, shadow = (SaiVLABimanualEnv(suite, task_id, 32, 32, action_mode=mode) for _ in range(2))
    horizon = int(policy_config.chunk_size)
    if variant == "ternary_half_step":
        tokenizer = _scaled_tokenizer(tokenizer, 0.5)
    executor_settings = _executor_config(policy_config, variant)
    executor = TernaryExecutor(tokenizer.step, executor_settings, dim_kinds=tokenizer.calibration.dim_kinds,
                               class_weights=tokenizer.class_weights,
                               target_bounds=executor_target_bounds(policy_config, tokenizer.calibration))  # fmt: skip
    expert, path = None, []  # path: accepted joint targets, for jitter and jerk as `saivla eval`

    def reset(env) -> None:
        nonlocal expert
        shadow.reset(seed=seed)  # same objects and pot; its state is overwritten from `env` before each plan
        expert = ScriptedExpert(env if variant == "expert" else shadow)
        expert.reset()
        path.append(env.commanded_target.astype(np.float64))

    def act(env, observation: dict, step: int) -> np.ndarray:
        if variant == "expert":
            return expert.act()
        if executor.needs_chunk:
            targets = torch.as_tensor(lookahead(env, shadow, expert, horizon))[None]  # (1, K, D)
            measured = torch.as_tensor(observation["agent_pos"], dtype=torch.float64)[None]  # (1, D)
            anchor = torch.as_tensor(env.commanded_action, dtype=torch.float64)[None]
            labels = tokenizer.encode(targets, anchor if variant == "ternary_command_anchor" else measured).labels
            if variant.startswith("ternary_phase_blind"):
                logits = phase_blind_logits(labels, executor_settings.temperature, tokenizer.class_weights)
            else:
                logits = ONE_HOT_LOGIT * torch.nn.functional.one_hot(labels_to_classes(labels), 3).float()
            executor.start_chunk(logits, measured.float())
        return executor.step()[0].numpy()

    def record(transition) -> None:  # the joint targets the env accepted, in either mode (as `saivla eval`)
        path.append(np.asarray(transition.infos[0]["joint_target"], dtype=np.float64))

    info = run(env, act, seed, max_steps=env.spec_task.max_steps, reset=reset, observers=[record]).info
    env.close()
    shadow.close()
    path, joints = np.array(path), [i for i, name in enumerate(STATE_NAMES) if "gripper" not in name]
    return {"success": bool(info["is_success"]), "position_error": info.get("position_error"),
            "jitter": jitter_rate(path, JITTER_DEADBAND, joints),
            "jerk": jerk(path, 1.0 / CONTROL_FPS, joints)["mean_abs"]}  # fmt: skip


def _finished_episodes(path: Path, policy_path: Path) -> dict[tuple, dict]:
    """Episodes of earlier runs with the same checkpoint, keyed by (row, suite, task, seed)."""
    done = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:  # the line a killed run was writing: that episode runs again
                continue
            if record["policy_path"] == str(policy_path):
                done[(record["variant"], record["suite"], record["task_id"], record["seed"])] = record["result"]
    return done


def _append_episode(path: Path, policy_path: Path, key: tuple, result: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    variant, suite, task_id, seed = key
    record = {"policy_path": str(policy_path), "variant": variant, "suite": suite, "task_id": task_id, "seed": seed,
              "result": result}  # fmt: skip
    with path.open("a") as handle:  # one line per episode: a killed run loses at most the episode it was in
        handle.write(json.dumps(record) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def main() -> None:
    from lerobot_saivla import SaiVLAConfig
    from lerobot_saivla.executor import ExecutorConfig
    from lerobot_saivla.tokenizer import TernaryActionTokenizer, TernaryCalibration

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", type=Path, required=True, help="a saivla checkpoint: its tokenizer and "
                        "executor settings are used (its weights are not)")  # fmt: skip
    parser.add_argument("--tasks", default="put_in_pot:0,1,2;move_by_distance:0,1,2")
    parser.add_argument("--seeds", type=int, default=10, help="episodes per task and variant")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    parser.add_argument("--name", default="ternary_oracle", help="report file stem in --output-dir")
    parser.add_argument(
        "--episodes-file",
        type=Path,
        default=None,
        help="finished episodes, JSON lines (default: <output-dir>/<name>_episodes.jsonl)",
    )
    args = parser.parse_args()
    episodes_file = args.episodes_file or args.output_dir / f"{args.name}_episodes.jsonl"
    saved = json.loads((args.policy_path / "config.json").read_text())
    if saved.get("type") != "saivla" or not saved.get("tokenizer_calibration"):
        raise SystemExit(f"{args.policy_path} is not a saivla checkpoint with a calibrated tokenizer (config.json).")
    policy_config = SaiVLAConfig.from_pretrained(args.policy_path)
    tokenizer = TernaryActionTokenizer(TernaryCalibration.from_dict(policy_config.tokenizer_calibration))
    tasks = [(suite, int(t)) for part in args.tasks.split(";") for suite, ids in [part.split(":")]
             for t in ids.split(",")]  # fmt: skip
    start = time.perf_counter()
    done = _finished_episodes(episodes_file, args.policy_path)
    rows = []
    jobs = [(v, s, t) for v in args.variants for s, t in tasks]
    with tqdm(total=len(jobs) * args.seeds, desc="oracle episodes") as bar:
        for variant, suite, task_id in jobs:
            episodes = []
            for e in range(args.seeds):
                seed = SEED_BASE + 1000 * task_id + e + (0 if suite == "put_in_pot" else 500)
                key = (variant, suite, task_id, seed)
                if key not in done:
                    done[key] = run_episode(suite, task_id, seed, variant, tokenizer, policy_config)
                    _append_episode(episodes_file, args.policy_path, key, done[key])
                episodes.append(done[key])
                bar.update()
            errors = [r["position_error"] for r in episodes if r["position_error"] is not None]
            rows.append({"variant": variant, "suite": suite, "task_id": task_id,
                         "success": sum(r["success"] for r in episodes) / len(episodes),
                         "position_error_median": statistics.median(errors) if errors else None,
                         "jitter": statistics.mean(r["jitter"] for r in episodes),
                         "jerk": statistics.mean(r["jerk"] for r in episodes), "episodes": len(episodes)})  # fmt: skip
    report = {"command": command_line(), "policy_path": str(args.policy_path), "seeds": args.seeds,
              "action_mode": checkpoint_action_mode(tokenizer),
              "executor": {k: getattr(policy_config, k) for k in ("temperature_end", "hysteresis_up", "hysteresis_down",
                           "return_to_zero_margin", "ema_alpha", "entropy_cap", "chunk_size", "decoding")},
              "anchoring": {name: getattr(ExecutorConfig(), name) for name in ANCHORING},
              "tokenizer_step": tokenizer.step.tolist(), "variants": VARIANTS, "rows": rows,
              "wall_s": time.perf_counter() - start}  # fmt: skip
    write_report(args.output_dir, args.name, report, to_markdown(report))


def to_markdown(report: dict) -> str:
    tasks = sorted({(r["suite"], r["task_id"]) for r in report["rows"]})
    lines = [
        "# Ternary oracle: the expert's own next K targets through saivla's tokenizer and executor",
        "",
        f"Command: `{report['command']}`  ",
        f"{report['seeds']} episodes per task and row, closed loop in the sim "
        f"({report.get('action_mode', 'joint')} action mode); executor settings of the checkpoint: "
        + ", ".join(f"{k} {v}" for k, v in report["executor"].items())
        + "; anchoring (this version's defaults): "
        + ", ".join(f"{k} {v}" for k, v in report["anchoring"].items())
        + f"; wall time of the last invocation {report['wall_s']:.0f} s (finished episodes are reused).",
        "",
        "| row | " + " | ".join(f"{s}/{t}" for s, t in tasks) + " | mean success | jitter | jerk rad/s³ |",
        "| --- | " + " | ".join("---" for _ in tasks) + " | --- | --- | --- |",
    ]
    for variant in dict.fromkeys(r["variant"] for r in report["rows"]):
        mine = {(r["suite"], r["task_id"]): r for r in report["rows"] if r["variant"] == variant}
        cells = []
        for key in tasks:
            row = mine[key]
            error = row["position_error_median"]
            cells.append(f"{100 * row['success']:.0f} %" + (f" ({100 * error:.1f} cm)" if error is not None else ""))
        mean = {m: statistics.mean(mine[k][m] for k in tasks) for m in ("success", "jitter", "jerk")}
        lines.append(f"| `{variant}` | " + " | ".join(cells) + f" | {100 * mean['success']:.0f} % | "
                     f"{mean['jitter']:.3f} | {mean['jerk']:.1f} |")  # fmt: skip
    lines += ["", "Rows: " + "; ".join(f"`{k}`: {v}" for k, v in report["variants"].items()
                                       if any(r["variant"] == k for r in report["rows"])) + ".",
              "Cells: success (median position error of move_by_distance tasks); jitter and jerk: means over "
              "tasks, as `saivla eval` measures them on the joint targets the env accepted."]  # fmt: skip
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
