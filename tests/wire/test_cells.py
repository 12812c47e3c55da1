"""Grid cells scoping pose traffic: coverage property, and a real swarm using them."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cbfswarm.errors import InvalidParameterError
from cbfswarm.wire.cells import cell_of, cells_covering, default_cell_size_m
from tests.support.launching import DS, assert_all_stopped, launch

coordinates = st.floats(-20.0, 20.0, allow_nan=False)


def square_distance(point: np.ndarray, cell: tuple[int, int], size: float) -> float:
    low = np.array(cell) * size
    gap = np.maximum(np.maximum(low - point, point - (low + size)), 0.0)
    return float(np.hypot(*gap))


@settings(max_examples=200, deadline=None)
@given(
    positions=arrays(np.float64, st.tuples(st.integers(1, 40), st.just(2)), elements=coordinates),
    size=st.floats(0.2, 5.0),
)
def test_a_cells_frame_holds_exactly_the_robots_within_one_cell_size(
    positions: np.ndarray, size: float
) -> None:
    covering = cells_covering(positions, size)
    for cell, members in covering.items():
        for i in range(len(positions)):
            near = square_distance(positions[i], cell, size) <= size
            assert (i in members) == near or math.isclose(
                square_distance(positions[i], cell, size), size, rel_tol=1e-9
            )
    # The safety property: a robot's own cell frame holds every robot within L of it.
    for i, position in enumerate(positions):
        home = covering[cell_of(position, size)]
        assert i in home
        for j, other in enumerate(positions):
            if np.linalg.norm(other - position) < size * (1 - 1e-9):
                assert j in home


def test_cell_size_defaults_above_the_sensing_radius() -> None:
    assert default_cell_size_m(1.0) > 1.0
    with pytest.raises(InvalidParameterError):
        default_cell_size_m(0.0)


SUMMARY = re.compile(r"(\d+) pose messages received \(([\d.]+) per s")


@pytest.mark.realtime_swarm
def test_a_swarm_on_cells_is_safe_and_each_agent_hears_one_cell(tmp_path: Path) -> None:
    """Realtime swarm whose agents hear only their own cell: it finishes without
    collisions, and what an agent receives per tick is its cell's
    frame (about 1 message), not one message per robot."""
    out = tmp_path / "cells"
    done = launch(
        out, "--agents", "8", "--clock", "realtime", "--pose-source", "cells", "--no-plots"
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["collision_steps"] == 0 and metrics["reached_all"]
    assert metrics["min_pair_distance_m"] >= DS - 1e-9
    tick_hz = metrics["simulator"]["tick_rate_hz"]
    per_tick = []
    for log in (out / "logs").glob("agent-*.log"):
        match = SUMMARY.search(log.read_text())
        assert match, f"no summary in {log.name}"
        per_tick.append(float(match.group(2)) / tick_hz)
    assert len(per_tick) == 8
    # Its own cell (its own pose key only until the first frame), plus a second cell
    # now and then while crossing a border;
    # the unscoped design gets 8 per tick here.
    assert max(per_tick) < 1.5
