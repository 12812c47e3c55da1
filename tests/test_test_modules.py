"""Test modules share helpers through tests/support and fixtures through conftest.py only.

A test module importing another test module couples the two: collecting one runs the
other's module code, its fixtures leak into the importer, and moving or renaming a
test breaks an unrelated one. Every module below tests/ is parsed (imports at module
level and in functions); what it imports of ``tests`` must be ``tests.support``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.imports import Edge, import_graph, in_layer, modules

TESTS_DIR = Path(__file__).resolve().parent
SHARED = "tests.support"


def violations(tests_dir: Path) -> list[Edge]:
    """Imports of a ``tests`` module other than ``tests.support`` (and the bare
    ``tests`` package, which holds nothing)."""
    return [
        edge
        for edge in import_graph(tests_dir)
        if not in_layer(edge.target, SHARED) and edge.target != tests_dir.name
    ]


def test_the_scan_sees_the_test_modules() -> None:
    found = modules(TESTS_DIR)
    assert "tests.conftest" in found and "tests.support.waiting" in found
    assert sum(name.rsplit(".", 1)[-1].startswith("test_") for name in found) > 30
    assert any(in_layer(e.target, SHARED) for e in import_graph(TESTS_DIR))


def test_no_test_module_imports_another() -> None:
    found = violations(TESTS_DIR)
    assert not found, "import helpers from tests.support, not from test modules:\n" + "\n".join(
        str(edge) for edge in found
    )


@pytest.mark.parametrize(
    "source",
    [
        "from tests.agent.runtime.test_runtime import SWARM\n",
        "def f():\n    import tests.wire.test_faults\n",
        "from tests import conftest\n",
        "from ..wire import test_faults\n",
    ],
)
def test_an_import_of_a_test_module_is_reported(tmp_path: Path, source: str) -> None:
    tests = tmp_path / "tests"
    for relative, text in {
        "__init__.py": "",
        "conftest.py": "",
        "support/__init__.py": "",
        "support/waiting.py": "",
        "agent/__init__.py": "",
        "agent/test_runtime.py": "from tests.support.waiting import x\n",
        "wire/__init__.py": "",
        "wire/test_faults.py": "",
        "sim/__init__.py": "",
        "sim/test_new.py": source,
    }.items():
        path = tests / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    (found,) = violations(tests)
    assert found.source == "tests.sim.test_new" and found.path == "tests/sim/test_new.py"
