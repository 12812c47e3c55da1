"""Compiled (numba) kernels of the decentralized filter, with the same results as numpy.

Two entry points, both single-threaded (the machines this runs on are shared):

* :func:`project_batch` / :func:`project_single`: the exact 2-D projection of
  :mod:`cbfswarm.agent.qp2d`, one scalar loop per robot instead of padded numpy
  temporaries. Same candidates (the vertex search first tries, per violated line, the
  one vertex that can be optimal), same order and tolerances, so the same optimum: bit
  for bit on 200,000 random polygons and along a 64-robot circle swap.
* :func:`local_step`: a whole in-process step of the decentralized filter for N robots:
  neighbour search on a uniform grid (cell list, O(N) for bounded density), half rows,
  exact pruning of rows that cannot bind, and the projection, in one call.

numba is optional: :data:`AVAILABLE` says whether it is installed. Without it the
callers keep their numpy paths (and these functions still run, as slow Python);
:func:`use_by_default` says which path a filter takes when not told (the environment
variable ``CBFSWARM_KERNELS`` overrides it, so CI can run the numpy path). numba
is imported and the kernels compiled on the first call; compiled code is cached on
disk (``cache=True``), so only the first run on a machine compiles (about 1-4 s), and a
later process's first call costs about 0.4 s (numba's import and the cache load).
"""

from __future__ import annotations

import importlib.util
import math
import os

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent._jit import Kernels
from cbfswarm.cbf import BARRIER_ROUNDING_M2
from cbfswarm.cbf import limit_reach as cbf_limit_reach
from cbfswarm.cbf import pair_bound as cbf_pair_bound
from cbfswarm.errors import ConfigError

# numba is imported (and the kernels compiled, or loaded from the on-disk cache) on the
# first call, not at import: a process that never filters in batch, or an agent before
# its first tick, does not pay numba's ~0.3 s import.
AVAILABLE = importlib.util.find_spec("numba") is not None

__all__ = [
    "AGREEMENT_MPS",
    "AVAILABLE",
    "ENV_VAR",
    "FEASIBILITY_TOLERANCE",
    "PARALLEL_TOLERANCE",
    "limit_reach",
    "local_step",
    "pair_bound",
    "project_batch",
    "project_rows",
    "project_rows_into",
    "project_single",
    "use_by_default",
]

FloatArray = NDArray[np.float64]

# The tolerances of the exact projection, shared by both paths (cbfswarm.agent.qp2d
# reads them from here) and by the tests that compare the paths. They live in this file
# because numba freezes a global into the compiled code and invalidates its on-disk
# cache only when the file of the kernel changes: a constant imported from elsewhere
# could be edited without the cached kernels noticing. (The barrier rounding of
# cbfswarm.cbf is passed to the kernel as an argument for the same reason.)
FEASIBILITY_TOLERANCE = 1e-12
"""Relative tolerance on a row, scaled by 1 + |b| + ||a|| * ||û|| (dimensionless)."""
PARALLEL_TOLERANCE = 1e-12
"""Two rows are parallel when |det| <= this * ||a_1|| * ||a_2|| (dimensionless)."""
PARALLEL_TOLERANCE_SQ = PARALLEL_TOLERANCE * PARALLEL_TOLERANCE
AGREEMENT_MPS = 1e-12
"""The compiled and numpy paths agree to this on every solution (absolute, m/s): they
take the same candidates in the same order with the same tolerances."""

ENV_VAR = "CBFSWARM_KERNELS"
"""Environment variable choosing the default path: ``numpy``, ``compiled`` or ``auto``."""


def use_by_default() -> bool:
    """Whether a filter not told otherwise (``compiled=None``) uses these kernels.

    ``CBFSWARM_KERNELS=numpy``: never (the numpy fallback, e.g. for CI to test it);
    ``compiled``: always (a ConfigError if numba is not installed); unset, empty or
    ``auto``: whenever numba is installed (:data:`AVAILABLE`). Read at each call, so a
    test can set it for one filter.
    """
    choice = os.environ.get(ENV_VAR, "").strip().lower()
    if choice in ("", "auto"):
        return AVAILABLE
    if choice == "numpy":
        return False
    if choice == "compiled":
        if not AVAILABLE:
            raise ConfigError(f"{ENV_VAR}=compiled, but numba is not installed")
        return True
    raise ConfigError(f"{ENV_VAR} must be 'numpy', 'compiled' or 'auto', not {choice!r}")


BOX_NORMALS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
"""The box's rows in the order every solver appends them (+x, -x, +y, -y)."""


KERNELS = Kernels(globals())
"""This module's kernels (compiled together on first use)."""
_jit = KERNELS  # the decorator

# The pair-row formulas, written once in cbfswarm.cbf (numpy rows) and compiled here.
pair_bound = _jit.adopt(cbf_pair_bound)
limit_reach = _jit.adopt(cbf_limit_reach)


def _compile() -> None:
    KERNELS.compile()


@_jit
def _satisfies(px, py, A, b, tol, order, m):
    """Whether (px, py) meets every row to its tolerance (rows checked in ``order``)."""
    for s in range(m):
        r = order[s]
        if A[r, 0] * px + A[r, 1] * py - b[r] > tol[r]:
            return False
    return True


@_jit
def project_rows_into(tx, ty, A, b, m, nsq, tol, res0, active, order):
    """Project (tx, ty) onto {u : A[r] u <= b[r], r < m}; writes ``active[:m]``.

    Mirrors ``qp2d._solve_chunk``: edge candidates (projection onto each violated row's
    line, in row order), then vertices (violated row x every row), closest feasible
    wins (first one on ties). Two shortcuts leave the result unchanged: a candidate no
    closer than the best so far is not checked, and rows violated at the target are
    checked first (a candidate usually fails on one of them). ``nsq``, ``tol``,
    ``res0``, ``order`` are scratch of length >= m. Returns (ux, uy, feasible).
    """
    tnorm = math.sqrt(tx * tx + ty * ty)
    violated = 0
    for r in range(m):
        a0 = A[r, 0]
        a1 = A[r, 1]
        n2 = a0 * a0 + a1 * a1
        nsq[r] = n2
        tol[r] = FEASIBILITY_TOLERANCE * (1.0 + abs(b[r]) + math.sqrt(n2) * tnorm)
        res0[r] = a0 * tx + a1 * ty - b[r]
        if n2 > 0.0 and res0[r] > tol[r]:
            order[violated] = r
            violated += 1
    ux = tx
    uy = ty
    feasible = True
    if violated:
        rest = violated
        for r in range(m):
            if not (nsq[r] > 0.0 and res0[r] > tol[r]):
                order[rest] = r
                rest += 1
        best = math.inf
        for s in range(violated):
            i = order[s]
            step = res0[i] / nsq[i]
            px = tx - step * A[i, 0]
            py = ty - step * A[i, 1]
            gx = px - tx
            gy = py - ty
            d = gx * gx + gy * gy
            if d < best and _satisfies(px, py, A, b, tol, order, m):
                best = d
                ux = px
                uy = py
        if best == math.inf:
            # The optimum is a vertex on a violated row's line (see qp2d), at an end of
            # that line's feasible segment: the end nearest the edge point. So per
            # violated line only the row bounding that end is a candidate partner; the
            # vertex is then computed as qp2d computes it. If no such vertex passes
            # (rounding at a tolerance), every pair is tried as qp2d does.
            for s in range(violated):
                i = order[s]
                a1x = A[i, 0]
                a1y = A[i, 1]
                step = res0[i] / nsq[i]
                ex = tx - step * a1x
                ey = ty - step * a1y
                lo = -math.inf
                hi = math.inf
                below = -1
                above = -1
                for j in range(m):
                    if not nsq[j] > 0.0:
                        continue
                    det = a1x * A[j, 1] - a1y * A[j, 0]
                    if not det * det > PARALLEL_TOLERANCE_SQ * (nsq[i] * nsq[j]):
                        continue
                    along = (b[j] - (A[j, 0] * ex + A[j, 1] * ey)) / det
                    if det > 0.0:
                        if along < hi:
                            hi = along
                            above = j
                    elif along > lo:
                        lo = along
                        below = j
                if lo > 0.0:
                    j = below
                elif hi < 0.0:
                    j = above
                else:
                    continue
                a2x = A[j, 0]
                a2y = A[j, 1]
                det = a1x * a2y - a1y * a2x
                px = (b[i] * a2y - b[j] * a1y) / det
                py = (a1x * b[j] - a2x * b[i]) / det
                gx = px - tx
                gy = py - ty
                d = gx * gx + gy * gy
                if d < best and _satisfies(px, py, A, b, tol, order, m):
                    best = d
                    ux = px
                    uy = py
        if best == math.inf:
            for s in range(violated):
                i = order[s]
                a1x = A[i, 0]
                a1y = A[i, 1]
                b1 = b[i]
                for j in range(m):
                    if not nsq[j] > 0.0:
                        continue
                    a2x = A[j, 0]
                    a2y = A[j, 1]
                    det = a1x * a2y - a1y * a2x
                    # |det| > tol * sqrt(n_i n_j), squared (no square root per pair).
                    if not det * det > PARALLEL_TOLERANCE_SQ * (nsq[i] * nsq[j]):
                        continue
                    b2 = b[j]
                    px = (b1 * a2y - b2 * a1y) / det
                    py = (a1x * b2 - a2x * b1) / det
                    gx = px - tx
                    gy = py - ty
                    d = gx * gx + gy * gy
                    if d < best and _satisfies(px, py, A, b, tol, order, m):
                        best = d
                        ux = px
                        uy = py
        if best == math.inf:
            feasible = False
            ux = 0.0
            uy = 0.0
    for r in range(m):
        active[r] = feasible and nsq[r] > 0.0 and abs(A[r, 0] * ux + A[r, 1] * uy - b[r]) <= tol[r]
    return ux, uy, feasible


@_jit
def _project_batch(target, A, b, used):
    """Batched exact projection: same contract as ``qp2d.project_onto_polygons``."""
    count = A.shape[0]
    rows = A.shape[1]
    solution = np.zeros((count, 2))
    feasible = np.zeros(count, dtype=np.bool_)
    active = np.zeros((count, rows), dtype=np.bool_)
    rows_A = np.empty((rows, 2))
    rows_b = np.empty(rows)
    index = np.empty(rows, dtype=np.int64)
    nsq = np.empty(rows)
    tol = np.empty(rows)
    res0 = np.empty(rows)
    act = np.empty(rows, dtype=np.bool_)
    order = np.empty(rows, dtype=np.int64)
    for k in range(count):
        m = 0
        for r in range(rows):
            if used[k, r]:
                rows_A[m, 0] = A[k, r, 0]
                rows_A[m, 1] = A[k, r, 1]
                rows_b[m] = b[k, r]
                index[m] = r
                m += 1
        ux, uy, ok = project_rows_into(
            target[k, 0], target[k, 1], rows_A, rows_b, m, nsq, tol, res0, act, order
        )
        solution[k, 0] = ux
        solution[k, 1] = uy
        feasible[k] = ok
        for r in range(m):
            active[k, index[r]] = act[r]
    return solution, feasible, active


@_jit
def _project_single(target, A, b):
    """One robot's projection: target (2,), A (m, 2), b (m,) -> (solution, feasible, active)."""
    m = len(b)
    nsq = np.empty(m)
    tol = np.empty(m)
    res0 = np.empty(m)
    active = np.zeros(m, dtype=np.bool_)
    order = np.empty(m, dtype=np.int64)
    ux, uy, ok = project_rows_into(target[0], target[1], A, b, m, nsq, tol, res0, active, order)
    solution = np.empty(2)
    solution[0] = ux
    solution[1] = uy
    return solution, ok, active


@_jit
def _local_step(
    positions,
    desired,
    share_of,
    safety_distance,
    gamma,
    max_speed,
    cubic,
    radius,
    limit_normals,
    limit_bounds,
    disc,
    rounding,
):
    """One decentralized step for N robots (``LocalFilter.filter_batch``'s exact path).

    Robot i keeps, for every j with ||x_i - x_j||^2 <= radius^2, the half row
    ``-2 (x_i - x_j)ᵀ u_i <= share_of[j] * gamma * kappa(h_ij)`` unless it cannot bind
    under the speed limit (``bound >= reach``: ``alpha * ||2 d||_1`` for the box,
    ``alpha * ||2 d||`` for the disc), plus the limit's rows, and projects
    ``desired[i]`` onto them. Rows are taken in the order ``filter_batch``'s numpy
    path builds them (j > i ascending, then j < i ascending).

    Args:
        radius: Search radius (m), finite; the caller passes the sensing radius or, if
            that is infinite, a radius beyond which no row can bind.
        limit_normals, limit_bounds: The speed limit's rows (:meth:`SpeedLimit.rows`).
        disc: Whether the limit is the disc (its reach is ``alpha ||n||``).
        rounding: Barrier values in (-rounding, 0) read as 0 (m^2):
            :data:`cbfswarm.cbf.BARRIER_ROUNDING_M2`, as the numpy path's rows use.

    Returns:
        (velocities (N, 2), feasible (N,), rows (N,), active_rows (N,)); velocities
        are zero where infeasible.
    """
    count = positions.shape[0]
    velocities = np.zeros((count, 2))
    feasible = np.ones(count, dtype=np.bool_)
    rows_out = np.zeros(count, dtype=np.int64)
    active_out = np.zeros(count, dtype=np.int64)
    if count == 0:
        return velocities, feasible, rows_out, active_out
    radius_sq = radius * radius

    # Uniform grid with cells at least `radius` wide: neighbours lie in the 3 x 3 block.
    xmin = positions[0, 0]
    xmax = xmin
    ymin = positions[0, 1]
    ymax = ymin
    for i in range(count):
        xmin = min(xmin, positions[i, 0])
        xmax = max(xmax, positions[i, 0])
        ymin = min(ymin, positions[i, 1])
        ymax = max(ymax, positions[i, 1])
    cell = radius
    # Cap the grid at about 4 cells per robot (sparse swarms): larger cells stay exact.
    cell = max(cell, math.sqrt((xmax - xmin) * (ymax - ymin) / (4.0 * count)))
    cell = max(cell, (xmax - xmin) / (4.0 * count + 1.0), (ymax - ymin) / (4.0 * count + 1.0))
    if cell <= 0.0:
        cell = 1.0
    nx = int((xmax - xmin) / cell) + 1
    ny = int((ymax - ymin) / cell) + 1
    cell_of = np.empty(count, dtype=np.int64)
    cx = np.empty(count, dtype=np.int64)
    cy = np.empty(count, dtype=np.int64)
    for i in range(count):
        ix = min(int((positions[i, 0] - xmin) / cell), nx - 1)
        iy = min(int((positions[i, 1] - ymin) / cell), ny - 1)
        cx[i] = ix
        cy[i] = iy
        cell_of[i] = ix * ny + iy
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for i in range(count):
        start[cell_of[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    members = np.empty(count, dtype=np.int64)
    for i in range(count):  # robots in index order within each cell
        members[fill[cell_of[i]]] = i
        fill[cell_of[i]] += 1
    sorted_x = np.empty(count)  # positions in cell order, read contiguously below
    sorted_y = np.empty(count)
    for s in range(count):
        sorted_x[s] = positions[members[s], 0]
        sorted_y[s] = positions[members[s], 1]

    n_limit = limit_bounds.shape[0]
    capacity = 64
    cand = np.empty(capacity, dtype=np.int64)
    key = np.empty(capacity, dtype=np.int64)
    A = np.empty((capacity + n_limit, 2))
    b = np.empty(capacity + n_limit)
    nsq = np.empty(capacity + n_limit)
    tol = np.empty(capacity + n_limit)
    res0 = np.empty(capacity + n_limit)
    act = np.empty(capacity + n_limit, dtype=np.bool_)
    order = np.empty(capacity + n_limit, dtype=np.int64)
    for i in range(count):
        xi = positions[i, 0]
        yi = positions[i, 1]
        found = 0
        for gx in range(max(cx[i] - 1, 0), min(cx[i] + 2, nx)):
            for gy in range(max(cy[i] - 1, 0), min(cy[i] + 2, ny)):
                c = gx * ny + gy
                for s in range(start[c], start[c + 1]):
                    # d = x_i - x_j; its negation (the pair list's sign for i > j) is
                    # exact in floating point, so the rows below are bit-for-bit
                    # those of the numpy path.
                    dx = xi - sorted_x[s]
                    dy = yi - sorted_y[s]
                    if dx * dx + dy * dy > radius_sq:
                        continue
                    j = members[s]
                    if j == i:
                        continue
                    if found == capacity:
                        capacity *= 2
                        grown = np.empty(capacity, dtype=np.int64)
                        grown[:found] = cand[:found]
                        cand = grown
                        key = np.empty(capacity, dtype=np.int64)
                        A = np.empty((capacity + n_limit, 2))
                        b = np.empty(capacity + n_limit)
                        nsq = np.empty(capacity + n_limit)
                        tol = np.empty(capacity + n_limit)
                        res0 = np.empty(capacity + n_limit)
                        act = np.empty(capacity + n_limit, dtype=np.bool_)
                        order = np.empty(capacity + n_limit, dtype=np.int64)
                    cand[found] = j
                    found += 1
        # Order: j > i ascending, then j < i ascending (insertion sort, k is small).
        for s in range(found):
            key[s] = cand[s] if cand[s] > i else cand[s] + count
        for s in range(1, found):
            kv = key[s]
            cv = cand[s]
            t = s - 1
            while t >= 0 and key[t] > kv:
                key[t + 1] = key[t]
                cand[t + 1] = cand[t]
                t -= 1
            key[t + 1] = kv
            cand[t + 1] = cv
        m = 0
        for s in range(found):
            j = cand[s]
            dx = xi - positions[j, 0]
            dy = yi - positions[j, 1]
            bound = share_of[j] * pair_bound(dx, dy, safety_distance, gamma, cubic, rounding)
            nx2 = 2.0 * dx
            ny2 = 2.0 * dy
            reach = limit_reach(nx2, ny2, max_speed, disc)
            if not bound < reach:
                continue
            A[m, 0] = -nx2  # row normal -2 (x_i - x_j)
            A[m, 1] = -ny2
            b[m] = bound
            m += 1
        rows_out[i] = m
        for r in range(n_limit):
            A[m + r, 0] = limit_normals[r, 0]
            A[m + r, 1] = limit_normals[r, 1]
            b[m + r] = limit_bounds[r]
        ux, uy, ok = project_rows_into(
            desired[i, 0], desired[i, 1], A, b, m + n_limit, nsq, tol, res0, act, order
        )
        velocities[i, 0] = ux
        velocities[i, 1] = uy
        feasible[i] = ok
        n_active = 0
        for r in range(m):
            if act[r]:
                n_active += 1
        active_out[i] = n_active
    return velocities, feasible, rows_out, active_out


def project_rows(
    target_x: float, target_y: float, A: FloatArray, b: FloatArray
) -> tuple[float, float, bool, NDArray[np.bool_]]:
    """The exact projection of one target onto ``A u <= b`` (the rows in order, e.g. a
    robot's rows then its speed limit): ``(u_x, u_y, feasible, active)``. Compiled when
    this module's kernels are (in-process runs), plain Python otherwise (an agent
    process, which does not load numba): the same arithmetic either way."""
    m = len(b)
    active = np.empty(m, dtype=np.bool_)
    ux, uy, ok = project_rows_into(
        target_x,
        target_y,
        np.ascontiguousarray(A, dtype=np.float64),
        np.ascontiguousarray(b, dtype=np.float64),
        m,
        np.empty(m),
        np.empty(m),
        np.empty(m),
        active,
        np.empty(m, dtype=np.int64),
    )
    return ux, uy, ok, active


def project_batch(
    target: FloatArray, A: FloatArray, b: FloatArray, used: NDArray[np.bool_]
) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.bool_]]:
    """Compiled :func:`_project_batch` (same contract as ``qp2d.project_onto_polygons``)."""
    _compile()
    return _project_batch(target, A, b, used)


def project_single(
    target: FloatArray, A: FloatArray, b: FloatArray
) -> tuple[FloatArray, bool, NDArray[np.bool_]]:
    """Compiled :func:`_project_single`: one robot's (solution, feasible, active)."""
    _compile()
    return _project_single(target, A, b)


def local_step(
    positions: FloatArray,
    desired: FloatArray,
    share_of: FloatArray,
    safety_distance: float,
    gamma: float,
    max_speed: float,
    cubic: bool,
    radius: float,
    limit_normals: FloatArray | None = None,
    limit_bounds: FloatArray | None = None,
    disc: bool = False,
) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.int64], NDArray[np.int64]]:
    """Compiled :func:`_local_step`: a whole decentralized step for N robots (default
    limit: the box of half-width ``max_speed``)."""
    _compile()
    if limit_normals is None or limit_bounds is None:
        limit_normals = BOX_NORMALS
        limit_bounds = np.full(4, max_speed)
    return _local_step(
        positions,
        desired,
        share_of,
        safety_distance,
        gamma,
        max_speed,
        cubic,
        radius,
        np.ascontiguousarray(limit_normals, dtype=np.float64),
        np.ascontiguousarray(limit_bounds, dtype=np.float64),
        bool(disc),
        BARRIER_ROUNDING_M2,
    )
