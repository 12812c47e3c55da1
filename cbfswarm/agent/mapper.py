"""Motion mappers: planar velocity (world frame) -> unicycle command -> wheel duty cycles.

The CBF filter works on a single-integrator model: each robot gets a planar velocity
``u = (ux, uy)`` in m/s, expressed in the world frame. A Duckiebot is a unicycle: it can
only drive along its body x-axis (``v``, m/s) and turn about its centre (``omega``, rad/s,
positive = counter-clockwise, right-hand rule with z up). This module maps one to the
other, and then the unicycle command to the two wheel duty cycles of the Duckietown
differential drive.

Two mappers are provided:

* :func:`algorithm1` -- the seed paper's Algorithm 1 (section 4.3): drive-and-turn inside a
  cone of half-angle ``theta_max`` around the body x-axis, rotate in place outside it.
* :func:`near_identity` -- the Robotarium's projection-point ("near-identity
  diffeomorphism") map, which makes a point a distance ``d`` ahead of the axle behave
  exactly like a single integrator.

Every mapper exists once, vectorised over N robots (``*_batch``); the scalar functions
are thin wrappers around it so the maths has a single implementation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm._validation import finite_array, positive
from cbfswarm.config import MapperConfig
from cbfswarm.errors import InvalidParameterError, InvalidStateError

__all__ = [
    "DutyCycles",
    "MapperConfig",
    "UnicycleCommand",
    "WheelCalibration",
    "algorithm1",
    "algorithm1_batch",
    "executed_by_wheels_batch",
    "near_identity",
    "near_identity_batch",
    "unicycle_to_wheels",
    "unicycle_to_wheels_batch",
    "wheels_to_unicycle",
    "wheels_to_unicycle_batch",
]

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------- data types


@dataclass(frozen=True)
class UnicycleCommand:
    """Unicycle command: forward speed (m/s) along the body x-axis and yaw rate (rad/s, CCW +)."""

    linear_velocity_mps: float
    angular_velocity_radps: float


@dataclass(frozen=True)
class DutyCycles:
    """Normalised wheel duty cycles, each in ``[-limit, limit]`` (Duckietown ``WheelsCmd``)."""

    left: float
    right: float


@dataclass(frozen=True)
class WheelCalibration:
    """Duckietown differential-drive calibration (``kinematics_node`` parameters).

    Defaults are the ones shipped with Duckietown's ``dt-car-interface``
    (``dagu_car/kinematics_node``).

    Attributes:
        baseline_m: Distance between the two wheels (m).
        radius_m: Wheel radius (m).
        k: Motor constant (wheel rad/s per unit duty cycle), same for both motors.
        gain: Overall scaling of the duty cycles (dimensionless, > 0).
        trim: Left/right imbalance correction; ``+trim`` boosts the right wheel. Must
            satisfy ``|trim| < gain`` so both effective motor constants stay positive
            (otherwise a wheel would spin backwards or the inverse map would not exist).
        limit: Saturation of each duty cycle, in ``(0, 1]``.
        v_max_mps: Input clip on the forward speed (m/s).
        omega_max_radps: Input clip on the yaw rate (rad/s).
    """

    baseline_m: float = 0.1
    radius_m: float = 0.0318
    k: float = 27.0
    gain: float = 1.0
    trim: float = 0.0
    limit: float = 1.0
    v_max_mps: float = 1.0
    omega_max_radps: float = 8.0

    def __post_init__(self) -> None:
        positive("baseline_m", self.baseline_m)
        positive("radius_m", self.radius_m)
        positive("k", self.k)
        gain = positive("gain", self.gain)
        try:
            trim = float(self.trim)
        except (TypeError, ValueError):
            raise InvalidParameterError("trim", self.trim, "must be a number") from None
        if not math.isfinite(trim) or not abs(trim) < gain:
            raise InvalidParameterError("trim", self.trim, f"must satisfy |trim| < gain={gain}")
        limit = positive("limit", self.limit)
        if limit > 1.0:
            raise InvalidParameterError("limit", self.limit, "must be <= 1 (normalised duty)")
        positive("v_max_mps", self.v_max_mps)
        positive("omega_max_radps", self.omega_max_radps)


_DEFAULT_MAPPER_CONFIG = MapperConfig()
_DEFAULT_CALIBRATION = WheelCalibration()


# --------------------------------------------------------------------------- helpers


def _velocities_and_headings(
    velocities_in_world: ArrayLike, headings_rad: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    velocities = finite_array("velocities_in_world", velocities_in_world, (None, 2))
    headings = finite_array("headings_rad", headings_rad, (None,))
    if headings.shape[0] != velocities.shape[0]:
        raise InvalidStateError(
            "headings_rad",
            f"expected {velocities.shape[0]} headings (one per velocity row)",
            tuple(headings.shape),
        )
    return velocities, headings


def _to_body_frame(velocities: FloatArray, headings: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rotate world-frame velocities by ``-heading``: returns (ṽx forward, ṽy left)."""
    cos_h = np.cos(headings)
    sin_h = np.sin(headings)
    ux = velocities[:, 0]
    uy = velocities[:, 1]
    return cos_h * ux + sin_h * uy, -sin_h * ux + cos_h * uy


def _single(
    name: str, velocity_in_world: ArrayLike, heading_rad: float
) -> tuple[FloatArray, FloatArray]:
    velocity = finite_array(name, velocity_in_world, (2,))
    return velocity.reshape(1, 2), _scalar_array("heading_rad", heading_rad)


# --------------------------------------------------------------------------- Algorithm 1


def algorithm1_batch(
    velocities_in_world: ArrayLike,
    headings_rad: ArrayLike,
    config: MapperConfig = _DEFAULT_MAPPER_CONFIG,
) -> tuple[FloatArray, FloatArray]:
    """Seed Algorithm 1 for N robots at once.

    For each robot: rotate ``u`` into the body frame (ṽx, ṽy); ``e = atan2(ṽy, ṽx)``;
    ``G = (theta_max - |e|) / theta_max`` if ``|e| < theta_max`` else 0;
    ``v = ṽx * G * P_v``; ``omega = e * P_theta``.

    Args:
        velocities_in_world: (N, 2) desired planar velocities, world frame, m/s.
        headings_rad: (N,) robot headings (yaw of the body x-axis in the world), rad.
        config: Gains and cone half-angle.

    Returns:
        ``(v, omega)``: (N,) forward speeds in m/s and (N,) yaw rates in rad/s (CCW +).
        A zero velocity maps to ``(0, 0)``; a velocity exactly behind the robot
        (``e = ±pi``) maps to ``v = 0`` and a CCW turn.

    Raises:
        InvalidStateError: wrong shapes or non-finite inputs.
    """
    velocities, headings = _velocities_and_headings(velocities_in_world, headings_rad)
    body_x, body_y = _to_body_frame(velocities, headings)
    # +0.0 turns -0.0 into +0.0, so "exactly behind" always gives e = +pi (turn CCW)
    # instead of a direction picked by the sign of a rounding zero.
    error_rad = np.arctan2(body_y + 0.0, body_x)
    abs_error = np.abs(error_rad)
    theta_max = config.theta_max_rad
    cone_gain = np.where(abs_error < theta_max, (theta_max - abs_error) / theta_max, 0.0)
    v_mps = body_x * cone_gain * config.gain_v
    omega_radps = error_rad * config.gain_theta
    # A zero request must mean "stand still", not "turn towards atan2(0, -0.0) = pi".
    standing = (velocities[:, 0] == 0.0) & (velocities[:, 1] == 0.0)
    v_mps[standing] = 0.0
    omega_radps[standing] = 0.0
    return v_mps, omega_radps


def algorithm1(
    velocity_in_world: ArrayLike,
    heading_rad: float,
    config: MapperConfig = _DEFAULT_MAPPER_CONFIG,
) -> UnicycleCommand:
    """Seed Algorithm 1 for one robot; see :func:`algorithm1_batch`.

    Args:
        velocity_in_world: (2,) desired planar velocity, world frame, m/s.
        heading_rad: Robot heading, rad.
        config: Gains and cone half-angle.
    """
    velocities, headings = _single("velocity_in_world", velocity_in_world, heading_rad)
    v_mps, omega_radps = algorithm1_batch(velocities, headings, config)
    return UnicycleCommand(float(v_mps[0]), float(omega_radps[0]))


# --------------------------------------------------------------------------- near-identity


def near_identity_batch(
    velocities_in_world: ArrayLike,
    headings_rad: ArrayLike,
    projection_distance_m: float,
) -> tuple[FloatArray, FloatArray]:
    """Robotarium projection-point map for N robots.

    ``v = cos(th) ux + sin(th) uy`` and ``omega = (-sin(th) ux + cos(th) uy) / d``: the
    point ``d`` metres ahead of the axle then moves with exactly ``u``.

    Args:
        velocities_in_world: (N, 2) desired velocities of the projection points, m/s.
        headings_rad: (N,) headings, rad.
        projection_distance_m: ``d`` > 0, m. Small ``d`` tracks ``u`` closely but
            demands large yaw rates.

    Returns:
        ``(v, omega)``: (N,) m/s and (N,) rad/s.
    """
    distance_m = positive("projection_distance_m", projection_distance_m)
    velocities, headings = _velocities_and_headings(velocities_in_world, headings_rad)
    body_x, body_y = _to_body_frame(velocities, headings)
    return body_x, body_y / distance_m


def near_identity(
    velocity_in_world: ArrayLike,
    heading_rad: float,
    projection_distance_m: float,
) -> UnicycleCommand:
    """Robotarium projection-point map for one robot; see :func:`near_identity_batch`."""
    velocities, headings = _single("velocity_in_world", velocity_in_world, heading_rad)
    v_mps, omega_radps = near_identity_batch(velocities, headings, projection_distance_m)
    return UnicycleCommand(float(v_mps[0]), float(omega_radps[0]))


# --------------------------------------------------------------------------- wheels


def unicycle_to_wheels_batch(
    v_mps: ArrayLike,
    omega_radps: ArrayLike,
    calibration: WheelCalibration = _DEFAULT_CALIBRATION,
) -> tuple[FloatArray, FloatArray]:
    """Inverse kinematics of the Duckietown differential drive, for N robots.

    Follows ``dagu_car/src/kinematics_node.py`` (``car_cmd_callback``) of Duckietown's
    ``dt-car-interface``: clip ``v`` to ``±v_max`` and ``omega`` to ``±omega_max``;
    ``omega_r = (v + omega*baseline/2) / radius``, ``omega_l = (v - omega*baseline/2) /
    radius``; ``u_r = omega_r * (gain + trim) / k``, ``u_l = omega_l * (gain - trim) / k``;
    clip each duty cycle to ``±limit``.

    Args:
        v_mps: (N,) forward speeds, m/s.
        omega_radps: (N,) yaw rates, rad/s (CCW +, so the right wheel runs faster).
        calibration: Geometry, motor constant, gain/trim and limits.

    Returns:
        ``(left, right)``: (N,) duty cycles in ``[-limit, limit]``.
    """
    v = finite_array("v_mps", v_mps, (None,))
    omega = finite_array("omega_radps", omega_radps, (None,))
    if omega.shape != v.shape:
        raise InvalidStateError("omega_radps", f"expected shape {v.shape}", tuple(omega.shape))
    cal = calibration
    v = np.clip(v, -cal.v_max_mps, cal.v_max_mps)
    omega = np.clip(omega, -cal.omega_max_radps, cal.omega_max_radps)
    wheel_r_radps = (v + 0.5 * omega * cal.baseline_m) / cal.radius_m
    wheel_l_radps = (v - 0.5 * omega * cal.baseline_m) / cal.radius_m
    k_r_inv = (cal.gain + cal.trim) / cal.k
    k_l_inv = (cal.gain - cal.trim) / cal.k
    right = np.clip(wheel_r_radps * k_r_inv, -cal.limit, cal.limit)
    left = np.clip(wheel_l_radps * k_l_inv, -cal.limit, cal.limit)
    return left, right


def unicycle_to_wheels(
    v_mps: float,
    omega_radps: float,
    calibration: WheelCalibration = _DEFAULT_CALIBRATION,
) -> DutyCycles:
    """Duckietown inverse kinematics for one robot; see :func:`unicycle_to_wheels_batch`."""
    left, right = unicycle_to_wheels_batch(
        _scalar_array("v_mps", v_mps), _scalar_array("omega_radps", omega_radps), calibration
    )
    return DutyCycles(float(left[0]), float(right[0]))


def wheels_to_unicycle_batch(
    left: ArrayLike,
    right: ArrayLike,
    calibration: WheelCalibration = _DEFAULT_CALIBRATION,
) -> tuple[FloatArray, FloatArray]:
    """Forward kinematics (duty cycles -> ``v``, ``omega``), for N robots.

    Exact inverse of :func:`unicycle_to_wheels_batch` when no clipping happened, and the
    same open-loop estimate the Duckietown ``kinematics_node`` publishes:
    ``omega_r = u_r * k / (gain + trim)``, ``omega_l = u_l * k / (gain - trim)``,
    ``v = radius (omega_r + omega_l) / 2``, ``omega = radius (omega_r - omega_l) / baseline``.
    Inputs are not clipped to ``limit``.

    Returns:
        ``(v, omega)``: (N,) m/s and (N,) rad/s.
    """
    u_l = finite_array("left", left, (None,))
    u_r = finite_array("right", right, (None,))
    if u_r.shape != u_l.shape:
        raise InvalidStateError("right", f"expected shape {u_l.shape}", tuple(u_r.shape))
    cal = calibration
    wheel_r_radps = u_r * cal.k / (cal.gain + cal.trim)
    wheel_l_radps = u_l * cal.k / (cal.gain - cal.trim)
    v = cal.radius_m * (wheel_r_radps + wheel_l_radps) / 2.0
    omega = cal.radius_m * (wheel_r_radps - wheel_l_radps) / cal.baseline_m
    return v, omega


def wheels_to_unicycle(
    left: float,
    right: float,
    calibration: WheelCalibration = _DEFAULT_CALIBRATION,
) -> UnicycleCommand:
    """Duckietown forward kinematics for one robot; see :func:`wheels_to_unicycle_batch`."""
    v, omega = wheels_to_unicycle_batch(
        _scalar_array("left", left), _scalar_array("right", right), calibration
    )
    return UnicycleCommand(float(v[0]), float(omega[0]))


def executed_by_wheels_batch(
    v_mps: ArrayLike,
    omega_radps: ArrayLike,
    calibration: WheelCalibration = _DEFAULT_CALIBRATION,
) -> tuple[FloatArray, FloatArray]:
    """What the wheels execute for N commands: duty cycles (input clips, kinematics,
    duty saturation) and back through the forward kinematics. Equal to the command,
    up to rounding, unless something saturated.

    Returns:
        ``(v, omega)``: (N,) m/s and (N,) rad/s.
    """
    left, right = unicycle_to_wheels_batch(v_mps, omega_radps, calibration)
    return wheels_to_unicycle_batch(left, right, calibration)


def _scalar_array(name: str, value: float) -> FloatArray:
    try:
        value_f = float(value)
    except (TypeError, ValueError):
        raise InvalidStateError(name, "must be a number") from None
    if not math.isfinite(value_f):
        raise InvalidStateError(name, "must be finite")
    return np.array([value_f])
