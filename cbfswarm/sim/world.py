"""Robot dynamics the simulator integrates (exactly, over one fixed step)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["integrate_single_integrator", "integrate_unicycle", "pair_distances"]

FloatArray = NDArray[np.float64]

_STRAIGHT_OMEGA_RADPS = 1e-9  # below this the arc formula loses precision: drive straight


def integrate_single_integrator(
    positions: FloatArray, velocities: FloatArray, dt_s: float
) -> FloatArray:
    """x_{k+1} = x_k + dt u_k (exact for a velocity held over the step)."""
    return positions + dt_s * velocities


def integrate_unicycle(
    positions: FloatArray,
    headings_rad: FloatArray,
    linear_velocity_mps: FloatArray,
    angular_velocity_radps: FloatArray,
    dt_s: float,
) -> tuple[FloatArray, FloatArray]:
    """Exact integration of x' = v cos(th), y' = v sin(th), th' = omega over one step.

    With (v, omega) held constant the robot follows a circular arc of radius v/omega;
    Euler integration would cut the corner and drift at every step.
    """
    v, omega = linear_velocity_mps, angular_velocity_radps
    heading_next = headings_rad + omega * dt_s
    turning = np.abs(omega) > _STRAIGHT_OMEGA_RADPS
    safe_omega = np.where(turning, omega, 1.0)
    arc_x = np.where(
        turning,
        v / safe_omega * (np.sin(heading_next) - np.sin(headings_rad)),
        v * dt_s * np.cos(headings_rad),
    )
    arc_y = np.where(
        turning,
        v / safe_omega * (np.cos(headings_rad) - np.cos(heading_next)),
        v * dt_s * np.sin(headings_rad),
    )
    positions_next = positions + np.column_stack([arc_x, arc_y])
    wrapped = (heading_next + np.pi) % (2.0 * np.pi) - np.pi
    return positions_next, wrapped


def pair_distances(positions: FloatArray) -> FloatArray:
    """Distances of all pairs i < j, in ``np.triu_indices`` order (m)."""
    first, second = np.triu_indices(len(positions), k=1)
    gaps = positions[first] - positions[second]
    return np.sqrt(np.einsum("pk,pk->p", gaps, gaps))
