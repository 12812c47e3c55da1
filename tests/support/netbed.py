"""The namespace bed in tests: a fixture that builds beds, skips with the reason where
the machine cannot, and removes every namespace and process whatever happens.

Use::

    def test_something(make_bed):
        bed = make_bed(["r0", "r1"], extra=["intruder"])
        ...

Each bed is destroyed after the test (its processes stopped by PID, its namespaces
deleted); a bed left by a crashed earlier run is removed when the next one is built
(:func:`cbfswarm.experiments.netbed.remove_leftovers`). The teardown fails the test if a
namespace of its beds survived.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence

import pytest

from cbfswarm.experiments.netbed import Bed, Rehearsal, bed_unavailable

__all__ = ["ROBOTS", "Rehearsal", "make_bed", "netbed"]

ROBOTS = tuple(f"r{i}" for i in range(8))
"""The issue's size: 8 robots (agents are ~60 MB and some CPU each)."""

netbed = pytest.mark.netbed
"""Marks the tests that build namespace beds (``pytest -m "not netbed"`` skips them)."""


@pytest.fixture
def make_bed() -> Iterator[Callable[..., Bed]]:
    """``make_bed(robots, extra=())``: a created :class:`Bed`, destroyed after the test."""
    reason = bed_unavailable()
    if reason is not None:
        pytest.skip(f"namespace test bed unavailable: {reason}")
    beds: list[Bed] = []

    def make(robots: Sequence[str] = ROBOTS, extra: Sequence[str] = ()) -> Bed:
        bed = Bed(robots, extra)
        beds.append(bed)
        bed.create()
        return bed

    try:
        yield make
    finally:
        for bed in beds:
            bed.destroy()
        left = [
            name
            for name in (os.listdir("/run/netns") if os.path.isdir("/run/netns") else [])
            if any(name.startswith(bed.tag + "-") for bed in beds)
        ]
        assert not left, f"namespaces outlived the test: {left}"
