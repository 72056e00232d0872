"""The import graph of ``src/bcsac``: no circles, nothing imports the CLI, and nothing in the
simulator or the stages below it imports the training or difficulty stages (imports flow one
way, from the CLI down to the contract: the README's layout). Every import counts, also those
inside functions and under ``TYPE_CHECKING``."""

from __future__ import annotations

import ast
from pathlib import Path

import bcsac

SRC = Path(bcsac.__file__).parent
LOWER = ("sim", "datasets", "ingest", "inverse_dynamics", "synth")
"""Packages on the simulator's floor or below it."""
LOWER_MODULES = ("config", "device", "dynamics", "errors", "geometry", "runner", "schema")
"""Top-level modules below every stage."""
UPPER = ("bcsac.training", "bcsac.difficulty", "bcsac.cli")


def _modules() -> dict[str, Path]:
    out = {}
    for path in SRC.rglob("*.py"):
        parts = ["bcsac", *path.relative_to(SRC).with_suffix("").parts]
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _target(name: str, path: Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    base = package[: len(package) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(name: str, path: Path) -> set[str]:
    """The bcsac modules ``name`` imports (a ``from package import module`` counts the module,
    not the package; a module's own parent packages are left out: Python loads them first)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _target(name, path, node)
            subs = {f"{base}.{a.name}" for a in node.names} & MODULES.keys()
            found |= subs if len(subs) == len(node.names) else subs | {base}
    return {m for m in found if m in MODULES and m != name and not name.startswith(m + ".")}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _cycle_from(start: str) -> list[str] | None:
    """A path start -> ... -> start through GRAPH, or None."""
    stack, seen = [(start, [start])], set()
    while stack:
        node, path = stack.pop()
        for nxt in GRAPH[node]:
            if nxt == start:
                return [*path, start]
            if nxt not in seen:
                seen.add(nxt)
                stack.append((nxt, [*path, nxt]))
    return None


def test_the_graph_sees_known_imports() -> None:
    assert "bcsac.training.networks" in GRAPH["bcsac.training.learner"]
    assert "bcsac.cli.app" in GRAPH["bcsac.cli"]
    assert "bcsac.errors" in GRAPH["bcsac.config"]


def test_no_import_circles() -> None:
    cycles = [c for c in map(_cycle_from, sorted(GRAPH)) if c is not None]
    assert not cycles, cycles


def test_nothing_outside_the_cli_imports_it() -> None:
    bad = {m: d for m, d in GRAPH.items() if not m.startswith("bcsac.cli") and _upward(d, "cli")}
    assert not bad, bad


def test_the_simulator_and_below_never_import_training_or_difficulty() -> None:
    lower = [m for m in GRAPH if m.count(".") and m.split(".")[1] in LOWER + LOWER_MODULES]
    assert "bcsac.sim.env" in lower and "bcsac.dynamics" in lower
    bad = {m: sorted(d for d in GRAPH[m] if d.startswith(UPPER)) for m in lower}
    assert not {m: d for m, d in bad.items() if d}, bad


def _upward(deps: set[str], package: str) -> list[str]:
    return sorted(d for d in deps if d == f"bcsac.{package}" or d.startswith(f"bcsac.{package}."))
