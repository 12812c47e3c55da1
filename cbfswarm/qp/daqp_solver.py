"""daqp (dual active set) for the filters' projection QPs: exact active set, no
tolerance games; the box goes in as simple bounds."""

from __future__ import annotations

import daqp
import numpy as np
from numpy.typing import NDArray

from cbfswarm.qp.solution import QPSolution

__all__ = ["solve"]

FloatArray = NDArray[np.float64]

DAQP_PRIMAL_TOLERANCE = 1e-10
DAQP_ACTIVE = 1  # daqp's sense bits: active (at the upper bound) ...
DAQP_LOWER = 2  # ... and at the lower bound


def solve(
    target: FloatArray,
    C: FloatArray,
    upper: FloatArray,
    box: float,
    active_rows: NDArray[np.bool_] | None = None,
    active_box: NDArray[np.int8] | None = None,
) -> QPSolution:
    """Project ``target`` onto ``{x : C x <= upper, |x|_inf <= box}`` with daqp."""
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
