"""The range of every field, and the receivers' per-field limits (no network)."""

from __future__ import annotations

import time
from typing import Any

import msgpack
import pytest

from cbfswarm import wire
from cbfswarm.errors import DecodeError
from cbfswarm.wire.checks import describe
from cbfswarm.wire.receive import Limits
from tests.support.messages import pose

EXAMPLES: list[wire.Message] = [
    pose("r1", 0.5, -0.5, 3, 100.0),
    wire.WheelCommand("r1", 100.0, 0.1, 0.1, 0.1, 0.5, 3, 0.1, 0.0, 99.0),
    wire.Goal("r1", 1.0, 2.0, 0.5, 100.0, "op"),
    wire.GoalAck("r1", True, "", 100.0, "op", 99.0),
    wire.AgentStatus(
        robot="r1",
        stamp_s=100.0,
        tick=3,
        filter_status="optimal",
        pose_age_s=0.01,
        x_m=0.0,
        y_m=0.0,
        theta_rad=0.0,
        goal_x_m=1.0,
        goal_y_m=1.0,
        min_neighbor_distance_m=0.3,
        min_barrier=0.05,
    ),
    wire.DesiredVelocity("r1", 100.0, 3, 0.1, 0.1),
    wire.SafeVelocity("r1", 100.0, 3, 0.1, 0.1, "optimal", 1, 0.001),
    wire.SimTick(3, 0.1, 100.0, (pose("r1", 0.0, 0.0, 3, 100.0),)),
]

FLOAT_FIELDS = [
    (message, f)
    for message in EXAMPLES
    for f in message.FIELDS
    if describe(f.check).type_name.startswith("float")
]


@pytest.mark.parametrize("absurd", [2**64 - 1, 2**63, 1e300, -1e300, 1e15])
@pytest.mark.parametrize(
    ("message", "field"), FLOAT_FIELDS, ids=[f"{m.TYPE_TAG}.{f.wire}" for m, f in FLOAT_FIELDS]
)
def test_absurd_numbers_are_rejected_in_every_float_field(
    message: wire.Message, field: Any, absurd: float
) -> None:
    # Issue 15: "finite" let 2^64 and 1e300 through (a DesiredVelocity vx = 1e300 reached
    # the coordinator's QP). Every float field has a range now.
    data = msgpack.unpackb(message.encode())
    data[field.wire] = absurd
    with pytest.raises(DecodeError, match=f"field '{field.wire}'"):
        type(message).decode(msgpack.packb(data))


def test_the_examples_are_valid() -> None:
    for message in EXAMPLES:
        assert type(message).decode(message.encode()) == message


def test_limits_apply_per_role_nested_poses_included() -> None:
    now = 1000.0
    limits = Limits(arena_half_size_m=2.0, position_margin_m=1.0, max_speed_mps=0.2)
    assert limits.problem(pose("r1", 2.9, -2.9, None, now), now) is None
    outside = limits.problem(pose("r1", 3.1, 0.0, None, now), now)
    assert outside is not None and outside.category == "outside_arena"
    assert "field 'x' (x_m) = 3.1 m is outside the arena (+/-3 m)" in outside.text
    # Goals: the arena itself, no margin.
    goal = limits.problem(wire.Goal("r1", 2.5, 0.0, None, now, "op"), now)
    assert goal is not None and goal.category == "outside_arena"
    ahead = limits.problem(pose("r1", 0.0, 0.0, None, now + wire.MAX_FUTURE_STAMP_S + 0.01), now)
    assert ahead is not None and ahead.category == "future_stamp"
    assert limits.problem(pose("r1", 0.0, 0.0, None, now + wire.MAX_FUTURE_STAMP_S), now) is None
    fast = limits.problem(wire.SafeVelocity("r1", now, 3, 0.25, 0.0, "optimal"), now)
    assert fast is not None and fast.category == "too_fast"
    nested = wire.SimTick(3, 0.1, now, (pose("a", 0, 0, 3, now), pose("b", 0, 9.0, 3, now)))
    found = limits.problem(nested, now)
    assert found is not None and found.text.startswith("pose of 'b': field 'y'")
    # Statuses and wheel commands carry speeds too, but nobody acts on a status's.
    assert Limits().problem(wire.WheelCommand("r1", now, 0, 0, 5.0, 0, None), now) is None
    # Deadlines may lie ahead by a hold (issue 22), not for ever.
    hold = wire.MAX_HOLD_S + wire.MAX_FUTURE_STAMP_S
    valid = wire.WheelCommand("r1", now, 0, 0, 0.1, 0, None, valid_until_s=now + hold)
    assert limits.problem(valid, now) is None
    far = wire.WheelCommand("r1", now, 0, 0, 0.1, 0, None, valid_until_s=now + hold + 0.01)
    problem = limits.problem(far, now)
    assert problem is not None and problem.category == "far_deadline"
    # The text says how far ahead, as the stamp's does (a mutant once printed value + now).
    assert f"is {hold + 0.01:.3g} s ahead of this clock" in problem.text
    assert f"is {wire.MAX_FUTURE_STAMP_S + 0.01:.3g} s ahead of this clock" in ahead.text
    answer = wire.SafeVelocity("r1", now, 3, 0.1, 0.0, "optimal", valid_until_s=now + 1e6)
    assert limits.problem(answer, now) is not None


def test_receivers_limits_use_the_wall_clock_by_default() -> None:
    assert Limits().problem(pose("r1", 0.0, 0.0, None, time.time() + 5.0)) is not None
    assert Limits().problem(pose("r1", 0.0, 0.0, None, time.time())) is None
