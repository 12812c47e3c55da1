"""proxsuite configured for the filters' projection QPs.

Both filters solve ``minimize ||x - target||^2  s.t.  C x <= upper, |x|_inf <= box``.
proxsuite's defaults are not safe for these problems: on them, proxsuite 0.8.0 returned
iterates labelled SOLVED whose objective was far above the optimum, and reported
PRIMAL_INFEASIBLE on tight but feasible problems. The settings below (duality-gap check
on, tight absolute tolerances, primal infeasibility detection made strict) were chosen
against an exact active-set reference (quadprog), which the tests keep doing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import proxsuite
from numpy.typing import NDArray

__all__ = ["QPSolution", "polish", "solve_daqp", "solve_dense_qp", "solve_projection"]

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


def solve_projection(
    target: FloatArray,
    C: FloatArray,
    upper: FloatArray,
    box: float,
    solver: str = "proxsuite",
    warm_start: FloatArray | None = None,
    active_rows: NDArray[np.bool_] | None = None,
    active_box: NDArray[np.int8] | None = None,
) -> QPSolution:
    """Project ``target`` onto ``{x : C x <= upper, |x|_inf <= box}`` with ``solver``.

    Args:
        solver: ``"proxsuite"`` (dense) or ``"daqp"`` (dual active set, optional
            dependency; exact active set, fastest on these small dense problems).
        warm_start: A primal guess (proxsuite only).
        active_rows: (m,) rows guessed active, e.g. those binding at the previous
            control step (daqp only: its initial working set).
        active_box: (n,) +1 / -1 for components guessed at +box / -box, else 0 (daqp).
    """
    if solver == "proxsuite":
        return solve_dense_qp(target, C, upper, box, warm_start)
    if solver == "daqp":
        return solve_daqp(target, C, upper, box, active_rows, active_box)
    raise ValueError(f"unknown QP solver {solver!r}")


DAQP_PRIMAL_TOLERANCE = 1e-10
DAQP_ACTIVE = 1  # daqp's sense bits: active (at the upper bound) ...
DAQP_LOWER = 2  # ... and at the lower bound


def solve_daqp(
    target: FloatArray,
    C: FloatArray,
    upper: FloatArray,
    box: float,
    active_rows: NDArray[np.bool_] | None = None,
    active_box: NDArray[np.int8] | None = None,
) -> QPSolution:
    """The projection with daqp (``pip install daqp``); box rows as simple bounds."""
    import daqp  # optional: imported only when asked for

    n = len(target)
    m = len(upper)
    bupper = np.concatenate([np.full(n, box), upper])
    blower = np.concatenate([np.full(n, -box), np.full(m, -1e30)])
    sense = np.zeros(n + m, dtype=np.int32)
    if active_box is not None:
        sense[:n][active_box > 0] = DAQP_ACTIVE
        sense[:n][active_box < 0] = DAQP_ACTIVE | DAQP_LOWER
    if active_rows is not None:
        sense[n:][active_rows] = DAQP_ACTIVE
    x, _, exitflag, info = daqp.solve(
        np.eye(n),
        -np.ascontiguousarray(target),
        np.ascontiguousarray(C).reshape(m, n),
        bupper,
        blower,
        sense,
        primal_tol=DAQP_PRIMAL_TOLERANCE,
    )
    lam = np.asarray(info["lam"])
    # daqp's multipliers are signed (negative on lower bounds); report row multipliers
    # first, then the box, as proxsuite does.
    z = np.concatenate([np.maximum(lam[n:], 0.0), lam[:n]])
    if exitflag == 1:
        name = "solved"
    elif exitflag == -1:
        name = "infeasible"
    else:
        name = f"daqp_exitflag_{exitflag}"
    return QPSolution(x=np.asarray(x), z=z, status=name, iterations=int(info["iterations"]))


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
        np.full(n, -min(box, 1e20)),
        np.full(n, min(box, 1e20)),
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
    iterations = int(qp.results.info.iter)
    if name == "infeasible" and 0.0 < box < math.inf and np.all(upper >= 0.0):
        # x = 0 is feasible, so the verdict is wrong. proxsuite 0.8.0 gives it on some
        # centralized states (circle swap, 64 robots) with its native box; the same QP
        # with the box written as ordinary rows solves. Row multipliers come first in
        # z either way, which is all `polish` reads.
        eye = np.eye(n)
        retry = solve_dense_qp(
            target,
            np.vstack([C.reshape(m, n), eye, -eye]),
            np.concatenate([upper, np.full(2 * n, box)]),
            math.inf,
            warm_start,
        )
        return QPSolution(retry.x, retry.z, retry.status, iterations + retry.iterations)
    return QPSolution(
        x=np.array(qp.results.x),
        z=np.array(qp.results.z),
        status=name,
        iterations=iterations,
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
