"""Which tests share a worker when the suite runs in parallel (pytest-xdist,
``--dist loadgroup``, as ``scripts/test`` runs it).

A test goes wherever a worker is free unless something ties it to others:

- a fixture of this suite broader than a test (module, class, package or session
  scope): each worker builds its own, so the tests using one go to one worker and it
  is built once, as in a serial run (the recorded launch, the agents of the bad-input
  rig, a module's Zenoh sessions);
- the ``netbed`` marker: eight-robot swarms in network-namespace beds, one at a time;
- the ``realtime_swarm`` marker: the other big swarms on the wall clock (16 agents, a
  browser, lossy links, timing bounds), one at a time, so at most one of them runs
  beside one bed and never two of them side by side on two cores.

Tests tied by more than one of these join one group (xdist gives a test one group).
"""

from __future__ import annotations

from collections.abc import Sequence

import pytest

SHARED_SCOPES = ("class", "module", "package", "session")
MARKED = ("netbed", "realtime_swarm")
"""Markers whose tests form one group each (named after the marker)."""


def groups_of(item: pytest.Item) -> list[str]:
    """The groups ``item`` belongs to (see the module's docstring)."""
    found = [name for name in MARKED if item.get_closest_marker(name) is not None]
    info = getattr(item, "_fixtureinfo", None)
    for name, definitions in (info.name2fixturedefs if info is not None else {}).items():
        definition = definitions[-1]
        if definition.scope not in SHARED_SCOPES:
            continue
        if not getattr(definition.func, "__module__", "").startswith("tests."):
            continue  # pytest's and plugins' own (tmp_path_factory, event loops)
        if definition.scope in ("class", "module"):
            parent = item.getparent(pytest.Class if definition.scope == "class" else pytest.Module)
            where = parent.nodeid if parent is not None else item.nodeid
        else:
            where = definition.baseid
        found.append(f"{name}:{where}")  # no "@": xdist splits the group name off at it
    return found


def merge(groups: Sequence[Sequence[str]]) -> dict[str, str]:
    """Every group name to one name per connected set: the groups listed together
    for one test become one."""
    parent: dict[str, str] = {}

    def root(name: str) -> str:
        while parent.setdefault(name, name) != name:
            name = parent[name]
        return name

    for names in groups:
        for other in names[1:]:
            a, b = root(names[0]), root(other)
            if a != b:
                parent[max(a, b)] = min(a, b)
    return {name: root(name) for names in groups for name in names}


def assign_groups(items: Sequence[pytest.Item]) -> None:
    """Mark every tied test with its merged ``xdist_group``."""
    groups = [groups_of(item) for item in items]
    merged = merge(groups)
    for item, names in zip(items, groups, strict=True):
        if names:
            item.add_marker(pytest.mark.xdist_group(merged[names[0]]))


def group_of(item: pytest.Item) -> str | None:
    """The ``xdist_group`` ``item`` was given, if any."""
    marker = item.get_closest_marker("xdist_group")
    return None if marker is None else str(marker.args[0])
