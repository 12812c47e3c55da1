"""The package's layering holds: who may import whom, and no import cycles.

Every module of ``cbfswarm`` is parsed (not imported); its imports are read at module
level and inside functions alike. The layer rules leave out imports under ``if
TYPE_CHECKING:`` (they load nothing); the cycle check counts them (two modules that
need each other's types are still a circle: ``report`` and ``report_plots`` were one,
hidden from this check while it skipped them). ``from cbfswarm import x`` counts as
importing ``cbfswarm.x`` when that is a module. The package root
(``cbfswarm/__init__.py``, lazy re-exports) is exempt, as importer and as imported.

The layers, bottom up:

* neutral: ``errors``, ``_validation``, ``cbf``, ``config``, ``qp`` (the math and the
  configuration every process shares);
* ``wire``: the protocol, on ``errors`` and ``_validation`` only;
* ``agent`` and ``coordinator``, side by side and blind to each other;
* ``sim`` (may use agent and coordinator pieces to simulate a swarm in one process);
* ``experiments``; then ``cli``, which may import anything.

Two rules of the package's shape are checked here too: no module takes another module's
private names (``_x``), and no module is over :data:`MAX_MODULE_LINES` lines unless its
docstring says why (a sentence starting :data:`LENGTH_REASON`).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import cbfswarm
from tests.support.imports import Edge, cycles, in_layer, modules, private_uses
from tests.support.imports import import_graph as _import_graph

PACKAGE_DIR = Path(cbfswarm.__file__).resolve().parent
ROOT = "cbfswarm"

NEUTRAL = (
    "cbfswarm.errors",
    "cbfswarm._validation",
    "cbfswarm.cbf",
    "cbfswarm.config",
    "cbfswarm.qp",
)

ONLY = {
    "cbfswarm.errors": (),
    "cbfswarm._validation": ("cbfswarm.errors",),
    "cbfswarm.wire": ("cbfswarm.wire", "cbfswarm.errors", "cbfswarm._validation"),
    "cbfswarm.cbf": NEUTRAL,
    "cbfswarm.config": NEUTRAL,
    "cbfswarm.qp": NEUTRAL,
}
"""Layer -> the only layers its modules may import."""

NEVER = {
    "cbfswarm.agent": (
        "cbfswarm.sim",
        "cbfswarm.coordinator",
        "cbfswarm.experiments",
        "cbfswarm.cli",
    ),
    "cbfswarm.coordinator": (
        "cbfswarm.agent",
        "cbfswarm.sim",
        "cbfswarm.experiments",
        "cbfswarm.cli",
    ),
    "cbfswarm.sim": ("cbfswarm.experiments", "cbfswarm.cli"),
    "cbfswarm.experiments": ("cbfswarm.cli",),
}
"""Layer -> layers its modules must not import."""

SHAPE_PENDING: tuple[str, ...] = ()
"""Layers the shape rules (private names, module length) leave out (none since the agent's
restructuring, issue 21)."""

FILTER_MATH = "cbfswarm.agent"
"""The filter math: every module of ``cbfswarm.agent`` outside :data:`AGENT_PROCESS`."""
AGENT_PROCESS = "cbfswarm.agent.runtime"
"""The agent process side (Zenoh, messages, drivers)."""
TRANSPORT = ("zenoh",)
"""Third-party transports the filter math must not load."""

MAX_MODULE_LINES = 600
LENGTH_REASON = "Over 600 lines on purpose:"


def import_graph(package_dir: Path = PACKAGE_DIR, type_checking: bool = False) -> list[Edge]:
    """The package's imports; the root (lazy re-exports) is exempt (``type_checking``:
    with those under ``if TYPE_CHECKING:``)."""
    return _import_graph(package_dir, exempt=(ROOT,), type_checking=type_checking)


def layer_violations(edges: list[Edge]) -> list[str]:
    problems = []
    for edge in edges:
        for layer, allowed in ONLY.items():
            if in_layer(edge.source, layer) and not any(in_layer(edge.target, a) for a in allowed):
                problems.append(f"{edge} (a {layer} module may import only {allowed})")
        for layer, forbidden in NEVER.items():
            if in_layer(edge.source, layer):
                for banned in forbidden:
                    if in_layer(edge.target, banned):
                        problems.append(f"{edge} ({layer} must not import {banned})")
    return problems


def filter_math_violations(package_dir: Path, edges: list[Edge]) -> list[str]:
    """Filter-math modules that import the process side, the wire or a transport."""
    problems = [
        f"{edge} (the filter math must not import {layer})"
        for edge in edges
        for layer in (AGENT_PROCESS, "cbfswarm.wire")
        if in_layer(edge.source, FILTER_MATH)
        and not in_layer(edge.source, AGENT_PROCESS)
        and in_layer(edge.target, layer)
    ]
    for name, path in modules(package_dir).items():
        if not in_layer(name, FILTER_MATH) or in_layer(name, AGENT_PROCESS):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [alias.name for alias in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom) and node.level == 0
                else []
            )
            problems += [
                f"{name} imports {imported} (the filter math imports no transport)"
                for imported in names
                if any(in_layer(imported, transport) for transport in TRANSPORT)
            ]
    return problems


# --------------------------------------------------------------------------------------


def test_the_package_has_the_expected_layers() -> None:
    """The rules name real modules (a renamed layer must not silently pass)."""
    found = set(modules(PACKAGE_DIR))
    for layer in [*ONLY, *NEVER, *(a for allowed in ONLY.values() for a in allowed)]:
        assert any(in_layer(m, layer) for m in found), f"no module in layer {layer}"
    assert len(import_graph()) > 100  # the scan sees the imports


def test_every_directory_of_the_package_is_a_regular_package() -> None:
    """pyproject.toml finds packages by their ``__init__.py``: a folder without one (a
    namespace package) works from a checkout but is left out of a wheel."""
    missing = sorted(
        str(directory.relative_to(PACKAGE_DIR.parent))
        for directory in {path.parent for path in PACKAGE_DIR.rglob("*.py")}
        if not (directory / "__init__.py").exists()
    )
    assert not missing, f"no __init__.py (not installed from a wheel): {missing}"


def test_every_module_imports_only_what_its_layer_may() -> None:
    problems = layer_violations(import_graph())
    assert not problems, "layering broken:\n" + "\n".join(problems)


def test_the_filter_math_imports_no_transport_and_no_process_code() -> None:
    """``cbfswarm.agent`` (rows, 2-D QP, shares, certificate, staleness, deadlock rule,
    mapper, the control step) imports neither Zenoh, the wire nor the process side
    (``cbfswarm.agent.runtime``)."""
    assert any(in_layer(m, AGENT_PROCESS) for m in modules(PACKAGE_DIR))
    problems = filter_math_violations(PACKAGE_DIR, import_graph())
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize(
    "text",
    [
        "import zenoh\n",
        "def f():\n    from zenoh import Session\n",
        "from cbfswarm.wire import Pose\n",
        "from cbfswarm.agent.runtime import agent\n",
    ],
)
def test_a_transport_in_the_filter_math_is_reported(tmp_path: Path, text: str) -> None:
    package = _fake_package(
        tmp_path,
        {"agent/a.py": text, "agent/runtime/agent.py": "import zenoh\n", "wire/keys.py": ""},
    )
    problems = filter_math_violations(package, import_graph(package))
    assert len(problems) == 1 and "cbfswarm.agent.a" in problems[0], problems


def test_there_are_no_import_cycles() -> None:
    edges = import_graph(type_checking=True)
    found = cycles(edges)
    details = []
    for component in found:
        members = set(component)
        details.append(" <-> ".join(component))
        details += [f"    {e}" for e in edges if e.source in members and e.target in members]
    assert not found, "import cycles:\n" + "\n".join(details)


def test_no_module_takes_another_modules_private_names() -> None:
    """A name another module needs is public: ``sim.plots._new_figure`` used by
    ``experiments.report_plots`` was one."""
    found = private_uses(PACKAGE_DIR, exempt=SHAPE_PENDING)
    assert not found, "private names used across modules:\n" + "\n".join(map(str, found))


def long_modules(package_dir: Path = PACKAGE_DIR) -> list[str]:
    """Modules over MAX_MODULE_LINES lines whose docstring does not say why."""
    long = []
    for name, path in modules(package_dir).items():
        if any(in_layer(name, layer) for layer in SHAPE_PENDING):
            continue
        text = path.read_text(encoding="utf-8")
        count = len(text.splitlines())
        if count > MAX_MODULE_LINES and LENGTH_REASON not in (
            ast.get_docstring(ast.parse(text)) or ""
        ):
            long.append(f"{path.relative_to(package_dir.parent)}: {count} lines")
    return long


def test_no_module_is_over_600_lines_without_a_stated_reason() -> None:
    long = long_modules()
    assert not long, (
        "split these by concern, or say why not in the module docstring "
        f"({LENGTH_REASON!r} ...):\n" + "\n".join(long)
    )


def test_an_agent_process_loads_no_simulator_coordinator_experiment_or_cli() -> None:
    code = (
        "import json, sys\n"
        "import cbfswarm.agent.runtime\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('cbfswarm'))))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=PACKAGE_DIR.parent,
    )
    assert done.returncode == 0, done.stderr
    loaded = json.loads(done.stdout)
    assert "cbfswarm.agent.runtime" in loaded
    banned = NEVER["cbfswarm.agent"]
    unwanted = [m for m in loaded if any(in_layer(m, layer) for layer in banned)]
    assert not unwanted, f"importing cbfswarm.agent.runtime loads {unwanted}"


# The checker itself, on a made-up package: each rule can fail.


def _fake_package(tmp_path: Path, files: dict[str, str]) -> Path:
    package = tmp_path / "cbfswarm"
    for relative, text in {"__init__.py": "", **files}.items():
        path = package / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for directory in [p for p in package.rglob("*") if p.is_dir()]:
        (directory / "__init__.py").touch()
    return package


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        ({"agent/a.py": "def f():\n    from cbfswarm.sim import runner\n"}, "must not import"),
        ({"agent/a.py": "import cbfswarm.cli.main\n"}, "must not import cbfswarm.cli"),
        ({"coordinator/c.py": "from cbfswarm.agent import a\n"}, "must not import"),
        ({"wire/w.py": "from cbfswarm import config\n"}, "may import only"),
        ({"config.py": "from cbfswarm.wire import keys\n"}, "may import only"),
        ({"sim/s.py": "from ..experiments import e\n"}, "must not import cbfswarm.experiments"),
        ({"experiments/e.py": "from cbfswarm.cli import x\n"}, "must not import cbfswarm.cli"),
    ],
)
def test_a_forbidden_import_is_reported(
    tmp_path: Path, files: dict[str, str], expected: str
) -> None:
    filler = {
        "sim/runner.py": "",
        "cli/main.py": "",
        "cli/x.py": "",
        "agent/a.py": "",
        "wire/keys.py": "",
        "config.py": "",
        "experiments/e.py": "",
    }
    package = _fake_package(tmp_path, {**filler, **files})
    problems = layer_violations(import_graph(package))
    assert len(problems) == 1 and expected in problems[0], problems


def test_type_checking_imports_break_no_layer_and_cycles_are_found(tmp_path: Path) -> None:
    package = _fake_package(
        tmp_path,
        {
            "agent/a.py": "from typing import TYPE_CHECKING\n"
            "if TYPE_CHECKING:\n    from cbfswarm.sim import s\nelse:\n    pass\n",
            "sim/s.py": "",
            "x.py": "def f():\n    import cbfswarm.y\n",
            "y.py": "from cbfswarm import x\n",
        },
    )
    edges = import_graph(package)
    assert not layer_violations(edges)
    assert cycles(edges) == [["cbfswarm.x", "cbfswarm.y"]]


def test_a_cycle_through_a_type_only_import_is_found(tmp_path: Path) -> None:
    """The shape ``report`` <-> ``report_plots`` had: one side imports the other inside
    a function, the other only for its types."""
    package = _fake_package(
        tmp_path,
        {
            "experiments/report.py": "def write():\n"
            "    from cbfswarm.experiments.report_plots import plot\n",
            "experiments/report_plots.py": "from typing import TYPE_CHECKING\n"
            "if TYPE_CHECKING:\n    from cbfswarm.experiments.report import Run\n",
        },
    )
    assert cycles(import_graph(package)) == []  # what the check saw before
    assert cycles(import_graph(package, type_checking=True)) == [
        ["cbfswarm.experiments.report", "cbfswarm.experiments.report_plots"]
    ]


def test_private_names_taken_across_modules_are_found(tmp_path: Path) -> None:
    package = _fake_package(
        tmp_path,
        {
            "sim/plots.py": "def _new_figure():\n    pass\n",
            "experiments/a.py": "from cbfswarm.sim.plots import _new_figure\n",
            "experiments/b.py": "from cbfswarm.sim import plots\nplots._new_figure()\n",
            "experiments/c.py": "import cbfswarm.sim.plots\ncbfswarm.sim.plots._new_figure()\n",
            "experiments/d.py": "def f():\n    from ..sim.plots import _new_figure\n",
            "_helpers.py": "",
            "experiments/ok.py": "from cbfswarm import _helpers\nfrom cbfswarm.sim import plots\n"
            "plots.new_figure = None\n",
            "agent/x.py": "from cbfswarm.sim.plots import _new_figure\n",
        },
    )
    found = private_uses(package, exempt=("cbfswarm.agent",))
    assert sorted(e.source for e in found) == [f"cbfswarm.experiments.{m}" for m in "abcd"]
    assert {e.target for e in found} == {"cbfswarm.sim.plots._new_figure"}


def test_long_modules_need_a_stated_reason(tmp_path: Path) -> None:
    body = "x = 1\n" * MAX_MODULE_LINES
    package = _fake_package(
        tmp_path,
        {
            "sim/short.py": '"""Short."""\n' + "x = 1\n" * (MAX_MODULE_LINES - 1),
            "sim/long.py": '"""Long."""\n' + body,
            "wire/catalogue.py": f'"""A catalogue.\n\n{LENGTH_REASON} one entry each."""\n' + body,
        },
    )
    assert long_modules(package) == [f"cbfswarm/sim/long.py: {MAX_MODULE_LINES + 1} lines"]
