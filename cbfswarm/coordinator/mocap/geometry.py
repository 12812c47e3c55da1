"""Rig pose -> planar arena pose (pure functions; see :mod:`cbfswarm.coordinator.mocap`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from cbfswarm.coordinator.mocap.config import ArenaFrame

__all__ = ["PlanarPose", "heading_from_quaternion", "project_to_arena", "wrap_angle"]

_DEGENERATE_EPS = 1e-9


@dataclass(frozen=True, slots=True)
class PlanarPose:
    """A rigid body's planar pose in the arena frame.

    Attributes:
        x_in_arena_m: Position x, metres.
        y_in_arena_m: Position y, metres.
        heading_in_arena_rad: Heading in (-pi, pi], counter-clockwise from the arena x axis.
    """

    x_in_arena_m: float
    y_in_arena_m: float
    heading_in_arena_rad: float


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle_rad, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def heading_from_quaternion(w: float, x: float, y: float, z: float) -> float:
    """Heading about z of a rotation quaternion ``(w, x, y, z)``, in (-pi, pi].

    The direction of the rotated x axis projected on the xy plane, ``atan2(R[1,0],
    R[0,0])`` of the rotation matrix R (the ZYX-Euler yaw). The quaternion need not be
    normalized (both matrix entries scale with its squared norm) and ``q`` and ``-q``
    give the same heading. NaN if the rotated x axis is vertical or q is zero.
    """
    r00 = w * w + x * x - y * y - z * z
    r10 = 2.0 * (x * y + w * z)
    if math.hypot(r00, r10) <= _DEGENERATE_EPS * (w * w + x * x + y * y + z * z):
        return math.nan
    return wrap_angle(math.atan2(r10, r00))


def project_to_arena(
    position_in_rig: Sequence[float],
    rotation_in_rig_wxyz: Sequence[float],
    arena: ArenaFrame,
    heading_offset_rad: float = 0.0,
) -> PlanarPose | None:
    """Project a rig-frame 3-D pose onto the arena floor (see the module doc).

    Args:
        position_in_rig: Body position ``(x, y, z)`` in rig units and rig axes.
        rotation_in_rig_wxyz: Body orientation as a quaternion ``(w, x, y, z)`` rotating
            body axes into rig axes (need not be normalized).
        arena: Rig -> arena transform.
        heading_offset_rad: Robot forward direction relative to the body's x axis.

    Returns:
        The planar pose, or ``None`` when an input is not finite, the quaternion is zero
        or the body's x axis is vertical (no heading).
    """
    px, py, pz = (float(v) for v in position_in_rig)
    w, x, y, z = (float(v) for v in rotation_in_rig_wxyz)
    if not all(map(math.isfinite, (px, py, pz, w, x, y, z))):
        return None
    norm2 = w * w + x * x + y * y + z * z
    if norm2 <= 0.0 or not math.isfinite(norm2):
        return None
    # First column of the rotation matrix: the body x axis in rig axes (times |q|^2).
    fx = w * w + x * x - y * y - z * z
    fy = 2.0 * (x * y + w * z)
    fz = 2.0 * (x * z - w * y)
    if arena.rig_up_axis == "y":  # rig (x, y, z) -> z-up (x, -z, y)
        py, pz = -pz, py
        fy, fz = -fz, fy
    if math.hypot(fx, fy) <= _DEGENERATE_EPS * norm2:
        return None
    scale = arena.rig_unit_in_m
    ox, oy = arena.origin_in_rig_m
    dx, dy = scale * px - ox, scale * py - oy
    yaw = arena.yaw_of_arena_in_rig_rad
    c, s = math.cos(yaw), math.sin(yaw)
    x_arena = c * dx + s * dy
    y_arena = -s * dx + c * dy
    heading = wrap_angle(math.atan2(fy, fx) - yaw + heading_offset_rad)
    if not (math.isfinite(x_arena) and math.isfinite(y_arena)):
        return None
    return PlanarPose(x_arena, y_arena, heading)
