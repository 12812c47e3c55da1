"""QP backends for the filters' projection problems, behind one call.

Both filters solve ``minimize ||x - target||^2  s.t.  C x <= upper, |x|_inf <= box``.
One module per solver (as qpsolvers does): :mod:`~cbfswarm.qp.daqp_solver` (the
centralized filter's default: exact dual active set) and
:mod:`~cbfswarm.qp.proxsuite_solver` (configured so it does not stop early);
:func:`solve_projection` picks one by name and imports only that one, so a process
never loads a solver it does not use. :func:`~cbfswarm.qp.polish.polish` turns an
approximate solution into the exact optimum on its active set.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cbfswarm.errors import InvalidParameterError
from cbfswarm.qp.polish import polish
from cbfswarm.qp.solution import QPSolution

__all__ = ["SOLVERS", "QPSolution", "polish", "solve_projection"]

FloatArray = NDArray[np.float64]

SOLVERS = ("daqp", "proxsuite")
"""Names :func:`solve_projection` accepts."""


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
        from cbfswarm.qp import proxsuite_solver

        return proxsuite_solver.solve(target, C, upper, box, warm_start)
    if solver == "daqp":
        from cbfswarm.qp import daqp_solver

        return daqp_solver.solve(target, C, upper, box, active_rows, active_box)
    raise InvalidParameterError("solver", solver, f"must be one of {list(SOLVERS)}")
