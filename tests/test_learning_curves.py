"""experiments/learning_curves.py: success against training CPU-minutes from the project's three result formats."""

import json

import pytest

from experiments.learning_curves import compare, load_points, main


def _eval_result(successes: dict[str, list[float]]) -> dict:
    """A `saivla eval` results.json, reduced to what the curves read."""
    return {"tasks": {task: {"runs": {str(r): {"success": s, "episodes": 10} for r, s in enumerate(per_run)}}
                      for task, per_run in successes.items()}}  # fmt: skip


def _budget_report(successes: dict[str, float], step: int, cpu_s: dict[str, float]) -> dict:
    """A train_budget report of one checkpoint: rows per task (success over 2 (seed, run) pairs), its state."""
    return {"rows": [{"task": task, "variant": "saivla_fast", "success": {"mean": s, "std": 0.0, "n": 2}}
                     for task, s in successes.items()],
            "state": {"runs": {"saivla_fast_seed1000": {"cpu_s": 9999.0, "checkpoint_step": step,
                                                        "checkpoint_cpu_s": cpu_s}}}}  # fmt: skip


def _curve(points: list[tuple[str, float, float]]) -> dict:
    """A train_budget learning curve: rows per suite at their own CPU-minutes (the first its own, the rest included
    from an earlier curve)."""
    rows = [{"variant": "v", "seed": 1000, "suite": suite, "cpu_min": minutes,
             "success": {"mean": s, "std": 0.0, "n": 6}} for suite, minutes, s in points]  # fmt: skip
    return {"rows": rows[:1], "included_rows": rows[1:]}


def _write(path, payload) -> str:
    path.write_text(json.dumps(payload))
    return str(path)


def test_each_format_gives_per_suite_success_at_its_cpu_minutes(tmp_path):
    folder = tmp_path / "eval_act"
    folder.mkdir()
    _write(folder / "results.json", _eval_result({"put_in_pot/0": [0.0, 0.2], "put_in_pot/1": [0.1, 0.1],
                                                  "move_by_distance/0": [0.0, 0.0]}))  # fmt: skip
    rows = {row["suite"]: row for row in load_points("ACT", f"{folder}@85.6")}
    assert rows["put_in_pot"]["success"]["mean"] == pytest.approx(0.1) and rows["put_in_pot"]["success"]["n"] == 4
    assert rows["put_in_pot"]["success"]["episodes"] == 40 and rows["put_in_pot"]["cpu_min"] == 85.6

    report = _write(tmp_path / "r1.json", _budget_report({"put_in_pot/0": 0.5, "put_in_pot/1": 0.2,
                                                          "move_by_distance/0": 0.0}, 4000,
                                                         {"3750": 6000.0, "4000": 6894.0}))  # fmt: skip
    rows = {row["suite"]: row for row in load_points("R1", report)}
    assert rows["put_in_pot"]["success"] == {"mean": pytest.approx(0.35), "n": 4}
    assert rows["put_in_pot"]["cpu_min"] == pytest.approx(6894.0 / 60)  # the evaluated checkpoint's CPU time
    assert load_points("R1", f"{report}@332")[0]["cpu_min"] == 332.0  # given minutes win

    curve = _write(tmp_path / "r2_curve.json", _curve([("put_in_pot", 304.2, 0.017), ("put_in_pot", 51.0, 0.0)]))
    rows = load_points("R2", curve)
    assert [(row["series"], row["cpu_min"], row["success"]["mean"]) for row in rows] == [
        ("R2", 304.2, 0.017), ("R2", 51.0, 0.0)]  # fmt: skip  # included rows too, all under the series' label


def test_it_refuses_points_it_cannot_place(tmp_path):
    folder = tmp_path / "eval@tag"  # an '@' in the path is not read as CPU-minutes
    folder.mkdir()
    _write(folder / "results.json", _eval_result({"put_in_pot/0": [0.0]}))
    with pytest.raises(ValueError, match="does not record what its policy cost to train"):
        load_points("ACT", str(folder))
    with pytest.raises(ValueError, match="carry their own CPU-minutes"):
        load_points("R2", _write(tmp_path / "c.json", _curve([("put_in_pot", 1.0, 0.0)])) + "@5")
    with pytest.raises(ValueError, match=r"No .*missing"):
        load_points("X", str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="neither"):
        load_points("X", _write(tmp_path / "other.json", {"rows": []}))


def test_the_comparison_takes_the_last_point_at_no_more_compute(tmp_path):
    rows = [{"series": "saivla", "suite": "put_in_pot", "cpu_min": m, "success": {"mean": s, "n": 6}}
            for m, s in ((35.8, 0.12), (114.9, 0.23), (332.0, 0.8))]  # fmt: skip
    rows += [{"series": "ACT", "suite": "put_in_pot", "cpu_min": m, "success": {"mean": 0.0, "n": 6}}
             for m in (16.7, 85.6)]  # fmt: skip
    table = compare(rows, "saivla", "ACT")
    assert [(row["at"], row["cpu_min"], row["saivla"], row["saivla CPU-min"]) for row in table] == [
        ("equal CPU-minutes", 16.7, None, None),  # saivla has no checkpoint that cheap
        ("equal CPU-minutes", 85.6, 0.12, 35.8),
        ("last points", 85.6, 0.8, 332.0),
    ]

    folder = tmp_path / "act"
    folder.mkdir()
    _write(folder / "results.json", _eval_result({"put_in_pot/0": [0.0, 0.0]}))
    report = _write(tmp_path / "r1.json", _budget_report({"put_in_pot/0": 0.5}, 1500, {"1500": 2148.0}))
    main(["--point", f"saivla={report}", "--point", f"ACT={folder}@85.6", "--compare", "saivla", "ACT",
          "--name", "curves", "--output-dir", str(tmp_path / "out")])  # fmt: skip
    markdown = (tmp_path / "out" / "curves.md").read_text()
    assert "| put_in_pot | saivla | 35.8 | 50.0 | 2 |" in markdown
    assert "| put_in_pot | equal CPU-minutes | 85.6 | 0.0 | 50.0 | 35.8 |" in markdown
    assert (tmp_path / "out" / "curves.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="which no --point labels"):
        main(["--point", f"ACT={folder}@85.6", "--compare", "saivla", "ACT", "--output-dir", str(tmp_path / "o")])
