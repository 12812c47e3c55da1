"""An independent integration of the unicycle's arc, for tests of the code that moves
robots along arcs (the simulator's world and the executed-motion certificate).

``cbfswarm.agent.certificate.arc_step`` writes the step as a chord, ``v dt sinc(omega
dt / 2) e(th + omega dt / 2)``, and the simulator integrates with that same function:
a test that checks the certificate with it would agree with any error they share. This
is the textbook closed form instead,

    x(t) = x + v / omega (sin(th + omega t) - sin(th)),
    y(t) = y + v / omega (cos(th) - cos(th + omega t)),

and, where ``|omega t|`` is small (the closed form cancels there, losing about
``eps / |omega t|`` relative accuracy), its Taylor series in ``omega t``: ``x(t) = x +
v t (cos(th) S - sin(th) C)``, ``y(t) = y + v t (sin(th) S + cos(th) C)`` with ``S =
sin(z) / z`` and ``C = (1 - cos(z)) / z`` (z = omega t), whose first term is the
straight line ``v t e(th)``. The two agree to about 1e-17 m at the switch.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["exact_arc"]

FloatArray = NDArray[np.float64]

SERIES_BELOW = 0.5
"""|omega t| (rad) below which the series is used: the closed form's cancellation then
costs at most eps / 0.5, the series' truncation (terms up to z^21) less than 1e-22."""
_TERMS = 11
_SIN_COEFFICIENTS = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(_TERMS))
_COS_COEFFICIENTS = tuple((-1.0) ** k / math.factorial(2 * k + 2) for k in range(_TERMS))


def _series(z: float) -> tuple[float, float]:
    """(sin(z) / z, (1 - cos(z)) / z) by their Taylor series (|z| <= SERIES_BELOW)."""
    s = 0.0
    c = 0.0
    power = 1.0  # z^(2k)
    for sin_k, cos_k in zip(_SIN_COEFFICIENTS, _COS_COEFFICIENTS, strict=True):
        s += sin_k * power
        c += cos_k * power * z
        power *= z * z
    return s, c


def exact_arc(
    positions: ArrayLike,
    headings_rad: ArrayLike,
    v_mps: ArrayLike,
    omega_radps: ArrayLike,
    duration_s: float,
) -> tuple[FloatArray, FloatArray]:
    """Where N unicycles with ``(v, omega)`` held for ``duration_s`` end up: positions
    (N, 2) and headings (N,) wrapped to [-pi, pi)."""
    start = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    theta = np.asarray(headings_rad, dtype=np.float64).reshape(-1)
    v = np.broadcast_to(np.asarray(v_mps, dtype=np.float64), theta.shape)
    omega = np.broadcast_to(np.asarray(omega_radps, dtype=np.float64), theta.shape)
    end = start.copy()
    t = float(duration_s)
    for k in range(len(theta)):
        th, speed, rate = float(theta[k]), float(v[k]), float(omega[k])
        z = rate * t
        if abs(z) >= SERIES_BELOW:
            dx = speed / rate * (math.sin(th + z) - math.sin(th))
            dy = speed / rate * (math.cos(th) - math.cos(th + z))
        else:
            s, c = _series(z)
            dx = speed * t * (math.cos(th) * s - math.sin(th) * c)
            dy = speed * t * (math.sin(th) * s + math.cos(th) * c)
        end[k, 0] += dx
        end[k, 1] += dy
    heading = theta + omega * t
    return end, (heading + np.pi) % (2.0 * np.pi) - np.pi
