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


MACHINE_PATH = re.compile(r"(?<![\w.$])/(work|root|tmp|home|Users|mnt|opt)/")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _pages() -> dict[Path, str]:
    pages = {REPO / "README.md": (REPO / "README.md").read_text()}
    pages.update({path: path.read_text() for path in sorted((REPO / "docs").glob("*.md"))})
    return pages


def test_readme_is_short_and_the_rest_lives_in_docs():
    readme = (REPO / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    assert (REPO / "docs" / "index.md").is_file() and "docs/" in readme


def test_readme_and_docs_hold_no_machine_paths():
    offending = []
    for path, text in _pages().items():
        if path.name == "README.md":  # the set-up commands name the interpreter CI uses, by design
            setup = text.split("## Set-up (two commands)", 1)[1].split("\n## ", 1)[0]
            text = text.replace(setup, "")
        offending += [f"{path.relative_to(REPO)}: {line.strip()}" for line in text.splitlines()
                      if MACHINE_PATH.search(line)]  # fmt: skip
    assert not offending, "Use $RUNS/<name> or data/<name> instead of machine paths:\n  " + "\n  ".join(offending)


def test_relative_links_in_readme_and_docs_resolve():
    broken = []
    for path, text in _pages().items():
        for target in LINK.findall(text):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (path.parent / target).exists():
                broken.append(f"{path.relative_to(REPO)} -> {target}")
    assert not broken, "Broken links:\n  " + "\n  ".join(broken)
