"""Exact optimum on the active set an approximate QP solution reveals."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["polish"]

FloatArray = NDArray[np.float64]

POLISH_ACTIVE_TOLERANCE = 1e-7
POLISH_FEASIBILITY = 1e-12


def polish(
    target: FloatArray, C: FloatArray, upper: FloatArray, box: float, x: FloatArray, z: FloatArray
) -> FloatArray | None:
    """Exact optimum on the active set that proxsuite's approximate solution reveals.

    proxsuite meets the rows only to its tolerance (1e-9 here), and a pair held at Ds
    would creep inside Ds by that much every step. Guessing the active set from the
    approximate solution (rows with positive multiplier or no slack, components at the
    box) and solving the equality-constrained projection on it gives the optimum to
    rounding. The result is returned only if it satisfies every row and the box to
    1e-12 (relative) and its row multipliers are non-negative; else ``None``.
    """
    slack = upper - C @ x
    scale = 1.0 + np.abs(upper)
    rows = np.flatnonzero(
        (z[: len(upper)] > POLISH_ACTIVE_TOLERANCE) | (slack <= POLISH_ACTIVE_TOLERANCE * scale)
    )
    fixed = np.abs(x) >= box * (1.0 - POLISH_ACTIVE_TOLERANCE)
    free = ~fixed
    result = target.copy()
    result[fixed] = np.sign(x[fixed]) * box
    if len(rows):
        M = C[np.ix_(rows, np.flatnonzero(free))]
        rhs = upper[rows] - C[np.ix_(rows, np.flatnonzero(fixed))] @ result[fixed]
        gram = M @ M.T
        residual = M @ target[free] - rhs
        try:
            # A direct solve is ~15x faster than lstsq; rank-deficient active sets
            # (dependent rows) fall back to the least-squares multipliers.
            multipliers = np.linalg.solve(gram, residual)
            if not np.all(np.isfinite(multipliers)):
                raise np.linalg.LinAlgError
        except np.linalg.LinAlgError:
            multipliers, *_ = np.linalg.lstsq(gram, residual, rcond=None)
        if np.any(multipliers < -1e-9):
            return None
        result[free] = target[free] - M.T @ multipliers
    if np.any(C @ result - upper > POLISH_FEASIBILITY * scale) or np.any(
        np.abs(result) > box * (1 + 1e-15)
    ):
        return None
    return result
