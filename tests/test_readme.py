"""The README's two set-up commands are exactly what CI runs."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _setup_commands() -> list[str]:
    readme = (REPO / "README.md").read_text()
    section = readme.split("## Set-up (two commands)", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", section)


def test_readme_has_exactly_two_setup_commands_and_ci_runs_them():
    commands = _setup_commands()
    assert len(commands) == 2
    main_job, tests = commands
    assert main_job.endswith(".venv/bin/saivla demo")  # the end-to-end demo (tests/test_demo.py runs --quick)
    assert "pytest" in tests and '".[test]"' in tests
    ci_lines = [line for line in (REPO / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    assert main_job in ci_lines and tests in ci_lines
    assert ci_lines.index(main_job) < ci_lines.index(tests)
