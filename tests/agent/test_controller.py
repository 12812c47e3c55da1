"""Tests of cbfswarm.agent.controller: P and PD velocity commanders."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent.controller import PController, PDController
from cbfswarm.errors import CbfSwarmError, InvalidParameterError, InvalidStateError

PROPERTY = settings(derandomize=True, max_examples=200, deadline=None, database=None)

coordinates = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
points = st.tuples(coordinates, coordinates)
gains = st.floats(0.01, 20.0)
max_speeds = st.floats(0.01, 2.0)


# --------------------------------------------------------------------------- P


def test_p_controller_unsaturated() -> None:
    controller = PController(gain_per_s=2.0, max_speed_mps=1.0)
    np.testing.assert_allclose(controller.command((1.0, 1.0), (1.1, 0.8)), [0.2, -0.4])


def test_p_controller_saturates_by_norm_keeping_direction() -> None:
    controller = PController(gain_per_s=1.0, max_speed_mps=0.5)
    u = controller.command((0.0, 0.0), (3.0, 4.0))  # raw (3, 4), norm 5
    np.testing.assert_allclose(u, [0.3, 0.4])


def test_p_controller_at_goal_is_zero() -> None:
    controller = PController(gain_per_s=1.0, max_speed_mps=0.5)
    np.testing.assert_array_equal(controller.command((0.3, -0.2), (0.3, -0.2)), [0.0, 0.0])


def test_p_controller_infinite_max_speed_disables_saturation() -> None:
    controller = PController(gain_per_s=1.0, max_speed_mps=math.inf)
    np.testing.assert_allclose(controller.command((0.0, 0.0), (30.0, 40.0)), [30.0, 40.0])


def test_p_controller_batch() -> None:
    controller = PController(gain_per_s=1.0, max_speed_mps=0.5)
    u = controller.command_batch(
        [[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]], [[3.0, 4.0], [1.1, 1.0], [0.0, 0.0]]
    )
    np.testing.assert_allclose(u, [[0.3, 0.4], [0.1, 0.0], [0.0, 0.0]])
    assert controller.command_batch(np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 2)


@PROPERTY
@given(
    rows=st.lists(st.tuples(points, points), min_size=1, max_size=20),
    gain=gains,
    max_speed=max_speeds,
)
def test_p_controller_properties(
    rows: list[tuple[tuple[float, float], tuple[float, float]]], gain: float, max_speed: float
) -> None:
    controller = PController(gain, max_speed)
    positions = np.array([row[0] for row in rows])
    goals = np.array([row[1] for row in rows])
    u = controller.command_batch(positions, goals)
    error = goals - positions
    speed = np.hypot(u[:, 0], u[:, 1])
    # Inside the Euclidean ball, hence exactly inside the QP's box.
    assert np.all(speed <= max_speed * (1.0 + 1e-12))
    assert np.all(np.abs(u) <= max_speed)
    # Parallel to, and pointing along, goal - x.
    cross = u[:, 0] * error[:, 1] - u[:, 1] * error[:, 0]
    scale = np.maximum(speed * np.hypot(error[:, 0], error[:, 1]), 1e-300)
    assert np.all(np.abs(cross) <= 1e-9 * scale)
    assert np.all(np.einsum("ij,ij->i", u, error) >= 0.0)
    # Unsaturated rows are exactly gain * error; saturated rows sit on the ball.
    raw_speed = gain * np.hypot(error[:, 0], error[:, 1])
    inside = raw_speed <= max_speed
    np.testing.assert_allclose(u[inside], gain * error[inside], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(speed[~inside], max_speed, rtol=1e-9)
    # Batched == scalar.
    for i in range(len(rows)):
        np.testing.assert_allclose(
            controller.command(positions[i], goals[i]), u[i], rtol=1e-12, atol=1e-15
        )


# --------------------------------------------------------------------------- PD


def test_pd_first_call_is_pure_p_then_derivative_on_error() -> None:
    controller = PDController(gain_p_per_s=1.0, gain_d=0.5, max_speed_mps=math.inf)
    np.testing.assert_allclose(controller.command((0.0, 0.0), (1.0, 0.0), 0.1), [1.0, 0.0])
    # e: (1, 0) -> (0.9, 0); de/dt = -1 m/s; u = 0.9 + 0.5 * (-1)
    np.testing.assert_allclose(controller.command((0.1, 0.0), (1.0, 0.0), 0.1), [0.4, 0.0])
    # dt matters: same error change over 0.2 s halves the derivative term
    np.testing.assert_allclose(controller.command((0.2, 0.0), (1.0, 0.0), 0.2), [0.55, 0.0])


def test_pd_reset_forgets_previous_error() -> None:
    controller = PDController(1.0, 0.5, math.inf)
    controller.command((0.0, 0.0), (1.0, 0.0), 0.1)
    controller.reset()
    np.testing.assert_allclose(controller.command((0.5, 0.0), (1.0, 0.0), 0.1), [0.5, 0.0])


def test_pd_saturates_derivative_kick() -> None:
    controller = PDController(1.0, 0.5, max_speed_mps=0.3)
    controller.command((0.0, 0.0), (0.0, 0.0), 0.02)
    u = controller.command((0.0, 0.0), (0.0, 1.0), 0.02)  # goal jump: raw (0, 26)
    np.testing.assert_allclose(u, [0.0, 0.3])


def test_pd_batch_keeps_independent_state_per_robot() -> None:
    batch = PDController(2.0, 0.3, 0.5)
    singles = [PDController(2.0, 0.3, 0.5) for _ in range(3)]
    rng = np.random.default_rng(7)
    goals = rng.uniform(-1.0, 1.0, (3, 2))
    for _ in range(5):
        positions = rng.uniform(-1.0, 1.0, (3, 2))
        u = batch.command_batch(positions, goals, 0.05)
        for i, single in enumerate(singles):
            np.testing.assert_allclose(single.command(positions[i], goals[i], 0.05), u[i])


def test_pd_robot_count_changes_only_after_reset() -> None:
    controller = PDController(1.0, 0.1, 0.5)
    controller.command_batch(np.zeros((3, 2)), np.ones((3, 2)), 0.1)
    with pytest.raises(InvalidStateError):
        controller.command_batch(np.zeros((2, 2)), np.ones((2, 2)), 0.1)
    with pytest.raises(InvalidStateError):
        controller.command((0.0, 0.0), (1.0, 1.0), 0.1)  # single robot == batch of 1
    controller.reset()
    assert controller.command_batch(np.zeros((2, 2)), np.ones((2, 2)), 0.1).shape == (2, 2)


@PROPERTY
@given(
    trajectory=st.lists(st.tuples(points, points), min_size=1, max_size=10),
    gain_p=gains,
    gain_d=st.floats(0.0, 5.0),
    max_speed=max_speeds,
    dt=st.floats(0.001, 1.0),
)
def test_pd_output_always_within_max_speed(
    trajectory: list[tuple[tuple[float, float], tuple[float, float]]],
    gain_p: float,
    gain_d: float,
    max_speed: float,
    dt: float,
) -> None:
    controller = PDController(gain_p, gain_d, max_speed)
    for position, goal in trajectory:
        u = controller.command(position, goal, dt)
        assert math.hypot(u[0], u[1]) <= max_speed * (1.0 + 1e-12)
        assert np.all(np.abs(u) <= max_speed)


@PROPERTY
@given(trajectory=st.lists(st.tuples(points, points), min_size=1, max_size=10), gain=gains)
def test_pd_with_zero_derivative_gain_equals_p(
    trajectory: list[tuple[tuple[float, float], tuple[float, float]]], gain: float
) -> None:
    pd = PDController(gain, 0.0, 0.4)
    p = PController(gain, 0.4)
    for position, goal in trajectory:
        np.testing.assert_allclose(pd.command(position, goal, 0.05), p.command(position, goal))


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("gain", "max_speed", "name"),
    [
        (0.0, 1.0, "gain_per_s"),
        (-1.0, 1.0, "gain_per_s"),
        (math.nan, 1.0, "gain_per_s"),
        (math.inf, 1.0, "gain_per_s"),
        (1.0, 0.0, "max_speed_mps"),
        (1.0, -0.2, "max_speed_mps"),
        (1.0, math.nan, "max_speed_mps"),
        (1.0, "fast", "max_speed_mps"),
    ],
)
def test_p_controller_rejects_bad_parameters(gain: float, max_speed: float, name: str) -> None:
    with pytest.raises(InvalidParameterError) as info:
        PController(gain, max_speed)
    assert isinstance(info.value, ValueError) and isinstance(info.value, CbfSwarmError)
    assert info.value.name == name


@pytest.mark.parametrize(
    ("args", "name"),
    [
        ((0.0, 0.1, 1.0), "gain_p_per_s"),
        ((1.0, -0.1, 1.0), "gain_d"),
        ((1.0, math.nan, 1.0), "gain_d"),
        ((1.0, 0.1, 0.0), "max_speed_mps"),
    ],
)
def test_pd_controller_rejects_bad_parameters(args: tuple[float, float, float], name: str) -> None:
    with pytest.raises(InvalidParameterError) as info:
        PDController(*args)
    assert info.value.name == name


@pytest.mark.parametrize("dt", [0.0, -0.1, math.nan, math.inf])
def test_pd_rejects_bad_dt(dt: float) -> None:
    controller = PDController(1.0, 0.1, 0.5)
    with pytest.raises(InvalidParameterError):
        controller.command((0.0, 0.0), (1.0, 0.0), dt)


@pytest.mark.parametrize(
    ("position", "goal"),
    [
        ((0.0, 0.0), (math.nan, 0.0)),
        ((0.0, 0.0), (1.0, math.inf)),
        ((math.nan, 0.0), (1.0, 0.0)),
        ((0.0, 0.0, 0.0), (1.0, 0.0)),
        ((0.0, 0.0), (1.0,)),
        ((0.0, 0.0), "home"),
    ],
)
def test_controllers_reject_bad_inputs(position: object, goal: object) -> None:
    with pytest.raises(InvalidStateError):
        PController(1.0, 0.5).command(position, goal)  # type: ignore[arg-type]
    with pytest.raises(InvalidStateError):
        PDController(1.0, 0.1, 0.5).command(position, goal, 0.1)  # type: ignore[arg-type]


def test_batch_rejects_mismatched_shapes_and_nan() -> None:
    for controller_call in (
        PController(1.0, 0.5).command_batch,
        lambda x, g: PDController(1.0, 0.1, 0.5).command_batch(x, g, 0.1),
    ):
        with pytest.raises(InvalidStateError):
            controller_call(np.zeros((3, 2)), np.zeros((2, 2)))
        with pytest.raises(InvalidStateError):
            controller_call(np.zeros(2), np.zeros(2))
        with pytest.raises(InvalidStateError):
            controller_call(np.zeros((1, 2)), np.array([[0.0, math.nan]]))


def test_pd_failed_call_does_not_corrupt_state() -> None:
    controller = PDController(1.0, 0.5, math.inf)
    controller.command((0.0, 0.0), (1.0, 0.0), 0.1)
    with pytest.raises(InvalidStateError):
        controller.command((0.0, 0.0), (math.nan, 0.0), 0.1)
    np.testing.assert_allclose(controller.command((0.1, 0.0), (1.0, 0.0), 0.1), [0.4, 0.0])
