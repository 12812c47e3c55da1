"""Imports run one way (README, "Layout"):

    cli -> experiments -> sim -> agent, coordinator -> config, cbf, qp -> wire -> errors

and agent and coordinator never import each other. Checked on the source (every
``import`` / ``from ... import`` of a ``cbfswarm`` module, at any depth).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "cbfswarm"
RANK = {
    "errors": 0,
    "_validation": 0,
    "wire": 1,
    "config": 2,
    "cbf": 2,
    "qp": 2,
    "agent": 3,
    "coordinator": 3,
    "sim": 4,
    "experiments": 5,
    "cli": 6,
}
EXEMPT = {"__init__", "__main__"}  # the package's lazy re-exports and the entry point


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "cbfswarm" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


SOURCES = sorted(p for p in ROOT.rglob("*.py") if "__pycache__" not in p.parts)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_run_one_way(path: Path) -> None:
    relative = path.relative_to(ROOT)
    own = relative.parts[0].removesuffix(".py")
    if own in EXEMPT:
        return
    assert own in RANK, f"{relative}: unknown layer {own!r} (add it to RANK)"
    wrong = []
    for line, module in _imports(path):
        target = _layer(module)
        if target is None or target == own or target in EXEMPT:
            continue
        assert target in RANK, f"{relative}:{line}: unknown layer {target!r}"
        crosses = {own, target} == {"agent", "coordinator"}
        if RANK[target] > RANK[own] or crosses:
            wrong.append(f"{relative}:{line} imports {module}")
    assert not wrong, "imports against the layering:\n" + "\n".join(wrong)
