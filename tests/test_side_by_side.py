"""experiments/side_by_side.py: two `saivla eval` results in one table, per task and per suite, seed for seed."""

import json
import statistics

import pytest

from experiments.side_by_side import main, side_by_side


def _result(successes: dict[str, list[float]], jitter: float, gflop: float, episodes: int = 10) -> dict:
    """A results.json as `saivla eval` writes it, reduced to what the table reads."""
    tasks = {}
    for task, per_run in successes.items():
        runs = {str(r): {"success": s, "jitter": jitter, "jerk": 2.0, "position_error_median": 0.05,
                         "closest_approach_median": 0.01, "object_moved_median": 0.2, "object_lifted_median": 0.1,
                         "intervention_rate": 0.1, "episodes": episodes} for r, s in enumerate(per_run)}  # fmt: skip
        summary = {"success": {"mean": statistics.mean(per_run), "std": statistics.stdev(per_run), "n": len(per_run)},
                   "sr_cn": {"mean": statistics.mean(per_run) / gflop, "std": 0.5, "n": len(per_run)}}  # fmt: skip
        tasks[task] = {"runs": runs, "summary": summary}
    compute = {
        "f_fwd": 1.0,
        "f_eff": 20.0,
        "flops_cere_per_fwd": gflop * 1e9,
        "latency": {"cerebrum": {"median_ms_per_call": 200.0}, "cerebellum": {"median_ms_per_call": 40.0}},
    }
    return {"tasks": tasks, "compute": compute}


def test_the_table_pools_each_policys_runs_per_task_and_per_suite(tmp_path):
    saivla = _result({"put_in_pot/0": [0.4, 0.6], "put_in_pot/1": [0.2, 0.2], "move_by_distance/0": [0.0, 0.1]},
                     jitter=0.01, gflop=0.3)  # fmt: skip
    act = _result({"put_in_pot/0": [0.0, 0.0], "put_in_pot/1": [0.0, 0.0], "move_by_distance/0": [0.0, 0.0]},
                  jitter=0.6, gflop=1.5)  # fmt: skip
    report = side_by_side({"saivla": saivla, "ACT": act}, {"saivla": 362.0, "ACT": 85.6})
    first = report["rows"][0]
    assert (first["task"], first["policy"], first["cpu_min"]) == ("put_in_pot/0", "saivla", 362.0)
    assert first["success"]["mean"] == pytest.approx(0.5)  # the evaluation's own summary: sample std over its runs
    assert first["success"]["std"] == pytest.approx(statistics.stdev([0.4, 0.6])) and first["sr_cn"]["std"] == 0.5
    assert first["jitter"] == {"mean": 0.01, "std": 0.0, "n": 2}  # a metric its summary lacks: pooled over the runs
    assert first["gflop_per_forward"] == pytest.approx(0.3) and first["latency_ms"]["cerebellum"] == 40.0
    suites = {(row["suite"], row["policy"]): row["success"] for row in report["suites"]}
    assert suites["put_in_pot", "saivla"]["mean"] == pytest.approx(0.35)  # 4 runs of 2 tasks
    assert suites["put_in_pot", "saivla"]["std"] == pytest.approx(statistics.stdev([0.4, 0.6, 0.2, 0.2]))
    assert suites["put_in_pot", "saivla"]["n"] == 4 and suites["move_by_distance", "ACT"]["mean"] == 0.0

    for label, result in (("saivla", saivla), ("act", act)):
        (tmp_path / label).mkdir()
        (tmp_path / label / "results.json").write_text(json.dumps(result))
    main(["--eval", f"saivla={tmp_path / 'saivla'}", "--eval", f"ACT={tmp_path / 'act'}", "--cpu-min", "saivla=362",
          "--name", "pair", "--output-dir", str(tmp_path / "out")])  # fmt: skip
    markdown = (tmp_path / "out" / "pair.md").read_text()
    assert "| put_in_pot | saivla | 362 | 35.0 ± 19.1 |" in markdown
    assert "| put_in_pot | ACT | – | 0.0 ± 0.0 |" in markdown
    assert "| put_in_pot/0 | ACT | 0.0 ± 0.0 | 5.00 ± 0.00 | 0.600 ± 0.000 |" in markdown
    assert json.loads((tmp_path / "out" / "pair.json").read_text())["sources"]["ACT"] == str(tmp_path / "act")


def test_it_refuses_evaluations_that_do_not_share_the_seeds(tmp_path):
    two_runs = _result({"put_in_pot/0": [0.4, 0.6]}, jitter=0.01, gflop=0.3)
    five_runs = _result({"put_in_pot/0": [0.0] * 5}, jitter=0.6, gflop=1.5)
    with pytest.raises(ValueError, match=r"'ACT' was evaluated on other tasks / runs × episodes than 'saivla'"):
        side_by_side({"saivla": two_runs, "ACT": five_runs}, {})
    with pytest.raises(SystemExit, match="LABEL=VALUE"):
        main(["--eval", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"No .*results\.json: --eval takes a `saivla eval --output-dir` folder"):
        main(["--eval", f"saivla={tmp_path}", "--output-dir", str(tmp_path / "out")])
    with pytest.raises(SystemExit, match=r"--cpu-min names \['ACT'\]"):
        main(["--eval", f"saivla={tmp_path}", "--cpu-min", "ACT=3"])
    assert not (tmp_path / "out").exists()
