"""Shared by the benchmark scripts: the command line that produced a result, and atomic JSON + Markdown output."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path


def command_line() -> str:
    """How this script was invoked, to be printed with its results."""
    return "python " + shlex.join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]])


def write_report(output_dir: Path, stem: str, report: dict, markdown: str) -> None:
    """Write ``<stem>.json`` and ``<stem>.md`` atomically (temp file + rename) and print the Markdown."""
    output_dir.mkdir(parents=True, exist_ok=True)
    for path, text in (
        (output_dir / f"{stem}.json", json.dumps(report, indent=2)),
        (output_dir / f"{stem}.md", markdown),
    ):
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    print(markdown)
