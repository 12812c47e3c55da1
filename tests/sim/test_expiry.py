"""Commands that expire in the realtime world (issue 22): the simulator never integrates a
command past its ``valid_until_s``; the robot brakes from then on."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.sim.inbox import held_segments
from cbfswarm.sim.saturation import WheelLimits
from cbfswarm.sim.wheels import deadlines, integrate_held
from cbfswarm.wire import WheelCommand


def _command(vx: float, valid_until_s: float | None) -> WheelCommand:
    return WheelCommand(
        "r0", 0.0, 0.0, 0.0, 0.0, 0.0, vx_mps=vx, vy_mps=0.0, valid_until_s=valid_until_s
    )


def _by_deadline(command: WheelCommand) -> float:
    return math.inf if command.valid_until_s is None else command.valid_until_s


def test_a_command_acts_until_its_deadline_then_the_robot_brakes() -> None:
    old = _command(0.1, 10.02)  # in force from the step's start, expires in it
    new = _command(0.2, 10.045)  # arrives later, expires before the step ends
    segments = held_segments(old, [(10.03, new)], 10.0, 10.05, 0.05, _by_deadline)
    assert [s[1] for s in segments] == [old, None, new, None]
    np.testing.assert_allclose([s[0] for s in segments], [0.02, 0.01, 0.015, 0.005], atol=1e-12)


def test_a_command_that_arrives_expired_never_acts() -> None:
    late = _command(0.2, 10.01)
    segments = held_segments(None, [(10.02, late)], 10.0, 10.05, 0.05, _by_deadline)
    assert all(command is None for _, command in segments)
    assert math.isclose(sum(d for d, _ in segments), 0.05)


def test_without_expiry_the_old_behaviour_holds() -> None:
    old = _command(0.1, 10.0)
    assert held_segments(old, [], 10.0, 10.05, 0.05) == [(0.05, old)]


arrivals = st.lists(
    st.tuples(st.floats(0.0, 1.0), st.floats(-0.2, 1.5), st.floats(-0.2, 0.2)),
    max_size=6,
)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(arrivals=arrivals, in_force_until=st.floats(-0.5, 1.5), span=st.floats(0.01, 1.0))
def test_no_command_acts_past_its_deadline_and_the_step_is_whole(
    arrivals: list[tuple[float, float, float]], in_force_until: float, span: float
) -> None:
    """Random arrivals and deadlines: the stretches add up to the step, and a command's
    stretch never reaches past its deadline (the robot brakes instead)."""
    begin, end = 100.0, 100.0 + span
    in_force = _command(0.1, begin + in_force_until)
    timed = sorted(
        ((begin + at * span, _command(v, begin + until)) for at, until, v in arrivals),
        key=lambda item: item[0],
    )
    segments = held_segments(in_force, timed, begin, end, span, _by_deadline)
    assert math.isclose(sum(d for d, _ in segments), span, rel_tol=1e-9, abs_tol=1e-12)
    clock = begin
    for duration, command in segments:
        if command is not None:
            assert command.valid_until_s is not None
            assert clock + duration <= command.valid_until_s + 1e-9
        clock += duration


def test_the_world_moves_a_robot_only_while_its_command_is_valid() -> None:
    """integrate_held with the simulator's deadlines (pose-clock wall time converted to
    the monotonic clock): 0.2 m/s valid for 0.3 s of a 1 s stall moves it 0.06 m."""
    wall_minus_monotonic = 1000.0
    command = _command(0.2, 50.3 + wall_minus_monotonic)
    positions, _ = integrate_held(
        np.zeros((1, 2)),
        np.zeros(1),
        [command],
        [command],
        {},
        50.0,
        51.0,
        "single",
        WheelLimits(0.2, 0.3, 8.0),
        deadlines(wall_minus_monotonic),
    )
    np.testing.assert_allclose(positions, [[0.06, 0.0]], atol=1e-12)
    ignored, _ = integrate_held(
        np.zeros((1, 2)), np.zeros(1), [command], [command], {}, 50.0, 51.0, "single",
        WheelLimits(0.2, 0.3, 8.0),
    )  # fmt: skip
    np.testing.assert_allclose(ignored, [[0.2, 0.0]], atol=1e-12)
