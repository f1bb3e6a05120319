"""Dependencies as used: every third-party module the package imports (module level or inside functions) comes from
a distribution `pyproject.toml` declares, so a fresh `pip install` has it without relying on another package's
dependencies."""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
NOT_LISTED = {"rerun": "rerun-sdk"}  # import names `packages_distributions` does not map (namespace-less wheels)


def _normalized(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def test_every_imported_third_party_module_is_declared():
    requirements = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    declared = {_normalized(re.split(r"[\[<>=!~; ]", requirement, maxsplit=1)[0]) for requirement in requirements}
    distributions = importlib.metadata.packages_distributions()
    undeclared = {}
    for path in sorted((REPO / "lerobot_saivla").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                names = [node.module]
            else:
                continue
            for top in {name.split(".")[0] for name in names} - set(sys.stdlib_module_names) - {"lerobot_saivla"}:
                providers = {_normalized(d) for d in distributions.get(top, [])} | {NOT_LISTED.get(top, top)}
                if not providers & declared:
                    undeclared.setdefault(top, []).append(str(path.relative_to(REPO)))
    assert not undeclared, f"imported but not declared in pyproject.toml's dependencies: {undeclared}"
