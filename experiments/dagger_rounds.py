"""Question: over a chain of DAgger rounds (`experiments.dagger`, round k starting from round k-1's dagger checkpoint),
does each round's takeover data keep bringing the hand closer?

Result: only the first round's gain is large: along the dagger chain the closest approach goes 34.0 → 11.2 → 9.4 →
13.3 cm on move_by_distance and 36.1 → 27.8 → 21.8 → 29.2 cm on put_in_pot, later changes within the 2 × 5-episode
spread; each round's start reproduces the previous round's dagger arm exactly (experiments/results/
saivla_dagger_rounds.md).

    python -m experiments.dagger_rounds --reports experiments/results/saivla_dagger.json \
        experiments/results/saivla_dagger2.json experiments/results/saivla_dagger3.json --name saivla_dagger_rounds

DAgger rounds side by side: each round's report as one table and one plot of the closest approach per suite over the
rounds.

Each round contributes its fine-tuned arms (control: the same fine-tuning on the previous data; dagger: on the
previous data + the round's takeovers); round 0 is the first round's start checkpoint. A later round's start is the
previous round's dagger checkpoint on the same seeds: it is not listed twice, but checked (`start_consistency`: the
evaluation is seeded per episode, so the two should agree exactly).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report
from lerobot_saivla.utils.io import atomic_savefig

METRICS = ("success", "closest_approach_median", "object_moved_median", "jitter")
SERIES = (  # (arms, x shift, style) of the plot's series
    (("start", "dagger"), 0.0, {"marker": "o", "color": "C1", "label": "dagger chain"}),
    (("control",), 0.05, {"marker": "s", "ls": "none", "color": "C0", "label": "control (no new takeovers)"}),
)


def round_rows(reports: list[dict]) -> list[dict]:
    """(round, arm, suite) rows: round 0 = the first report's start, round k = report k's control / dagger arms.
    Cumulative takeover episodes and fine-tuning CPU-minutes along the dagger chain."""
    rows, takeovers, cpu_min = [], 0, 0.0
    for k, report in enumerate(reports, start=1):
        arms = {row["arm"] for row in report["rows"]}
        if "dagger" not in arms or "start" not in arms:
            raise ValueError(
                f"Report {k} has arms {sorted(arms)}; expected 'start' and 'dagger' (an experiments.dagger report)."
            )
        previous_cpu = cpu_min
        takeovers += report["takeover_episodes"]
        cpu_min += report["training"]["dagger"]["cpu_s"] / 60
        for row in report["rows"]:
            if row["arm"] == "start" and k > 1:
                continue  # the previous round's dagger arm (see start_consistency)
            if row["arm"] == "start":
                entry = {"round": 0, "arm": "start", "takeovers": 0, "fine_tune_cpu_min": 0.0}
            else:
                fine_tune = report["training"][row["arm"]]["cpu_s"] / 60
                seen = takeovers if row["arm"] == "dagger" else takeovers - report["takeover_episodes"]
                entry = {
                    "round": k,
                    "arm": row["arm"],
                    "fine_tune_cpu_min": previous_cpu + fine_tune,
                    "takeovers": seen,
                }
            rows.append({**entry, "suite": row["suite"], **{metric: row[metric] for metric in METRICS}})
    return sorted(rows, key=lambda r: (r["suite"], r["round"], r["arm"]))


def start_consistency(reports: list[dict]) -> list[str]:
    """Per later round: whether its start's evaluation equals the previous round's dagger arm's (same checkpoint,
    same seeds), metric by metric."""
    lines = []
    for k in range(1, len(reports)):
        before = {row["suite"]: row for row in reports[k - 1]["rows"] if row["arm"] == "dagger"}
        now = {row["suite"]: row for row in reports[k]["rows"] if row["arm"] == "start"}
        differing = [f"{suite} {metric}" for suite in now for metric in METRICS
                     if suite in before and before[suite][metric] != now[suite][metric]]  # fmt: skip
        verdict = "identical" if not differing else "differs in " + ", ".join(differing)
        lines.append(f"- round {k + 1}'s start vs round {k}'s dagger arm (same checkpoint and seeds): {verdict}")
    return lines


def check_chain(reports: list[dict]) -> list[str]:
    """Each round k > 1 must start from round k-1's dagger checkpoint (when the reports record checkpoints)."""
    problems = []
    for k in range(1, len(reports)):
        previous, current = reports[k - 1].get("checkpoints"), reports[k].get("checkpoints")
        if previous and current and Path(previous["dagger"]) != Path(current["start"]):
            problems.append(
                f"round {k + 1} starts from {current['start']}, not round {k}'s dagger {previous['dagger']}"
            )
    return problems


def round_summaries(reports: list[dict]) -> list[str]:
    """One line per round: what its takeovers were (range of policy steps, count, generation time, the aggregate's
    cumulative attempts / expert failures)."""
    lines = []
    for k, report in enumerate(reports, start=1):
        generator = report["generator"]
        lo, hi = generator.get("takeover", {}).get("policy_steps", ("?", "?"))
        lines.append(
            f"- round {k}: {report['takeover_episodes']} takeovers (policy steps {lo}–{hi}, generation "
            f"{report['takeover_generation_wall_s'] / 60:.0f} min wall); the aggregate's {generator['attempts']} "
            f"attempts so far had {generator['failures']} expert failures"
        )
    return lines


def markdown(rows: list[dict], paths: list[Path], summaries: list[str]) -> str:
    from lerobot_saivla.eval.runner import format_mean_std as cell

    lines = ["# DAgger rounds", "", f"Command: `{command_line()}`  ", "Reports: " + ", ".join(f"`{p}`" for p in paths),
             "", "| suite | round | arm | takeovers | fine-tune CPU-min | success % | closest approach cm | object "
             "moved cm | jitter |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for row in rows:
        lines.append(
            f"| {row['suite']} | {row['round']} | {row['arm']} | {row['takeovers']} | {row['fine_tune_cpu_min']:.0f} | "
            f"{cell(row['success'], 100, 0)} | {cell(row['closest_approach_median'], 100, 1)} | "
            f"{cell(row['object_moved_median'], 100, 1)} | {cell(row['jitter'], 1, 3)} |"
        )
    lines += ["", "takeovers: expert takeover episodes in the arm's training data (cumulative); fine-tune CPU-min: "
              "cumulative along the dagger chain from round 0's checkpoint (a control adds its own round's "
              "fine-tuning to the previous rounds').", "", *summaries]  # fmt: skip
    return "\n".join(lines) + "\n"


def plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = list(dict.fromkeys(row["suite"] for row in rows))
    figure, axes = plt.subplots(1, len(suites), figsize=(4.5 * len(suites), 3.4), squeeze=False)
    for axis, suite in zip(axes[0], suites, strict=True):
        for arms, shift, style in SERIES:
            mine = [r for r in rows if r["suite"] == suite and r["arm"] in arms]
            if mine:
                approach = [r["closest_approach_median"] for r in mine]
                axis.errorbar([r["round"] + shift for r in mine], [100 * a["mean"] for a in approach],
                              yerr=[100 * a["std"] for a in approach], capsize=3, **style)  # fmt: skip
        axis.set_title(suite)
        axis.set_xlabel("DAgger round")
        axis.set_ylabel("closest approach, cm (lower: nearer)")
        axis.set_xticks(sorted({r["round"] for r in rows}))
        axis.legend(fontsize=7)
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=100)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--reports", type=Path, nargs="+", required=True, help="Reports of experiments.dagger (JSON), in order."
    )
    parser.add_argument("--name", default="saivla_dagger_rounds")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    args = parser.parse_args()
    missing = [str(p) for p in args.reports if not p.is_file()]
    if missing:
        parser.error(f"report(s) not found: {', '.join(missing)}; pass the JSON files experiments.dagger wrote.")
    reports = [json.loads(p.read_text()) for p in args.reports]
    problems = check_chain(reports)
    if problems:
        parser.error("the reports are not one chain of rounds: " + "; ".join(problems))
    rows, summaries = round_rows(reports), round_summaries(reports) + start_consistency(reports)
    report = {"command": command_line(), "reports": [str(p) for p in args.reports], "rows": rows, "rounds": summaries}
    write_report(args.output_dir, args.name, report, markdown(rows, args.reports, summaries))
    plot(args.output_dir / f"{args.name}.png", rows)


if __name__ == "__main__":
    main()
