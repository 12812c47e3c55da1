"""Tests of cbfswarm.agent.mapper: Algorithm 1, near-identity map, Duckietown wheel kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cbfswarm.agent.mapper import (
    DutyCycles,
    MapperConfig,
    UnicycleCommand,
    WheelCalibration,
    algorithm1,
    algorithm1_batch,
    near_identity,
    near_identity_batch,
    unicycle_to_wheels,
    unicycle_to_wheels_batch,
    wheels_to_unicycle,
    wheels_to_unicycle_batch,
)
from cbfswarm.errors import CbfSwarmError, InvalidParameterError, InvalidStateError

PI = math.pi
DEFAULT = MapperConfig()  # theta_max = pi/2, P_v = 1, P_theta = 4 (1/s)
# Duckietown defaults: duty = wheel rate / k, wheel rate = speed / radius.
DUTY_PER_MPS = 1.0 / 0.0318 / 27.0

# Deterministic hypothesis runs: same examples on every machine and every run.
PROPERTY = settings(derandomize=True, max_examples=200, deadline=None, database=None)

speeds = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
headings = st.floats(-4.0 * PI, 4.0 * PI, allow_nan=False, allow_infinity=False)
configs = st.builds(
    MapperConfig,
    theta_max_rad=st.floats(0.05, PI),
    gain_v=st.floats(0.1, 5.0),
    gain_theta=st.floats(0.1, 10.0),
)


def robots(max_size: int = 20) -> st.SearchStrategy[list[tuple[float, float, float]]]:
    """Lists of (ux, uy, heading) rows."""
    return st.lists(st.tuples(speeds, speeds, headings), min_size=1, max_size=max_size)


def unpack(rows: list[tuple[float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
    array = np.array(rows, dtype=np.float64)
    return array[:, :2], array[:, 2]


def assert_same_angle_rate(a: float, b: float, gain_theta: float) -> None:
    """omega/P_theta are angles: equal up to rounding, or +pi vs -pi exactly behind."""
    diff = (a - b) / gain_theta
    assert abs(math.remainder(diff, 2.0 * PI)) < 1e-9


# --------------------------------------------------------------------------- Algorithm 1

ALGORITHM1_CASES = [
    # (id, velocity_in_world, heading, expected v, expected omega)
    ("straight ahead", (0.3, 0.0), 0.0, 0.3, 0.0),
    # 45 deg left: e = pi/4, G = (pi/2 - pi/4)/(pi/2) = 0.5, v = 0.2*0.5, omega = 4*pi/4 > 0
    ("45 deg left", (0.2, 0.2), 0.0, 0.1, PI),
    ("45 deg right", (0.2, -0.2), 0.0, 0.1, -PI),
    # |e| = theta_max is already outside the (strict) cone: pure rotation
    ("90 deg left, boundary", (0.0, 0.2), 0.0, 0.0, 2.0 * PI),
    ("90 deg right, boundary", (0.0, -0.2), 0.0, 0.0, -2.0 * PI),
    ("135 deg left", (-0.2, 0.2), 0.0, 0.0, 3.0 * PI),
    ("135 deg right", (-0.2, -0.2), 0.0, 0.0, -3.0 * PI),
    # exactly behind: e = +pi (ties broken CCW, also for a -0.0 lateral component)
    ("exactly behind", (-0.2, 0.0), 0.0, 0.0, 4.0 * PI),
    ("exactly behind, -0.0", (-0.2, -0.0), 0.0, 0.0, 4.0 * PI),
    ("zero velocity", (0.0, 0.0), 0.0, 0.0, 0.0),
    ("zero velocity, heading pi", (-0.0, 0.0), PI, 0.0, 0.0),
    ("zero velocity, heading 1 rad", (0.0, -0.0), 1.0, 0.0, 0.0),
    # heading != 0: the world velocity is rotated by -heading into the body frame
    ("heading 90, world +y is ahead", (0.0, 0.3), PI / 2, 0.3, 0.0),
    ("heading 90, world +x is to the right", (0.3, 0.0), PI / 2, 0.0, -2.0 * PI),
    ("heading 45, world +x is 45 deg right", (0.2, 0.0), PI / 4, 0.2 * math.sqrt(0.5) * 0.5, -PI),
    ("heading -90, world +x is to the left", (0.3, 0.0), -PI / 2, 0.0, 2.0 * PI),
    ("heading 180, world -x is ahead", (-0.25, 0.0), PI, 0.25, 0.0),
    ("heading 360 + 45 wraps", (0.2, 0.2), 2.0 * PI + PI / 4, 0.2 * math.sqrt(2.0), 0.0),
]


@pytest.mark.parametrize(
    ("velocity", "heading", "expected_v", "expected_omega"),
    [case[1:] for case in ALGORITHM1_CASES],
    ids=[case[0] for case in ALGORITHM1_CASES],
)
def test_algorithm1_table(
    velocity: tuple[float, float], heading: float, expected_v: float, expected_omega: float
) -> None:
    command = algorithm1(velocity, heading, DEFAULT)
    assert isinstance(command, UnicycleCommand)
    assert command.linear_velocity_mps == pytest.approx(expected_v, abs=1e-12)
    assert command.angular_velocity_radps == pytest.approx(expected_omega, abs=1e-12)


def test_algorithm1_exactly_behind_with_rotated_heading_is_pure_rotation() -> None:
    # heading pi, world +x: body (-0.2, -2.4e-17), so e is -pi up to rounding.
    command = algorithm1((0.2, 0.0), PI)
    assert command.linear_velocity_mps == 0.0
    assert abs(command.angular_velocity_radps) == pytest.approx(4.0 * PI)


def test_algorithm1_custom_config() -> None:
    config = MapperConfig(theta_max_rad=PI / 3, gain_v=2.0, gain_theta=1.0)
    # e = pi/4: G = (pi/3 - pi/4) / (pi/3) = 0.25; v = 0.2 * 0.25 * 2
    command = algorithm1((0.2, 0.2), 0.0, config)
    assert command.linear_velocity_mps == pytest.approx(0.1)
    assert command.angular_velocity_radps == pytest.approx(PI / 4)
    # e = 75 deg > theta_max = 60 deg: pure rotation
    rotate = algorithm1((math.cos(1.309), math.sin(1.309)), 0.0, config)
    assert rotate.linear_velocity_mps == 0.0
    assert rotate.angular_velocity_radps == pytest.approx(1.309)


def test_algorithm1_theta_max_pi_backs_up_inside_cone() -> None:
    # Documented: theta_max > pi/2 lets the robot reverse along an arc.
    config = MapperConfig(theta_max_rad=PI)
    command = algorithm1((-0.2, 0.2), 0.0, config)  # e = 3pi/4, G = 0.25
    assert command.linear_velocity_mps == pytest.approx(-0.2 * 0.25)


def test_algorithm1_default_config_values() -> None:
    assert MapperConfig() == MapperConfig(theta_max_rad=PI / 2, gain_v=1.0, gain_theta=4.0)
    assert algorithm1((0.2, 0.2), 0.0) == algorithm1((0.2, 0.2), 0.0, DEFAULT)


def test_algorithm1_batch_shapes_and_empty() -> None:
    v, omega = algorithm1_batch(np.zeros((0, 2)), np.zeros(0))
    assert v.shape == (0,) and omega.shape == (0,)
    v, omega = algorithm1_batch([[0.3, 0.0], [0.2, 0.2], [0.0, 0.0]], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(v, [0.3, 0.1, 0.0])
    np.testing.assert_allclose(omega, [0.0, PI, 0.0])
    assert v.dtype == np.float64 and omega.dtype == np.float64


@PROPERTY
@given(rows=robots(), config=configs)
def test_algorithm1_batch_equals_scalar(
    rows: list[tuple[float, float, float]], config: MapperConfig
) -> None:
    velocities, heads = unpack(rows)
    v, omega = algorithm1_batch(velocities, heads, config)
    for i, (ux, uy, heading) in enumerate(rows):
        single = algorithm1((ux, uy), heading, config)
        assert single.linear_velocity_mps == pytest.approx(v[i], rel=1e-9, abs=1e-12)
        assert_same_angle_rate(single.angular_velocity_radps, omega[i], config.gain_theta)


@PROPERTY
@given(rows=robots(), config=configs)
def test_algorithm1_bounds(rows: list[tuple[float, float, float]], config: MapperConfig) -> None:
    velocities, heads = unpack(rows)
    v, omega = algorithm1_batch(velocities, heads, config)
    speed = np.hypot(velocities[:, 0], velocities[:, 1])
    # G <= 1 and |ṽx| <= |u|, so the mapper never asks for more than P_v |u|.
    assert np.all(np.abs(v) <= speed * config.gain_v * (1.0 + 1e-12) + 1e-15)
    assert np.all(np.abs(omega) <= PI * config.gain_theta * (1.0 + 1e-12))
    if config.theta_max_rad <= PI / 2:
        assert np.all(v >= 0.0)  # inside a cone of at most 90 deg, ṽx > 0


@PROPERTY
@given(ux=speeds, uy=speeds, heading=headings, config=configs)
def test_algorithm1_is_rotation_invariant(
    ux: float, uy: float, heading: float, config: MapperConfig
) -> None:
    # Rotating both the velocity and the heading by the same angle changes nothing
    # (away from e = ±pi where the rotation direction is a tie).
    assume(math.hypot(ux, uy) > 1e-6)  # tiny/subnormal inputs lose their direction
    alpha = 0.7
    c, s = math.cos(alpha), math.sin(alpha)
    base = algorithm1((ux, uy), heading, config)
    turned = algorithm1((c * ux - s * uy, s * ux + c * uy), heading + alpha, config)
    assert turned.linear_velocity_mps == pytest.approx(base.linear_velocity_mps, abs=1e-9)
    assert_same_angle_rate(
        turned.angular_velocity_radps, base.angular_velocity_radps, config.gain_theta
    )


# --------------------------------------------------------------------------- near-identity

NEAR_IDENTITY_CASES = [
    # (id, velocity, heading, d, expected v, expected omega)
    ("heading 0", (0.3, 0.1), 0.0, 0.05, 0.3, 2.0),
    ("heading 90", (0.3, 0.1), PI / 2, 0.05, 0.1, -6.0),
    ("heading 180", (0.3, 0.1), PI, 0.1, -0.3, -1.0),
    ("heading 45, lateral", (-0.1, 0.1), PI / 4, 0.05, 0.0, 0.2 * math.sqrt(2.0) * 10.0),
    ("zero", (0.0, 0.0), 1.0, 0.05, 0.0, 0.0),
]


@pytest.mark.parametrize(
    ("velocity", "heading", "distance", "expected_v", "expected_omega"),
    [case[1:] for case in NEAR_IDENTITY_CASES],
    ids=[case[0] for case in NEAR_IDENTITY_CASES],
)
def test_near_identity_table(
    velocity: tuple[float, float],
    heading: float,
    distance: float,
    expected_v: float,
    expected_omega: float,
) -> None:
    command = near_identity(velocity, heading, distance)
    assert command.linear_velocity_mps == pytest.approx(expected_v, abs=1e-12)
    assert command.angular_velocity_radps == pytest.approx(expected_omega, abs=1e-12)


@PROPERTY
@given(rows=robots(), distance=st.floats(0.01, 1.0))
def test_near_identity_batch_equals_scalar_and_reproduces_u(
    rows: list[tuple[float, float, float]], distance: float
) -> None:
    velocities, heads = unpack(rows)
    v, omega = near_identity_batch(velocities, heads, distance)
    for i, (ux, uy, heading) in enumerate(rows):
        single = near_identity((ux, uy), heading, distance)
        assert single.linear_velocity_mps == pytest.approx(v[i], rel=1e-9, abs=1e-12)
        assert single.angular_velocity_radps == pytest.approx(omega[i], rel=1e-9, abs=1e-12)
    # The projection point's velocity R(th) [v, d*omega] is exactly u.
    c, s = np.cos(heads), np.sin(heads)
    point_velocity = np.stack([c * v - s * distance * omega, s * v + c * distance * omega], 1)
    np.testing.assert_allclose(point_velocity, velocities, atol=1e-12)


# --------------------------------------------------------------------------- wheels


def test_default_calibration_values() -> None:
    assert WheelCalibration() == WheelCalibration(
        baseline_m=0.1,
        radius_m=0.0318,
        k=27.0,
        gain=1.0,
        trim=0.0,
        limit=1.0,
        v_max_mps=1.0,
        omega_max_radps=8.0,
    )


def test_wheels_straight() -> None:
    command = unicycle_to_wheels(0.2, 0.0)
    assert isinstance(command, DutyCycles)
    assert command.left == pytest.approx(0.2 / 0.0318 / 27.0)
    assert command.right == pytest.approx(0.2 / 0.0318 / 27.0)
    assert command.left == pytest.approx(0.232937, abs=1e-6)


def test_wheels_rotation_in_place_ccw_spins_right_wheel_forward() -> None:
    command = unicycle_to_wheels(0.0, 1.0)
    expected = 0.5 * 1.0 * 0.1 / 0.0318 / 27.0  # = 0.058234...
    assert command.right == pytest.approx(expected)
    assert command.left == pytest.approx(-expected)


def test_wheels_arc() -> None:
    command = unicycle_to_wheels(0.1, 2.0)
    assert command.right == pytest.approx((0.1 + 0.1) / 0.0318 / 27.0)
    assert command.left == pytest.approx(0.0, abs=1e-15)


def test_wheels_trim_boosts_right_and_cuts_left() -> None:
    calibration = WheelCalibration(trim=0.1)
    command = unicycle_to_wheels(0.2, 0.0, calibration)
    assert command.right == pytest.approx(0.2 / 0.0318 * 1.1 / 27.0)
    assert command.left == pytest.approx(0.2 / 0.0318 * 0.9 / 27.0)


def test_wheels_gain_scales_both() -> None:
    command = unicycle_to_wheels(0.2, 0.0, WheelCalibration(gain=0.5))
    assert command.left == pytest.approx(0.5 * 0.2 * DUTY_PER_MPS)
    assert command.right == pytest.approx(0.5 * 0.2 * DUTY_PER_MPS)


def test_wheels_output_clipped_at_limit() -> None:
    # 1.0 m/s needs duty 1.1647 > 1: both wheels saturate at +-limit.
    assert unicycle_to_wheels(1.0, 0.0) == DutyCycles(1.0, 1.0)
    assert unicycle_to_wheels(-1.0, 0.0) == DutyCycles(-1.0, -1.0)
    calibration = WheelCalibration(limit=0.5)
    assert unicycle_to_wheels(0.5, 0.0, calibration) == DutyCycles(0.5, 0.5)  # 0.582 -> 0.5
    # Only the outer wheel saturates on a tight arc.
    command = unicycle_to_wheels(0.4, 8.0, calibration)
    assert command.right == 0.5
    assert command.left == pytest.approx((0.4 - 0.4) / 0.0318 / 27.0, abs=1e-12)


def test_wheels_inputs_clipped_to_v_max_and_omega_max() -> None:
    calibration = WheelCalibration(v_max_mps=0.1, omega_max_radps=2.0)
    assert unicycle_to_wheels(0.5, 0.0, calibration).left == pytest.approx(0.1 * DUTY_PER_MPS)
    assert unicycle_to_wheels(-0.5, 0.0, calibration).left == pytest.approx(-0.1 * DUTY_PER_MPS)
    spin = unicycle_to_wheels(0.0, -20.0, calibration)
    assert spin.left == pytest.approx(0.5 * 2.0 * 0.1 * DUTY_PER_MPS)
    assert spin.right == pytest.approx(-0.5 * 2.0 * 0.1 * DUTY_PER_MPS)
    # Default omega_max = 8 rad/s
    assert unicycle_to_wheels(0.0, 100.0) == unicycle_to_wheels(0.0, 8.0)


def test_wheels_to_unicycle_hand_computed() -> None:
    duty = 0.2 * DUTY_PER_MPS
    command = wheels_to_unicycle(duty, duty)
    assert command.linear_velocity_mps == pytest.approx(0.2)
    assert command.angular_velocity_radps == pytest.approx(0.0, abs=1e-15)
    spin = wheels_to_unicycle(-0.1, 0.1)
    assert spin.linear_velocity_mps == pytest.approx(0.0, abs=1e-15)
    assert spin.angular_velocity_radps == pytest.approx(0.0318 * 2 * 0.1 * 27.0 / 0.1)
    # Not clipped to limit: the inverse is a pure linear map.
    assert wheels_to_unicycle(2.0, 2.0).linear_velocity_mps == pytest.approx(2.0 / DUTY_PER_MPS)


calibrations = st.builds(
    WheelCalibration,
    baseline_m=st.floats(0.05, 0.2),
    radius_m=st.floats(0.02, 0.05),
    k=st.floats(20.0, 40.0),
    gain=st.floats(0.8, 1.2),
    trim=st.floats(-0.1, 0.1),
)


@PROPERTY
@given(v=st.floats(-0.3, 0.3), omega=st.floats(-3.0, 3.0), calibration=calibrations)
def test_wheels_round_trip_when_unclipped(
    v: float, omega: float, calibration: WheelCalibration
) -> None:
    # Worst case |duty| = (0.3 + 0.5*3*0.2)/0.02 * 1.3/20 = 1.95 could clip; skip those.
    wheels = unicycle_to_wheels(v, omega, calibration)
    assume(max(abs(wheels.left), abs(wheels.right)) < calibration.limit)
    back = wheels_to_unicycle(wheels.left, wheels.right, calibration)
    assert back.linear_velocity_mps == pytest.approx(v, abs=1e-12)
    assert back.angular_velocity_radps == pytest.approx(omega, abs=1e-10)


@PROPERTY
@given(
    rows=st.lists(st.tuples(st.floats(-3.0, 3.0), st.floats(-20.0, 20.0)), max_size=20),
    calibration=calibrations,
)
def test_wheels_batch_equals_scalar_and_respects_limit(
    rows: list[tuple[float, float]], calibration: WheelCalibration
) -> None:
    array = np.array(rows, dtype=np.float64).reshape(-1, 2)
    left, right = unicycle_to_wheels_batch(array[:, 0], array[:, 1], calibration)
    assert np.all(np.abs(left) <= calibration.limit)
    assert np.all(np.abs(right) <= calibration.limit)
    v_back, omega_back = wheels_to_unicycle_batch(left, right, calibration)
    for i, (v, omega) in enumerate(rows):
        single = unicycle_to_wheels(v, omega, calibration)
        assert single.left == pytest.approx(left[i], rel=1e-12, abs=1e-15)
        assert single.right == pytest.approx(right[i], rel=1e-12, abs=1e-15)
        back = wheels_to_unicycle(single.left, single.right, calibration)
        assert back.linear_velocity_mps == pytest.approx(v_back[i], rel=1e-12, abs=1e-15)
        assert back.angular_velocity_radps == pytest.approx(omega_back[i], rel=1e-12, abs=1e-15)


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "kwargs",
    [
        {"theta_max_rad": 0.0},
        {"theta_max_rad": -1.0},
        {"theta_max_rad": PI + 1e-9},
        {"theta_max_rad": math.nan},
        {"theta_max_rad": math.inf},
        {"gain_v": 0.0},
        {"gain_v": math.nan},
        {"gain_theta": -4.0},
        {"gain_theta": "fast"},
    ],
)
def test_mapper_config_rejects_bad_parameters(kwargs: dict[str, object]) -> None:
    with pytest.raises(InvalidParameterError) as info:
        MapperConfig(**kwargs)  # type: ignore[arg-type]
    assert isinstance(info.value, ValueError) and isinstance(info.value, CbfSwarmError)
    assert info.value.name == next(iter(kwargs))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"baseline_m": 0.0},
        {"radius_m": -0.03},
        {"k": 0.0},
        {"gain": 0.0},
        {"gain": math.nan},
        {"trim": 1.0},  # |trim| must be < gain
        {"trim": -1.5},
        {"trim": math.nan},
        {"limit": 0.0},
        {"limit": 1.5},
        {"v_max_mps": 0.0},
        {"omega_max_radps": math.inf},
    ],
)
def test_wheel_calibration_rejects_bad_parameters(kwargs: dict[str, object]) -> None:
    with pytest.raises(InvalidParameterError) as info:
        WheelCalibration(**kwargs)  # type: ignore[arg-type]
    assert isinstance(info.value, ValueError)
    assert info.value.name == next(iter(kwargs))


def test_near_identity_rejects_bad_distance() -> None:
    for distance in (0.0, -0.05, math.nan, math.inf):
        with pytest.raises(InvalidParameterError):
            near_identity((0.1, 0.0), 0.0, distance)
        with pytest.raises(InvalidParameterError):
            near_identity_batch(np.zeros((1, 2)), np.zeros(1), distance)


@pytest.mark.parametrize(
    ("velocity", "heading"),
    [
        ((math.nan, 0.0), 0.0),
        ((0.1, math.inf), 0.0),
        ((0.1, 0.0), math.nan),
        ((0.1, 0.0), math.inf),
        ((0.1, 0.0, 0.0), 0.0),
        ((0.1,), 0.0),
        ("ab", 0.0),
        ((0.1, 0.0), "north"),
    ],
)
def test_scalar_mappers_reject_bad_inputs(velocity: object, heading: object) -> None:
    with pytest.raises(InvalidStateError):
        algorithm1(velocity, heading)  # type: ignore[arg-type]
    with pytest.raises(InvalidStateError):
        near_identity(velocity, heading, 0.05)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("velocities", "heads"),
    [
        (np.zeros((3, 2)), np.zeros(2)),  # count mismatch
        (np.zeros((3, 2)), np.zeros((3, 1))),
        (np.zeros(2), np.zeros(1)),  # not (N, 2)
        (np.zeros((3, 3)), np.zeros(3)),
        (np.array([[0.1, math.nan]]), np.zeros(1)),
        (np.zeros((1, 2)), np.array([math.inf])),
    ],
)
def test_batch_mappers_reject_bad_inputs(velocities: np.ndarray, heads: np.ndarray) -> None:
    with pytest.raises(InvalidStateError):
        algorithm1_batch(velocities, heads)
    with pytest.raises(InvalidStateError):
        near_identity_batch(velocities, heads, 0.05)


def test_wheel_functions_reject_bad_inputs() -> None:
    with pytest.raises(InvalidStateError):
        unicycle_to_wheels(math.nan, 0.0)
    with pytest.raises(InvalidStateError):
        unicycle_to_wheels(0.1, math.inf)
    with pytest.raises(InvalidStateError):
        wheels_to_unicycle(0.1, math.nan)
    with pytest.raises(InvalidStateError):
        unicycle_to_wheels_batch(np.zeros(3), np.zeros(2))
    with pytest.raises(InvalidStateError):
        wheels_to_unicycle_batch(np.zeros(3), np.zeros((3, 1)))


def test_commands_are_frozen() -> None:
    command = algorithm1((0.1, 0.0), 0.0)
    with pytest.raises(AttributeError):
        command.linear_velocity_mps = 1.0  # type: ignore[misc]
    with pytest.raises(AttributeError):
        DEFAULT.gain_v = 2.0  # type: ignore[misc]
