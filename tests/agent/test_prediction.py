"""The own-pose prediction of a realtime agent, and the realtime world it predicts."""

from __future__ import annotations

import itertools
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent.certificate import arc_step
from cbfswarm.agent.prediction import MotionLog, SentCommand
from cbfswarm.sim.inbox import held_segments
from cbfswarm.wire import WheelCommand

commands = st.lists(
    st.tuples(
        st.floats(0.001, 0.05),  # gap to the previous command (s)
        st.floats(-0.3, 0.3),  # v
        st.floats(-8.0, 8.0),  # omega
    ),
    min_size=1,
    max_size=8,
)


def logged(sequence: list[tuple[float, float, float]], start_s: float = 100.0) -> MotionLog:
    log = MotionLog()
    at = start_s
    for gap, v, omega in sequence:
        at += gap
        log.record(SentCommand(at, v, omega))
    return log


@settings(max_examples=200, deadline=None, derandomize=True)
@given(sequence=commands, stamp_offset=st.floats(0.0, 0.1), split=st.floats(0.0, 1.0))
def test_the_prediction_is_the_exact_arcs_of_the_commands_in_force(
    sequence: list[tuple[float, float, float]], stamp_offset: float, split: float
) -> None:
    """Predicting from a stamp to a time equals integrating each command over the part
    of that span it was in force, and composes: stamp -> t1 -> t2 = stamp -> t2."""
    log = logged(sequence)
    stamp = 100.0 + stamp_offset
    until = stamp + sum(gap for gap, _, _ in sequence) + 0.03
    whole = log.predict(np.array([0.3, -0.2]), 0.4, stamp, until)
    middle = stamp + split * (until - stamp)
    first = log.predict(np.array([0.3, -0.2]), 0.4, stamp, middle)
    second = log.predict(first.position_in_world, first.heading_rad, middle, until)
    np.testing.assert_allclose(second.position_in_world, whole.position_in_world, atol=1e-12)
    assert math.isclose(math.cos(second.heading_rad), math.cos(whole.heading_rad), abs_tol=1e-12)
    # By hand: the arcs of the commands in force.
    position, heading = np.array([[0.3, -0.2]]), np.array([0.4])
    times = np.cumsum([gap for gap, _, _ in sequence]) + 100.0
    edges = [stamp, *[t for t in times if stamp < t < until], until]
    for begin, end in itertools.pairwise(edges):
        in_force = [i for i, t in enumerate(times) if t <= begin]
        if not in_force:
            continue  # before the first command: standing
        _, v, omega = sequence[in_force[-1]]
        position, heading = arc_step(
            position, heading, np.array([v]), np.array([omega]), end - begin
        )
    np.testing.assert_allclose(whole.position_in_world, position[0], atol=1e-12)


def test_the_residual_measures_what_the_log_did_not_know() -> None:
    """A pose that moved as the log says has no residual; one whose last command was
    lost (the robot kept the previous one) shows the gap, and it is remembered for a
    second."""
    log = MotionLog()
    log.record(SentCommand(10.0, 0.2, 0.0))
    assert log.residual(np.zeros(2), 0.0, 10.0) is None  # the first pose
    assert log.residual(np.array([0.2 * 0.05, 0.0]), 0.0, 10.05) < 1e-15
    log.record(SentCommand(10.06, 0.0, 0.0))  # lost on the way: the robot drives on
    gap = log.residual(np.array([0.2 * 0.1, 0.0]), 0.0, 10.1)
    assert gap is not None and math.isclose(gap, 0.2 * 0.04, rel_tol=1e-9)
    assert math.isclose(log.recent_residual_m(10.5), 0.2 * 0.04, rel_tol=1e-9)
    assert log.recent_residual_m(12.0) == 0.0
    assert math.isclose(log.residual_max_m, 0.2 * 0.04, rel_tol=1e-9)


def test_single_integrators_and_stops_use_the_planar_velocity() -> None:
    log = MotionLog()
    log.record(SentCommand(1.0, 0.0, 0.0, (0.1, -0.2)))
    log.record_stop(1.5)
    predicted = log.predict(np.zeros(2), 0.0, 1.25, 2.0)
    np.testing.assert_allclose(predicted.position_in_world, [0.025, -0.05], atol=1e-15)
    assert predicted.horizon_s == 0.75


def _command(tag: float) -> WheelCommand:
    return WheelCommand("r0", 0.0, 0.0, 0.0, tag, 0.0)


def test_a_command_acts_in_the_realtime_world_from_its_arrival() -> None:
    """The realtime simulator's step: the previous command until the first arrival,
    each arrival from then on, scaled to the simulated step."""
    old, a, b = _command(1.0), _command(2.0), _command(3.0)
    segments = held_segments(old, [(10.02, a), (10.03, b)], 10.0, 10.05, 0.033)
    assert [s[1] for s in segments] == [old, a, b]
    np.testing.assert_allclose([s[0] for s in segments], [0.4 * 0.033, 0.2 * 0.033, 0.4 * 0.033])
    # Arrivals before the step (late take) count from its start; none: the old command.
    assert held_segments(old, [(9.9, a)], 10.0, 10.05, 0.033) == [(0.033, a)]
    assert held_segments(None, [], 10.0, 10.05, 0.033) == [(0.033, None)]
