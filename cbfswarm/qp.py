"""proxsuite configured for the filters' projection QPs.

Both filters solve ``minimize ||x - target||^2  s.t.  C x <= upper, |x|_inf <= box``.
proxsuite's defaults are not safe for these problems: on them, proxsuite 0.8.0 returned
iterates labelled SOLVED whose objective was far above the optimum, and reported
PRIMAL_INFEASIBLE on tight but feasible problems. The settings below (duality-gap check
on, tight absolute tolerances, primal infeasibility detection made strict) were chosen
against an exact active-set reference (quadprog), which the tests keep doing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import proxsuite
from numpy.typing import NDArray

__all__ = ["QPSolution", "polish", "solve_dense_qp"]

FloatArray = NDArray[np.float64]

EPS_ABS = 1e-9
EPS_DUALITY_GAP_ABS = 1e-9
EPS_PRIMAL_INFEASIBLE = 1e-14
MAX_ITERATIONS = 10_000


@dataclass(frozen=True)
class QPSolution:
    """Outcome of one QP solve.

    Attributes:
        x: Primal solution (meaningful only when ``status == "solved"``).
        z: Multipliers of the ``C x <= upper`` rows, then of the box.
        status: ``"solved"``, ``"infeasible"`` or the solver's own failure name.
        iterations: Solver iterations.
    """

    x: FloatArray
    z: FloatArray
    status: str
    iterations: int


def configure(settings: proxsuite.proxqp.Settings) -> None:
    """Apply the project's proxsuite settings (see the module docstring for why)."""
    settings.eps_abs = EPS_ABS
    settings.eps_rel = 0.0
    settings.check_duality_gap = True
    settings.eps_duality_gap_abs = EPS_DUALITY_GAP_ABS
    settings.eps_duality_gap_rel = 0.0
    settings.eps_primal_inf = EPS_PRIMAL_INFEASIBLE
    settings.max_iter = MAX_ITERATIONS
    settings.verbose = False


def solve_dense_qp(
    target: FloatArray,
    C: FloatArray,
    upper: FloatArray,
    box: float,
    warm_start: FloatArray | None = None,
) -> QPSolution:
    """Project ``target`` onto ``{x : C x <= upper, |x|_inf <= box}`` with proxsuite."""
    n = len(target)
    m = len(upper)
    qp = proxsuite.proxqp.dense.QP(n, 0, m, True)
    configure(qp.settings)
    if warm_start is not None:
        qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
    lower = np.full(m, -1e20)
    qp.init(
        2.0 * np.eye(n),
        -2.0 * target,
        None,
        None,
        C if m else None,
        lower if m else None,
        upper if m else None,
        np.full(n, -box),
        np.full(n, box),
    )
    if warm_start is not None:
        qp.solve(warm_start, None, None)
    else:
        qp.solve()
    status = qp.results.info.status
    if status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
        name = "solved"
    elif status == proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE:
        name = "infeasible"
    else:
        name = str(status).rsplit(".", 1)[-1].lower()
    return QPSolution(
        x=np.array(qp.results.x),
        z=np.array(qp.results.z),
        status=name,
        iterations=int(qp.results.info.iter),
    )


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
        multipliers, *_ = np.linalg.lstsq(M @ M.T, M @ target[free] - rhs, rcond=None)
        if np.any(multipliers < -1e-9):
            return None
        result[free] = target[free] - M.T @ multipliers
    if np.any(C @ result - upper > POLISH_FEASIBILITY * scale) or np.any(
        np.abs(result) > box * (1 + 1e-15)
    ):
        return None
    return result
