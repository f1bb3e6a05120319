"""Two or more `saivla eval` results side by side, per task and per suite: success, position error, jitter, jerk (on
the accepted joint targets), progress short of success, the latency split, FLOPs and SR_cn, mean ± std over the
evaluation's runs, with each policy's training cost in CPU-minutes (the first-pretrained-policy issue's results
table: the shipped `saivla` against ACT at its last point).

    python -m experiments.side_by_side --eval "saivla (shipped)=$RUNS/eval_att_reach" \
        --eval "ACT told the pose=$RUNS/eval_act_pose" --cpu-min "saivla (shipped)=362" \
        --cpu-min "ACT told the pose=85.6" --name shipped_vs_act_5x10

Every evaluation must cover the same tasks with the same runs × episodes (the same seeds), else it refuses.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report

METRICS = ("success", "position_error_median", "jitter", "jerk")
PROGRESS_METRICS = ("closest_approach_median", "object_moved_median", "object_lifted_median", "intervention_rate")


def pooled(values: list[float]) -> dict:
    """Mean ± population std of ``values`` (NaN mean when empty)."""
    return {"mean": statistics.mean(values), "std": statistics.pstdev(values) if len(values) > 1 else 0.0,
            "n": len(values)} if values else {"mean": float("nan"), "std": 0.0, "n": 0}  # fmt: skip


def pooled_task_metrics(results: list[dict], task: str) -> dict:
    """One task's metrics pooled over every (evaluation, run) of ``results`` (`saivla eval` results.json dicts):
    each metric's mean ± std, SR_cn's, the compute (f_fwd, f_eff, GFLOP per Cerebellum forward) and the median
    latency per call of the Cerebrum and the Cerebellum (the first evaluation's)."""

    def per_run(metric: str) -> list[float]:  # an older evaluation may lack a metric
        return [value[metric] for result in results for value in result["tasks"][task]["runs"].values()
                if value.get(metric) is not None]  # fmt: skip

    compute = results[0]["compute"]
    row = {metric: pooled(per_run(metric)) for metric in (*METRICS, *PROGRESS_METRICS)}
    sr_cn = [result["tasks"][task]["summary"]["sr_cn"]["mean"] for result in results]
    row["sr_cn"] = pooled([value for value in sr_cn if value == value])
    row.update(f_fwd=compute["f_fwd"], f_eff=compute["f_eff"], gflop_per_forward=compute["flops_cere_per_fwd"] / 1e9,
               latency_ms={role: compute["latency"][role]["median_ms_per_call"]
                           for role in ("cerebrum", "cerebellum")})  # fmt: skip
    return row


def sample_stat(values: list[float]) -> dict:
    """Mean ± sample std of ``values``, as `saivla eval` summarizes its runs."""
    return {"mean": statistics.mean(values), "std": statistics.stdev(values) if len(values) > 1 else 0.0,
            "n": len(values)}  # fmt: skip


def evaluation_row(result: dict, task: str) -> dict:
    """One evaluation's row for ``task``: its own summary over runs (mean ± sample std, the numbers of its
    results.md) for every metric it has, SR_cn included, with the compute and latency of `pooled_task_metrics`."""
    row = pooled_task_metrics([result], task)
    summary = result["tasks"][task]["summary"]
    row.update({metric: summary[metric] for metric in (*METRICS, *PROGRESS_METRICS, "sr_cn") if metric in summary})
    return row


def _protocol(result: dict) -> dict:
    """Tasks → (runs, episodes per run): what must match for two evaluations to be compared seed for seed."""
    return {task: (len(entry["runs"]), sorted({run["episodes"] for run in entry["runs"].values()}))
            for task, entry in result["tasks"].items()}  # fmt: skip


def side_by_side(evaluations: dict[str, dict], cpu_min: dict[str, float]) -> dict:
    """Label → results.json dict, label → training CPU-minutes → per-task rows and per-suite success means."""
    protocols = {label: _protocol(result) for label, result in evaluations.items()}
    first_label, first = next(iter(protocols.items()))
    for label, protocol in protocols.items():
        if protocol != first:
            raise ValueError(f"{label!r} was evaluated on other tasks / runs × episodes than {first_label!r} "
                             f"({protocol} vs {first}): evaluate both with the same --tasks, --runs and "
                             "--episodes.")  # fmt: skip
    rows = [{"task": task, "policy": label, "cpu_min": cpu_min.get(label), **evaluation_row(result, task)}
            for task in first for label, result in evaluations.items()]  # fmt: skip
    suites = {}
    for label, result in evaluations.items():
        for task, entry in result["tasks"].items():
            suite = task.split("/")[0]
            suites.setdefault(suite, {}).setdefault(label, []).extend(run["success"] for run in entry["runs"].values())
    suite_rows = [{"suite": suite, "policy": label, "success": sample_stat(values)}
                  for suite, by_label in suites.items() for label, values in by_label.items()]  # fmt: skip
    return {"rows": rows, "suites": suite_rows, "protocol": {task: list(p) for task, p in first.items()}}


def _cell(stat: dict, scale: float, digits: int) -> str:
    from lerobot_saivla.eval.runner import format_mean_std

    return format_mean_std(stat, scale, digits)


def to_markdown(name: str, report: dict, sources: dict[str, str]) -> str:
    runs, episodes = next(iter(report["protocol"].values()))
    lines = [
        f"# {name}: {' vs '.join(sources)}, seed for seed",
        "",
        f"Command: `{report['command']}`  ",
        "Evaluations: " + "; ".join(f"{label}: `{path}`" for label, path in sources.items()) + ".  ",
        f"{runs} runs × {episodes[0]} episodes per task (the same seeds for every policy); mean ± sample std over "
        "runs (per suite: over its tasks' runs). "
        "Jitter and jerk on the accepted joint targets; SR_cn = success per TFLOP/s of the policy's compute.",
        "",
        "| suite | policy | training CPU-min | success % |",
        "| --- | --- | --- | --- |",
    ]
    cpu = {row["policy"]: row["cpu_min"] for row in report["rows"]}
    for row in report["suites"]:
        minutes = "–" if cpu[row["policy"]] is None else f"{cpu[row['policy']]:g}"
        lines.append(f"| {row['suite']} | {row['policy']} | {minutes} | {_cell(row['success'], 100, 1)} |")
    lines += [
        "",
        "| task | policy | success % | position error cm | jitter | jerk rad/s³ | latency Cerebrum / Cerebellum ms "
        "| GFLOP per forward | f_fwd Hz | SR_cn |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in report["rows"]:
        latency = " / ".join("–" if v is None else f"{v:.1f}" for v in row["latency_ms"].values())
        lines.append(
            f"| {row['task']} | {row['policy']} | {_cell(row['success'], 100, 1)} | "
            f"{_cell(row['position_error_median'], 100, 2)} | {_cell(row['jitter'], 1, 3)} | "
            f"{_cell(row['jerk'], 1, 1)} | {latency} | {row['gflop_per_forward']:.2f} | {row['f_fwd']:.2f} | "
            f"{_cell(row['sr_cn'], 1, 1)} |"
        )
    lines += [
        "",
        "Progress short of success (medians over each run's episodes):",
        "",
        "| task | policy | closest approach cm | object moved cm | object lifted cm | interventions % |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in report["rows"]:
        lines.append(
            f"| {row['task']} | {row['policy']} | {_cell(row['closest_approach_median'], 100, 1)} | "
            f"{_cell(row['object_moved_median'], 100, 1)} | {_cell(row['object_lifted_median'], 100, 1)} | "
            f"{_cell(row['intervention_rate'], 100, 1)} |"
        )
    return "\n".join(lines) + "\n"


def _labelled(items: list[str], flag: str) -> dict[str, str]:
    pairs = [item.split("=", 1) for item in items]
    bad = [item for item, pair in zip(items, pairs, strict=True) if len(pair) != 2 or not pair[0] or not pair[1]]
    if bad:
        raise SystemExit(f"{flag} takes LABEL=VALUE (e.g. {flag} 'saivla=runs/eval_saivla'); got {bad}.")
    return dict(pairs)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--eval", action="append", required=True, metavar="LABEL=DIR",
                        help="A `saivla eval` output folder (its results.json), with the label to show.")  # fmt: skip
    parser.add_argument("--cpu-min", action="append", default=[], metavar="LABEL=MINUTES",
                        help="The labelled policy's training cost in CPU-minutes.")  # fmt: skip
    parser.add_argument("--name", default="side_by_side")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    args = parser.parse_args(argv)
    sources = _labelled(args.eval, "--eval")
    cpu_min = {label: float(value) for label, value in _labelled(args.cpu_min, "--cpu-min").items()}
    unknown = sorted(set(cpu_min) - set(sources))
    if unknown:
        raise SystemExit(f"--cpu-min names {unknown}, which no --eval labels ({sorted(sources)}).")
    evaluations = {}
    for label, folder in sources.items():
        path = Path(folder) / "results.json"
        if not path.is_file():
            raise SystemExit(f"No {path}: --eval takes a `saivla eval --output-dir` folder.")
        evaluations[label] = json.loads(path.read_text())
    try:
        report = side_by_side(evaluations, cpu_min)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    report["command"] = command_line()
    report["sources"] = sources
    write_report(args.output_dir, args.name, report, to_markdown(args.name, report, sources))


if __name__ == "__main__":
    main()
