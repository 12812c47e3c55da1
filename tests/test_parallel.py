"""The parallel run's groups (tests/support/parallel.py): tests sharing a fixture
broader than a test, the namespace-bed tests and the big realtime swarms each keep to
one worker."""

from __future__ import annotations

import pytest

from tests.support.parallel import MARKED, group_of, groups_of, merge


def test_groups_listed_together_for_one_test_become_one() -> None:
    merged = merge([["a"], ["b", "c"], ["d", "c"], ["e"], []])
    assert merged["b"] == merged["c"] == merged["d"]
    assert len({merged["a"], merged["b"], merged["e"]}) == 3
    assert merge([]) == {}


def test_every_tied_test_of_this_run_has_its_group(request: pytest.FixtureRequest) -> None:
    """Over the tests of this run (all of them under scripts/test): a test is grouped
    exactly when something ties it, and what ties tests gives them one group."""
    if not request.config.pluginmanager.has_plugin("xdist"):
        pytest.skip("pytest-xdist is not installed: no groups")
    items = request.session.items
    for item in items:
        assert (group_of(item) is not None) == bool(groups_of(item)), item.nodeid
    for marker in MARKED:
        marked = {group_of(item) for item in items if item.get_closest_marker(marker)}
        assert len(marked) <= 1, (marker, marked)
    recorded = {group_of(i) for i in items if "recorded_lockstep" in i.fixturenames}
    assert len(recorded) <= 1, recorded
    assert group_of(request.node) is None  # this test: no shared fixture, no marker
