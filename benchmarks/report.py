"""Shared by the benchmarks and the experiments: where things are (the repository, the venv's console scripts, the
results folders), the command line that produced a result, and atomic JSON + Markdown output."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

from lerobot_saivla.utils.io import atomic_write

REPO = Path(__file__).resolve().parents[1]
"""The repository root: benchmarks and experiments run from here as ``python -m benchmarks.<name>`` /
``python -m experiments.<name>``."""
BIN = Path(sys.executable).parent
"""The running interpreter's folder: its environment's console scripts (``saivla``, ``lerobot-train``)."""
CPU_PRESET = REPO / "configs" / "policy" / "saivla_cpu.json"
"""The CPU training preset of saivla (`lerobot-train --config_path`)."""
FAST_CPU_PRESET = REPO / "configs" / "policy" / "saivla_cpu_fast.json"
"""The CPU preset chosen at <= 25 CPU-ms per training sample (benchmarks/results/train_step_fast.md)."""
BENCHMARK_RESULTS = REPO / "benchmarks" / "results"
EXPERIMENT_RESULTS = REPO / "experiments" / "results"


def command_line() -> str:
    """How this script was invoked, to be printed with its results: ``python -m <module> <args>`` for a module run
    with ``-m`` (arguments naming paths inside the repository made relative to it), else ``python <script> <args>``."""
    main = sys.modules.get("__main__")
    module = getattr(getattr(main, "__spec__", None), "name", None)
    arguments = [_relative(argument) for argument in sys.argv[1:]]
    if module:
        return "python " + shlex.join(["-m", module.removesuffix(".__main__"), *arguments])
    return "python " + shlex.join([Path(sys.argv[0]).as_posix(), *arguments])


def _relative(argument: str) -> str:
    """``argument`` relative to the repository when it is a path inside it, else unchanged."""
    path = Path(argument)
    if path.is_absolute() and path.is_relative_to(REPO):
        return path.relative_to(REPO).as_posix() or "."
    return argument


def write_report(output_dir: Path, stem: str, report: dict, markdown: str) -> None:
    """Write ``<stem>.json`` and ``<stem>.md`` atomically (temp file + rename) and print the Markdown."""
    output_dir.mkdir(parents=True, exist_ok=True)
    for path, text in (
        (output_dir / f"{stem}.json", json.dumps(report, indent=2)),
        (output_dir / f"{stem}.md", markdown),
    ):
        atomic_write(path, lambda file, text=text: file.write(text))
    print(markdown)
