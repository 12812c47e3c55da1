"""Robot dynamics the simulator integrates (exactly, over one fixed step)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent.certificate import arc_step

__all__ = ["integrate_single_integrator", "integrate_unicycle", "pair_distances"]

FloatArray = NDArray[np.float64]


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
    Euler integration would cut the corner and drift at every step. The displacement is
    written as the arc's chord, ``v dt sinc(omega dt / 2) e(th + omega dt / 2)``
    (:func:`cbfswarm.agent.certificate.arc_step`, the very motion the certificate
    certifies): the same arc as ``v / omega (sin(th + omega dt) - sin(th), ...)``
    without that form's cancellation at small omega.
    """
    return arc_step(positions, headings_rad, linear_velocity_mps, angular_velocity_radps, dt_s)


def pair_distances(positions: FloatArray) -> FloatArray:
    """Distances of all pairs i < j, in ``np.triu_indices`` order (m)."""
    first, second = np.triu_indices(len(positions), k=1)
    gaps = positions[first] - positions[second]
    return np.sqrt(np.einsum("pk,pk->p", gaps, gaps))
