"""The package's layering, read from every module's AST (imports inside functions included):

- the policy (config, modeling, processor, calibration, tokenizer, Pons, Cerebellum, ROI, executor, loss) and
  everything it imports, transitively, import nothing from the tools above it (envs, recording, eval, hub, cli, demo,
  rl, rollout);
- no import cycles anywhere in the package, between modules or between its subpackages;
- episodes are stepped only by the shared loop (`lerobot_saivla.rollout`), besides the env's own module, the
  LeRobot robot wrapper `saivla_sim` and the env-speed benchmark, which times `env.step` itself;
- no tool calls a private method of the policy.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "lerobot_saivla"

POLICY_MODULES = tuple(
    f"{PACKAGE}.{name}"
    for name in ("configuration_saivla", "modeling_saivla", "processor_saivla", "calibration", "tokenizer", "pons",
                 "cerebellum", "roi", "executor", "loss")
)  # fmt: skip
TOOL_PREFIXES = tuple(
    f"{PACKAGE}.{name}" for name in ("envs", "recording", "eval", "hub", "cli", "demo", "rl", "rollout")
)
STEPPING_ALLOWED = {
    "lerobot_saivla/rollout.py",  # the loop
    "lerobot_saivla/envs/bimanual_env.py",  # the env itself
    "lerobot_saivla/recording/saivla_sim.py",  # LeRobot's robot interface: lerobot-record / -rollout drive it
    "benchmarks/env_speed.py",  # times env.step
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _package_modules() -> dict[str, Path]:
    return {_module_name(path): path for path in sorted((REPO / PACKAGE).rglob("*.py"))}


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules that ``name`` imports explicitly (module level and inside functions)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            candidates = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            candidates = [module, *(f"{module}.{alias.name}" for alias in node.names)]
        else:
            continue
        for candidate in candidates:
            if candidate in modules and candidate != name:
                found.add(candidate)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _package_modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _closure(graph: dict[str, set[str]], start: str) -> dict[str, list[str]]:
    """Every module reachable from ``start``, with one import chain leading to it."""
    chains, frontier = {start: [start]}, [start]
    while frontier:
        current = frontier.pop()
        for target in sorted(graph[current]):
            if target not in chains:
                chains[target] = [*chains[current], target]
                frontier.append(target)
    return chains


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on_stack, stack, components, counter = {}, {}, set(), [], [], [0]

    def visit(node: str) -> None:
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for target in graph[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def test_graph_reads_function_level_imports():
    graph = _graph()
    assert set(POLICY_MODULES) <= set(graph), "a policy module was renamed: update POLICY_MODULES"
    # `saivla demo` imports its stages inside functions; they must be seen.
    assert f"{PACKAGE}.eval.runner" in graph[f"{PACKAGE}.demo"]


def test_policy_imports_no_tool_at_any_depth():
    graph = _graph()
    offending = []
    for module in POLICY_MODULES:
        for target, chain in _closure(graph, module).items():
            if target.startswith(TOOL_PREFIXES):
                offending.append(" -> ".join(chain))
    assert not offending, "The policy depends on a tool above it:\n  " + "\n  ".join(offending)


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert not cycles, f"Import cycles in {PACKAGE}: {cycles}"


def test_no_cycles_between_subpackages():
    """Folders as units: e.g. recording may use eval, but then nothing in eval may use recording."""

    def unit(module: str) -> str:
        return ".".join(module.split(".")[:2])

    units: dict[str, set[str]] = {}
    for module, targets in _graph().items():
        units.setdefault(unit(module), set()).update(unit(t) for t in targets if unit(t) != unit(module))
    for targets in list(units.values()):
        for target in targets:
            units.setdefault(target, set())
    cycles = _cycles(units)
    assert not cycles, f"Subpackages of {PACKAGE} that import each other: {cycles}"


def _sources() -> list[Path]:
    roots = [REPO / PACKAGE, REPO / "benchmarks", REPO / "experiments"]
    return [path for root in roots if root.exists() for path in sorted(root.rglob("*.py"))]


def test_episodes_are_stepped_only_by_the_shared_loop():
    stepping = re.compile(r"\benvs?(\[[^\]]*\])?\.step\(|\benv\.unwrapped\.step\(")
    offending = []
    for path in _sources():
        relative = path.relative_to(REPO).as_posix()
        if relative in STEPPING_ALLOWED:
            continue
        offending += [f"{relative}:{n}: {line.strip()}" for n, line in enumerate(path.read_text().splitlines(), 1)
                      if stepping.search(line)]  # fmt: skip
    assert not offending, "Episodes stepped outside lerobot_saivla.rollout:\n  " + "\n  ".join(offending)


def test_no_tool_calls_a_private_policy_method():
    private = re.compile(r"\bpolicy\._(?!_)\w+|\._(chunk_logits|context_tokens|raw_state|cache)\b")
    offending = []
    for path in _sources():
        if path.name == "modeling_saivla.py":
            continue
        offending += [f"{path.relative_to(REPO)}:{n}: {line.strip()}" for n, line in
                      enumerate(path.read_text().splitlines(), 1) if private.search(line)]  # fmt: skip
    assert not offending, "Private policy members used outside the policy:\n  " + "\n  ".join(offending)


def test_no_sys_path_edits():
    """Benchmarks and experiments are packages run from the repository root (pytest's ``pythonpath``)."""
    edit = re.compile(r"sys\.path\.(insert|append)|PYTHONPATH")
    roots = [REPO / "tests", REPO / "benchmarks", REPO / "experiments", REPO / PACKAGE]
    offending = [f"{path.relative_to(REPO)}:{n}" for root in roots for path in sorted(root.rglob("*.py"))
                 if path.name != "test_architecture.py"
                 for n, line in enumerate(path.read_text().splitlines(), 1) if edit.search(line)]  # fmt: skip
    assert not offending, f"sys.path edits: {offending}"
