"""Reading a swarm from outside: status classes and binding pairs (the view's colours
and lines, the report's status plots)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.cbf import FilterParams
from cbfswarm.coordinator.central_cbf import CentralFilter
from cbfswarm.experiments.observe import (
    STATUS_CLASSES,
    STATUS_COLOURS,
    MessageReader,
    binding_pairs,
    status_class,
)
from cbfswarm.wire import AgentStatus, Pose

ROTATED_45 = {"desired_vx_mps": 0.1414, "desired_vy_mps": -0.1414, "safe_vx_mps": 0.1414,
              "safe_vy_mps": -0.1414}  # fmt: skip
OFF_10 = {"desired_vy_mps": 0.2 * math.tan(math.radians(10)),
          "safe_vy_mps": 0.2 * math.tan(math.radians(10))}  # fmt: skip
AT_GOAL = {"x_m": 1.0, "desired_vx_mps": 0.0, "desired_vy_mps": 0.01, "safe_vx_mps": 0.0,
           "safe_vy_mps": 0.01}  # fmt: skip
PARAMS = FilterParams(safety_distance_m=0.17, gamma_per_s=1.0, max_speed_mps=0.2)


def _status(**changes: object) -> AgentStatus:
    fields: dict[str, object] = {
        "robot": "r0",
        "stamp_s": 1.0,
        "tick": 3,
        "filter_status": "optimal",
        "x_m": 0.0,
        "y_m": 0.0,
        "goal_x_m": 1.0,
        "goal_y_m": 0.0,
        "desired_vx_mps": 0.2,
        "safe_vx_mps": 0.2,
    }
    fields.update(changes)
    return AgentStatus(**fields)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({}, "ok"),
        ({"safe_vx_mps": 0.1}, "modified"),
        ({"filter_status": "infeasible", "safe_vx_mps": 0.0}, "braking"),
        ({"filter_status": "no_answer"}, "braking"),
        ({"filter_status": "stale_pose"}, "stale"),
        ({"stale_neighbors": 1, "safe_vx_mps": 0.1}, "stale"),
        ({"uncooperative_neighbors": 2}, "stale"),
        ({"filter_status": "idle"}, "idle"),
        # The deadlock rule turned the desired velocity 45 degrees off the goal.
        (ROTATED_45, "deadlock"),
        # 10 degrees off is not the rule; at the goal nothing is.
        (OFF_10, "ok"),
        (AT_GOAL, "ok"),
    ],
)
def test_status_classes(changes: dict[str, object], expected: str) -> None:
    assert status_class(_status(**changes)) == expected


def test_no_status_is_idle_and_every_class_has_a_colour() -> None:
    assert status_class(None) == "idle"
    assert set(STATUS_COLOURS) == set(STATUS_CLASSES)


def test_binding_pairs_of_the_local_filter_are_the_robots_it_steers_around() -> None:
    # r0 and r1 head straight at each other; r2, just behind r0, drives away from it
    # (its row with r0 is slack); r3 is far away and unbothered.
    positions = np.array([[0.0, 0.0], [0.3, 0.001], [-0.35, 0.0], [3.0, 3.0]])
    desired = np.array([[0.2, 0.0], [-0.2, 0.0], [-0.2, 0.0], [0.2, 0.0]])
    result = LocalFilter(FilterParams(0.17, 1.0, 0.2)).filter_batch(positions, desired)
    assert list(result.active_rows) == [1, 1, 0, 0]
    assert binding_pairs(positions, result.velocities, result.active_rows, PARAMS) == [(0, 1)]
    # Nothing binds when the filter reports no active row.
    assert binding_pairs(positions, result.velocities, [0, 0, 0, 0], PARAMS) == []


def test_binding_pairs_pick_the_tightest_rows_of_the_central_filter() -> None:
    # A row of three closing in: the middle one is squeezed by both; r3, behind r0,
    # drives away from it; r4 is far away.
    positions = np.array([[0.0, 0.0], [0.25, 0.0], [0.5, 0.0], [-0.3, 0.0], [2.5, 2.5]])
    desired = np.array([[0.2, 0.0], [0.0, 0.05], [-0.2, 0.0], [-0.2, 0.0], [0.0, 0.1]])
    result = CentralFilter(FilterParams(0.17, 1.0, 0.2)).filter(positions, desired)
    active = result.active_rows
    assert list(active) == [1, 2, 1, 0, 0]
    pairs = binding_pairs(positions, result.velocities, active, PARAMS, central=True)
    assert pairs == [(0, 1), (1, 2)], (pairs, active)


def test_binding_pairs_ignore_robots_not_seen_yet() -> None:
    positions = np.array([[0.0, 0.0], [np.nan, np.nan], [0.3, 0.0]])
    safe = np.array([[0.1, 0.0], [0.0, 0.0], [-0.1, 0.0]])
    assert binding_pairs(positions, safe, [1, 1, 1], PARAMS) == [(0, 2)]


def test_the_reader_decodes_by_key_and_counts_bad_input() -> None:
    reader = MessageReader("test")
    pose = Pose("r1", 1.0, "world", 0.5, 0.0, 0.0, "sim")
    assert reader.recorded("cbfswarm/s/r1/pose", pose.encode()) == pose
    assert reader.recorded("cbfswarm/s/r1/alive", b'{"alive": true}') is None
    assert reader.recorded("cbfswarm/s/r2/pose", pose.encode()) is None  # wrong key
    assert reader.recorded("cbfswarm/s/r1/status", b"\x00garbage") is None
    assert reader.dropped == 2
