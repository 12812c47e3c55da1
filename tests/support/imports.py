"""Reading a package's imports without importing it (for the import-rule tests).

Each module is parsed with :mod:`ast`; its imports count at module level and inside
functions alike, and those under ``if TYPE_CHECKING:`` only when asked for
(``type_checking=True``: a type-only import loads nothing, but is still a dependency).
``from pkg import x`` counts as importing ``pkg.x`` when that is a module of the
package, else ``pkg``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Edge:
    """``source`` imports ``target`` at ``path:line``."""

    source: str
    target: str
    path: str
    line: int

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.source} imports {self.target}"


def module_name(path: Path, package_dir: Path) -> str:
    """Dotted name of the module in ``path`` (a file below ``package_dir``)."""
    parts = path.relative_to(package_dir.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules(package_dir: Path) -> dict[str, Path]:
    """Every module of the package: dotted name -> file."""
    return {module_name(p, package_dir): p for p in sorted(package_dir.rglob("*.py"))}


def in_layer(module: str, layer: str) -> bool:
    """Whether ``module`` is ``layer`` or one of its submodules."""
    return module == layer or module.startswith(layer + ".")


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(
    node: ast.AST, type_checking: bool = False
) -> Iterator[ast.Import | ast.ImportFrom]:
    """Import statements anywhere below ``node``, skipping ``if TYPE_CHECKING:`` bodies
    unless ``type_checking``."""
    for child in ast.iter_child_nodes(node):
        if not type_checking and isinstance(child, ast.If) and _is_type_checking(child.test):
            for other in child.orelse:
                yield from _import_nodes(ast.Module(body=[other], type_ignores=[]))
            continue
        if isinstance(child, ast.Import | ast.ImportFrom):
            yield child
        yield from _import_nodes(child, type_checking)


def _from_base(name: str, node: ast.ImportFrom, is_package: bool) -> str:
    """The module a ``from ... import`` in module ``name`` imports from (relative
    imports resolved against its package)."""
    if not node.level:
        return node.module or ""
    base_parts = name.split(".") if is_package else name.split(".")[:-1]
    base_parts = base_parts[: len(base_parts) - (node.level - 1)]
    return ".".join([*base_parts, *([node.module] if node.module else [])])


def imports_of(
    name: str, path: Path, known: set[str], package_dir: Path, type_checking: bool = False
) -> list[Edge]:
    """What module ``name`` (file ``path``) imports, one edge per imported module; a
    dotted name that is not one of ``known`` is cut back to its longest known prefix
    (or its top-level package, for other packages). ``type_checking``: count the
    imports under ``if TYPE_CHECKING:`` too."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    where = str(path.relative_to(package_dir.parent))
    edges: list[Edge] = []
    for node in _import_nodes(tree, type_checking):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            base = _from_base(name, node, is_package)
            targets = []
            for alias in node.names:
                candidate = f"{base}.{alias.name}"
                targets.append(candidate if candidate in known else base)
        for target in targets:
            # `import cbfswarm.a.b` may name a function-level attribute path: keep the
            # longest prefix that is a module.
            while target not in known and "." in target:
                target = target.rsplit(".", 1)[0]
            edges.append(Edge(name, target, where, node.lineno))
    return edges


def import_graph(
    package_dir: Path, exempt: tuple[str, ...] = (), type_checking: bool = False
) -> list[Edge]:
    """Every import of one of the package's modules by another (``exempt``: modules
    left out as importers and as imported; ``type_checking``: with the imports under
    ``if TYPE_CHECKING:``)."""
    root = package_dir.name
    found = modules(package_dir)
    known = set(found)
    edges: list[Edge] = []
    for name, path in found.items():
        if name in exempt:
            continue
        edges += [
            e
            for e in imports_of(name, path, known, package_dir, type_checking)
            if in_layer(e.target, root) and e.target not in exempt
        ]
    return edges


def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _module_of(node: ast.expr, aliases: dict[str, str]) -> str | None:
    """The dotted module name an expression such as ``plots`` or ``cbfswarm.sim.plots``
    stands for, given the names bound to modules (``aliases``); else None."""
    if isinstance(node, ast.Name):
        return aliases.get(node.id)
    if isinstance(node, ast.Attribute):
        parent = _module_of(node.value, aliases)
        return None if parent is None else f"{parent}.{node.attr}"
    return None


def private_uses(package_dir: Path, exempt: tuple[str, ...] = ()) -> list[Edge]:
    """Every private name (``_x``, not a module) one module of the package takes from
    another: ``from pkg.a import _x`` or ``a._x`` with ``a`` an imported module. An
    edge's ``target`` is ``module._x``; importers in the ``exempt`` layers are left out."""
    found = modules(package_dir)
    known = set(found)
    uses: list[Edge] = []
    for name, path in found.items():
        if any(in_layer(name, layer) for layer in exempt):
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        where = str(path.relative_to(package_dir.parent))
        aliases: dict[str, str] = {}
        for node in _import_nodes(tree, type_checking=True):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.asname is not None:
                        aliases[alias.asname] = alias.name
                    else:
                        aliases[alias.name.split(".")[0]] = alias.name.split(".")[0]
                continue
            base = _from_base(name, node, path.name == "__init__.py")
            for alias in node.names:
                if f"{base}.{alias.name}" in known:
                    aliases[alias.asname or alias.name] = f"{base}.{alias.name}"
                elif _is_private(alias.name) and base in known and base != name:
                    uses.append(Edge(name, f"{base}.{alias.name}", where, node.lineno))
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _is_private(node.attr):
                owner = _module_of(node.value, aliases)
                if owner in known and owner != name and f"{owner}.{node.attr}" not in known:
                    uses.append(Edge(name, f"{owner}.{node.attr}", where, node.lineno))
    return uses


def cycles(edges: list[Edge]) -> list[list[str]]:
    """Strongly connected components of more than one module (or a self-import)."""
    graph: dict[str, set[str]] = {}
    for edge in edges:
        graph.setdefault(edge.source, set()).add(edge.target)
        graph.setdefault(edge.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0

    def visit(start: str) -> None:  # iterative Tarjan (no recursion limit)
        nonlocal counter
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1 or node in graph[node]:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = counter
                counter += 1
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found
