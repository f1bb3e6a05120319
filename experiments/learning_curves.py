"""Learning curves against training CPU-minutes, several policies in one plot, from evaluations already made (the
first-pretrained-policy issue's item 6: `saivla` and ACT along both curves, and compared at the same compute).

    python -m experiments.learning_curves \
        --point "saivla told the pose=experiments/results/ladder_r1_pose_step4000.json" \
        --point "saivla told the pose=experiments/results/ladder_r1_anneal128.json@332" \
        --point "ACT told the pose=$RUNS/eval_act_pose_100@16.7" \
        --point "saivla from pixels alone=experiments/results/ladder_r2_pixels_5h_curve.json" \
        --compare "saivla told the pose" "ACT told the pose" --name learning_curves

A point is ``SERIES=SOURCE[@CPU_MINUTES]``; SOURCE is one of what this project's tools write:

- a `saivla eval` output folder or its ``results.json`` (the CPU-minutes must be given);
- an `experiments.train_budget` report of one checkpoint (``--stages eval report``: rows per task; the CPU-minutes
  default to its state's CPU time at the evaluated checkpoint);
- an `experiments.train_budget` learning curve (``<name>_curve.json``: every row, the included ones too, is a point
  of the series, at its own CPU-minutes).

Per suite, success is the mean over its tasks' evaluation runs. ``--compare A B`` (repeatable) tabulates, at each of
B's points, A's last point measured at no more CPU-minutes (what A's curve had reached with that compute), and both
series' last points. Writes ``<name>.md``, ``<name>.json`` and ``<name>.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.report import EXPERIMENT_RESULTS, command_line, write_report
from lerobot_saivla.utils.io import atomic_savefig


def _suite(task: str) -> str:
    return task.split("/")[0]


def _mean_of(pairs: list[tuple[float, int]]) -> dict:
    """(mean, n) pairs → their n-weighted mean and total n."""
    total = sum(n for _, n in pairs)
    return {"mean": sum(mean * n for mean, n in pairs) / total, "n": total}


def eval_points(result: dict) -> dict[str, dict]:
    """A `saivla eval` results.json → suite → success mean over every run of its tasks, runs and episodes."""
    runs: dict[str, list[dict]] = {}
    for task, entry in result["tasks"].items():
        runs.setdefault(_suite(task), []).extend(entry["runs"].values())
    return {suite: {**_mean_of([(run["success"], 1) for run in values]),
                    "episodes": sum(run["episodes"] for run in values)}
            for suite, values in runs.items()}  # fmt: skip


def report_points(report: dict) -> dict[str, dict]:
    """A train_budget report of one checkpoint (rows per task, success over its (seed, run) pairs) → suite →
    success mean over them and their count."""
    by_suite: dict[str, list[tuple[float, int]]] = {}
    for row in report["rows"]:
        by_suite.setdefault(_suite(row["task"]), []).append((row["success"]["mean"], row["success"]["n"]))
    return {suite: _mean_of(pairs) for suite, pairs in by_suite.items()}


def report_cpu_min(report: dict, source: str) -> float:
    """The CPU-minutes of a train_budget report's evaluated checkpoint (its single run's state)."""
    runs = list(report.get("state", {}).get("runs", {}).values())
    if len(runs) != 1:
        raise ValueError(f"{source} holds {len(runs)} training runs; give the point's CPU-minutes: {source}@MINUTES.")
    run = runs[0]
    step = run.get("checkpoint_step")
    cpu_s = run.get("checkpoint_cpu_s", {}).get(str(step), run["cpu_s"])
    return cpu_s / 60


def load_points(series: str, source: str) -> list[dict]:
    """One ``--point`` → rows {series, suite, cpu_min, success: {mean, n}, source}."""
    path_text, minutes = source, None
    if "@" in source:
        head, tail = source.rsplit("@", 1)
        try:
            path_text, minutes = head, float(tail)
        except ValueError:
            pass  # an '@' inside the path (e.g. eval@TAG): no CPU-minutes given
    path = Path(path_text)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise ValueError(f"No {path}: a point's source is a `saivla eval` folder, its results.json, or a "
                         "train_budget report or curve JSON.")  # fmt: skip
    data = json.loads(path.read_text())
    if "tasks" in data:  # saivla eval
        if minutes is None:
            raise ValueError(f"{source} is a `saivla eval` result, which does not record what its policy cost to "
                             f"train: give it as {source}@MINUTES.")  # fmt: skip
        by_suite = eval_points(data)
    elif data.get("rows") and "suite" in data["rows"][0]:  # a train_budget learning curve
        if minutes is not None:
            raise ValueError(f"{source}: a learning curve's rows carry their own CPU-minutes; drop the @MINUTES.")
        return [{"series": series, "suite": row["suite"], "cpu_min": row["cpu_min"],
                 "success": {"mean": row["success"]["mean"], "n": row["success"]["n"]}, "source": path_text}
                for row in data["rows"] + data.get("included_rows", [])]  # fmt: skip
    elif data.get("rows") and "task" in data["rows"][0]:  # a train_budget report of one checkpoint
        by_suite = report_points(data)
        if minutes is None:
            minutes = report_cpu_min(data, source)
    else:
        raise ValueError(f"{path} is neither a `saivla eval` results.json nor a train_budget report or curve.")
    return [{"series": series, "suite": suite, "cpu_min": minutes, "success": success, "source": path_text}
            for suite, success in by_suite.items()]  # fmt: skip


def _points(rows: list[dict], suite: str, series: str) -> list[dict]:
    """``series``' points on ``suite``, cheapest first."""
    return sorted((r for r in rows if r["suite"] == suite and r["series"] == series), key=lambda r: r["cpu_min"])


def compare(rows: list[dict], first: str, second: str) -> list[dict]:
    """At each of ``second``'s points (per suite): ``first``'s last point at no more CPU-minutes, and both series'
    last points (a None where ``first`` has no point that cheap)."""
    out = []
    for suite in dict.fromkeys(row["suite"] for row in rows):
        mine, theirs = _points(rows, suite, first), _points(rows, suite, second)
        if not mine or not theirs:
            continue
        for point in theirs:
            reached = [r for r in mine if r["cpu_min"] <= point["cpu_min"]]
            out.append({"suite": suite, "at": "equal CPU-minutes", "cpu_min": point["cpu_min"],
                        second: point["success"]["mean"],
                        first: reached[-1]["success"]["mean"] if reached else None,
                        f"{first} CPU-min": reached[-1]["cpu_min"] if reached else None})  # fmt: skip
        out.append({"suite": suite, "at": "last points", "cpu_min": theirs[-1]["cpu_min"],
                    second: theirs[-1]["success"]["mean"], first: mine[-1]["success"]["mean"],
                    f"{first} CPU-min": mine[-1]["cpu_min"]})  # fmt: skip
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = list(dict.fromkeys(row["suite"] for row in rows))
    figure, axes = plt.subplots(1, len(suites), figsize=(5.5 * len(suites), 3.8), squeeze=False)
    for axis, suite in zip(axes[0], suites, strict=True):
        for series in dict.fromkeys(row["series"] for row in rows):
            points = _points(rows, suite, series)
            axis.plot([r["cpu_min"] for r in points], [100 * r["success"]["mean"] for r in points], "o-",
                      label=series)  # fmt: skip
        axis.set(title=suite, xlabel="training CPU-minutes", ylabel="success %", ylim=(-3, 103))
        axis.legend(fontsize=7)
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=100)
    plt.close(figure)


def _percent(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def to_markdown(name: str, report: dict) -> str:
    lines = [f"# {name}: success against training CPU-minutes", "", f"Command: `{report['command']}`  ",
             "Per suite: success % as the mean over its tasks' evaluation runs (n: runs, of 10 episodes each in this "
             "project's protocols), at the training CPU-minutes of each evaluated checkpoint.", "",
             "| suite | series | CPU-min | success % | n | source |",
             "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for row in sorted(report["rows"], key=lambda r: (r["suite"], r["series"], r["cpu_min"])):
        lines.append(f"| {row['suite']} | {row['series']} | {row['cpu_min']:.1f} | "
                     f"{_percent(row['success']['mean'])} | {row['success']['n']} | `{row['source']}` |")  # fmt: skip
    for comparison in report["comparisons"]:
        first, second = comparison["series"]
        lines += ["", f"{first} against {second}: at each of {second}'s points, {first}'s last point measured at no "
                  f"more CPU-minutes; then both series' last points.", "",
                  f"| suite | at | CPU-min | {second} % | {first} % | {first} CPU-min |",
                  "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
        for row in comparison["rows"]:
            minutes = row[f"{first} CPU-min"]
            lines.append(f"| {row['suite']} | {row['at']} | {row['cpu_min']:.1f} | {_percent(row[second])} | "
                         f"{_percent(row[first])} | {'–' if minutes is None else f'{minutes:.1f}'} |")  # fmt: skip
    lines += ["", f"![learning curves]({name}.png)"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--point", action="append", required=True, metavar="SERIES=SOURCE[@CPU_MIN]",
                        help="One evaluated checkpoint (or a whole learning curve) of a labelled series.")  # fmt: skip
    parser.add_argument("--compare", nargs=2, action="append", default=[], metavar=("A", "B"),
                        help="Tabulate series A at each of series B's CPU-minutes, and both last points.")  # fmt: skip
    parser.add_argument("--name", default="learning_curves")
    parser.add_argument("--output-dir", type=Path, default=EXPERIMENT_RESULTS)
    args = parser.parse_args(argv)
    rows = []
    for point in args.point:
        series, _, source = point.partition("=")
        if not series or not source:
            raise SystemExit(f"--point takes SERIES=SOURCE[@CPU_MIN] (e.g. --point 'ACT=runs/eval_act@85.6'); "
                             f"got {point!r}.")  # fmt: skip
        try:
            rows += load_points(series, source)
        except ValueError as error:
            raise SystemExit(str(error)) from None
    names = set(row["series"] for row in rows)
    unknown = sorted({name for pair in args.compare for name in pair} - names)
    if unknown:
        raise SystemExit(f"--compare names {unknown}, which no --point labels ({sorted(names)}).")
    report = {"command": command_line(), "rows": rows,
              "comparisons": [{"series": pair, "rows": compare(rows, *pair)} for pair in args.compare]}  # fmt: skip
    write_report(args.output_dir, args.name, report, to_markdown(args.name, report))
    plot(rows, args.output_dir / f"{args.name}.png")


if __name__ == "__main__":
    main()
