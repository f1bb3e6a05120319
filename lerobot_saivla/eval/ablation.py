"""Ablation runner for the paper's grid (paper §Ablations), one factor at a time from a base configuration.

Inference-time factors (the Cerebrum interval N, the stability controls) re-evaluate the base checkpoint with the
factor overridden; training-time factors (K, Nc, layer fusion, ROI) train one checkpoint per value with the real
`lerobot-train` (same data, steps and seed) and evaluate it. Every point is evaluated by the compute-aware runner
(`runner.evaluate`, resumable) and the points share one table (JSON + Markdown) and one plot of success and SR_cn
against the factor.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from lerobot_saivla.eval.runner import EvalConfig, evaluate
from lerobot_saivla.utils.io import atomic_savefig, atomic_write, atomic_write_json

# Stability controls off: no hysteresis memory, no EMA, no entropy cap (the entropy of 3 classes never exceeds
# ln 3), and no return-to-zero margin (None: the paper's literal hysteresis).
STABILITY_OFF = {"hysteresis_up": 0.0, "hysteresis_down": 0.0, "ema_alpha": 0.0, "entropy_cap": math.log(3),
                 "return_to_zero_margin": None}  # fmt: skip

# Per-episode distances (m) tabulated next to success when the tasks have them: the move tasks' position error and
# the object tasks' progress short of success (`runner.PROGRESS_KEYS`).
DISTANCE_METRICS = ("position_error", "closest_approach", "object_moved")

# factor -> (stage, {value label: policy overrides}); the paper's grid.
FACTORS: dict[str, tuple[str, dict[str, dict]]] = {
    "N": ("inference", {str(n): {"cerebrum_interval": n} for n in (3, 5, 10)}),
    "stability": ("inference", {"on": {}, "off": STABILITY_OFF}),
    "ema": ("inference", {str(a): {"ema_alpha": a} for a in (0.8, 0.5, 0.0)}),  # the executor's EMA alone
    # Arm targets re-anchor on the measured state at every chunk with the EMA's debt cancelled, paid over 10 steps
    # (this version) or at once; or they integrate on the last command within 5δ of it, the EMA carried over (the
    # executor before the ternary oracle measured them).
    "anchor": ("inference", {
        "measured": {"reanchor_tolerance": 0.0, "restart_ema": True, "reanchor_steps": 10},
        "at_once": {"reanchor_tolerance": 0.0, "restart_ema": True, "reanchor_steps": 0},
        "lagged": {"reanchor_tolerance": 5.0, "restart_ema": False, "reanchor_steps": 0}}),
    # How the executor reads the head's probabilities: the paper's hysteresis (bang-bang on a predicted duty cycle:
    # rest or δ every step), or sigma-delta re-modulation of p(+1) - p(-1), which executes the predicted speed.
    "decoding": ("inference", {"hysteresis": {"decoding": "hysteresis"}, "sigma_delta": {"decoding": "sigma_delta"}}),
    "K": ("train", {str(k): {"chunk_size": k, "n_action_steps": k} for k in (5, 10, 20)}),
    "Nc": ("train", {str(n): {"pons_num_context_tokens": n} for n in (8, 16, 24, 32)}),
    "layers": ("train", {"last": {"cerebrum_layer_fractions": [1.0]}, "1": {"cerebrum_layer_fractions": [0.5]},
                         "2": {"cerebrum_layer_fractions": [0.5, 1.0]},
                         "3": {"cerebrum_layer_fractions": [0.0, 0.5, 1.0]}}),
    "roi": ("train", {"on": {"use_roi": True}, "off": {"use_roi": False}}),
}  # fmt: skip


@dataclass
class AblationConfig:
    """Args:
    factor: one of `FACTORS` (N, stability, ema, anchor, decoding, K, Nc, layers, roi).
    base: evaluation settings; ``base.policy_path`` is the checkpoint that inference-time factors override.
    output_dir: one sub-folder per value, plus ``ablation_<factor>.{json,md,png}``.
    values: labels of `FACTORS[factor]` to run (default: all); or ``points`` to give {label: overrides} directly.
    train_args: `lerobot-train` arguments shared by all training-time points (dataset, steps, batch size, the
        base policy flags); each point adds its overrides as ``--policy.<field>=<value>``.
    """

    factor: str
    base: EvalConfig
    output_dir: Path
    values: list[str] | None = None
    points: dict[str, dict] | None = None
    train_args: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.output_dir = Path(self.output_dir)
        if self.factor not in FACTORS:
            raise ValueError(f"Unknown ablation factor {self.factor!r}; expected one of {list(FACTORS)}.")
        grid = FACTORS[self.factor][1]
        if self.points is None:
            unknown = [v for v in self.values or [] if v not in grid]
            if unknown:
                raise ValueError(f"Factor {self.factor} has values {list(grid)}; got {unknown}.")
            self.points = {label: grid[label] for label in (self.values or list(grid))}
        if FACTORS[self.factor][0] == "train" and not self.train_args:
            raise ValueError(f"Factor {self.factor} changes training: give the lerobot-train arguments (train_args).")

    @property
    def stage(self) -> str:
        return FACTORS[self.factor][0]


def _policy_flags(overrides: dict) -> list[str]:
    return [f"--policy.{k}={json.dumps(v) if isinstance(v, list | tuple) else v}" for k, v in overrides.items()]


def train_point(config: AblationConfig, label: str, overrides: dict) -> Path:
    """Train one point with the real lerobot-train (skipped when its checkpoint exists: resumable)."""
    output = config.output_dir / label / "train"
    checkpoint = output / "checkpoints" / "last" / "pretrained_model"
    if checkpoint.exists():
        return checkpoint
    command = [str(Path(sys.executable).parent / "lerobot-train"), *config.train_args, f"--output_dir={output}",
               *_policy_flags(overrides)]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"lerobot-train failed for {config.factor} = {label}:\n{result.stderr[-3000:]}")
    return checkpoint


def run_ablation(config: AblationConfig, progress: bool = True) -> dict:
    """Evaluate every point of the factor; write the shared table and plot; returns the rows."""
    rows = []
    for label, overrides in config.points.items():
        if config.stage == "train":
            point = replace(config.base, policy_path=str(train_point(config, label, overrides)), policy_overrides={})
        else:
            point = replace(config.base, policy_overrides={**config.base.policy_overrides, **overrides})
        point = replace(point, output_dir=config.output_dir / label / "eval")
        results = evaluate(point, progress=progress)
        summaries = [task["summary"] for task in results["tasks"].values()]
        compute = results["compute"]
        rows.append(
            {
                "value": label,
                "overrides": overrides,
                "success": _mean_of(summaries, "success"),
                "jitter": _mean_of(summaries, "jitter"),
                "jerk": _mean_of(summaries, "jerk"),
                "sr_cn": _mean_of(summaries, "sr_cn"),
                **{metric: _mean_of(summaries, f"{metric}_median") for metric in DISTANCE_METRICS},
                "f_fwd": compute["f_fwd"],
                "C_flops_per_s": compute["C_flops_per_s"],
                "cerebellum_ms": compute["latency"]["cerebellum"]["median_ms_per_call"],
                "cerebrum_ms": compute["latency"]["cerebrum"]["median_ms_per_call"],
            }
        )
    report = {"factor": config.factor, "stage": config.stage, "rows": rows}
    write_ablation_report(config.output_dir, report)
    return report


def _mean_of(summaries: list[dict], metric: str) -> dict:
    """Mean over tasks of the per-task mean ± std over runs (std: root-mean-square of the per-task stds)."""
    present = [s[metric] for s in summaries if metric in s and s[metric].get("n")]
    means = [stat["mean"] for stat in present]
    stds = [stat["std"] for stat in present]
    if not means:
        return {"mean": float("nan"), "std": float("nan")}
    return {"mean": sum(means) / len(means), "std": math.sqrt(sum(v * v for v in stds) / len(stds))}


def write_ablation_report(output_dir: Path, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    factor = report["factor"]
    atomic_write_json(output_dir / f"ablation_{factor}.json", report)
    lines = [
        f"# Ablation: {factor} ({report['stage']}-time factor), one factor at a time",
        "",
        "| value | overrides | success % | position error cm | closest approach cm | object moved cm | jitter "
        "| jerk rad/s³ | f_fwd Hz | C GFLOP/s | SR_cn per TFLOP/s | Cerebellum ms | Cerebrum ms |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in report["rows"]:

        def fmt(stat, scale=1.0, digits=2):
            if stat is None or math.isnan(stat["mean"]):  # a metric these tasks do not have (or an older report)
                return "–"
            return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['std']:.{digits}f}"

        def ms(value):
            return "–" if value is None else f"{value:.1f}"

        lines.append(
            f"| {row['value']} | `{json.dumps(row['overrides'])}` | {fmt(row['success'], 100, 1)} | "
            + "".join(f"{fmt(row.get(metric), 100, 1)} | " for metric in DISTANCE_METRICS)
            + f"{fmt(row['jitter'], 1, 3)} | {fmt(row['jerk'], 1, 1)} | {row['f_fwd']:.2f} | "
            f"{row['C_flops_per_s'] / 1e9:.3f} | {fmt(row['sr_cn'], 1, 3)} | {ms(row['cerebellum_ms'])} | "
            f"{ms(row['cerebrum_ms'])} |"
        )
    atomic_write(output_dir / f"ablation_{factor}.md", lambda file: file.write("\n".join(lines) + "\n"))
    labels = [row["value"] for row in report["rows"]]
    figure, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for axis, metric, scale, name in ((axes[0], "success", 100, "success %"), (axes[1], "sr_cn", 1, "SR_cn")):
        axis.errorbar(labels, [scale * r[metric]["mean"] for r in report["rows"]],
                      yerr=[scale * r[metric]["std"] for r in report["rows"]], marker="o", capsize=3)  # fmt: skip
        axis.set(xlabel=factor, ylabel=name, title=f"{name} vs {factor}")
    figure.tight_layout()
    atomic_savefig(figure, output_dir / f"ablation_{factor}.png", dpi=80)
    plt.close(figure)
