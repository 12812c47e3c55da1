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

import numpy as np
import proxsuite
from numpy.typing import NDArray

from cbfswarm.qp.solution import QPSolution

__all__ = ["configure", "solve"]

FloatArray = NDArray[np.float64]

EPS_ABS = 1e-9
EPS_DUALITY_GAP_ABS = 1e-9
EPS_PRIMAL_INFEASIBLE = 1e-14
MAX_ITERATIONS = 10_000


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


def solve(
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
        retry = solve(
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
