"""Exact solver for the decentralized filter's 2-variable QP, batched over robots.

Each robot's problem is the Euclidean projection of its desired velocity û onto a convex
polygon {u : A u <= b} (its half rows plus the 4 box rows):

    minimize ||u - û||^2  subject to  A u <= b.

In 2-D the optimum has at most two linearly independent active rows, so it is one of:
û itself (if feasible), the projection of û onto the line of a row that û violates, or a
vertex where two row lines cross. The solver enumerates all of them and keeps the
closest feasible one, which is the optimum exactly (no iterations, no tolerance on
optimality, only on feasibility). Enumeration is O(m^3) per robot for m rows; m stays
small because rows that cannot bind are pruned first.

Two implementations give the same results: a compiled scalar loop per robot
(:mod:`cbfswarm.agent._kernels`, used when numba is installed) and the numpy one below,
vectorized over robots (the fallback, and the reference the tests compare it with).
Both read their tolerances from :mod:`cbfswarm.agent._kernels`; the environment variable
``CBFSWARM_KERNELS`` chooses the default path (:func:`cbfswarm.agent._kernels.use_by_default`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent import _kernels

__all__ = ["Projection2D", "project_onto_polygons"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

FEASIBILITY_TOLERANCE = _kernels.FEASIBILITY_TOLERANCE
"""Relative tolerance on a row, scaled by 1 + |b| + ||a|| * ||û|| (dimensionless)."""
PARALLEL_TOLERANCE = _kernels.PARALLEL_TOLERANCE
"""Rows with |det| <= this * ||a_1|| * ||a_2|| are parallel (no vertex)."""

_CHUNK = 1024  # robots per vectorized pass: bounds the (B, candidates, rows) temporaries


@dataclass(frozen=True)
class Projection2D:
    """Result of :func:`project_onto_polygons` for B problems.

    Attributes:
        solution: (B, 2) optimal velocity; zero where infeasible (m/s).
        feasible: (B,) whether the polygon was non-empty.
        active: (B, m) rows that hold with equality at the solution.
    """

    solution: FloatArray
    feasible: BoolArray
    active: BoolArray


def project_onto_polygons(
    target: FloatArray,
    A: FloatArray,
    b: FloatArray,
    used: BoolArray | None = None,
    compiled: bool | None = None,
) -> Projection2D:
    """Project each ``target[k]`` onto ``{u : A[k] u <= b[k]}`` exactly.

    Args:
        target: (B, 2) points to project (the desired velocities).
        A: (B, m, 2) row normals.
        b: (B, m) right-hand sides.
        used: (B, m) mask of rows that take part; unused rows are ignored (padding).
        compiled: Use the compiled kernel (``None``: as
            :func:`cbfswarm.agent._kernels.use_by_default` says: when numba is installed,
            unless ``CBFSWARM_KERNELS=numpy``).

    Returns:
        The projections, feasibility flags and active-row masks.
    """
    count, rows = b.shape
    if used is None:
        used = np.ones((count, rows), dtype=bool)
    if _kernels.use_by_default() if compiled is None else compiled:
        solution, feasible, active = _kernels.project_batch(
            np.ascontiguousarray(target, dtype=np.float64),
            np.ascontiguousarray(A, dtype=np.float64),
            np.ascontiguousarray(b, dtype=np.float64),
            np.ascontiguousarray(used, dtype=np.bool_),
        )
        return Projection2D(solution, feasible, active)
    solution = np.zeros((count, 2))
    feasible = np.zeros(count, dtype=bool)
    active = np.zeros((count, rows), dtype=bool)
    for start in range(0, count, _CHUNK):
        stop = min(start + _CHUNK, count)
        part = _solve_chunk(target[start:stop], A[start:stop], b[start:stop], used[start:stop])
        solution[start:stop], feasible[start:stop], active[start:stop] = part
    return Projection2D(solution, feasible, active)


def _solve_chunk(
    target: FloatArray, A: FloatArray, b: FloatArray, used: BoolArray
) -> tuple[FloatArray, BoolArray, BoolArray]:
    count = len(b)
    # Unused rows become 0ᵀu <= 1: always satisfied, never a candidate line.
    A = np.where(used[..., None], A, 0.0)
    b = np.where(used, b, 1.0)
    norm_sq = A[..., 0] ** 2 + A[..., 1] ** 2
    line = used & (norm_sq > 0.0)
    scale = 1.0 + np.abs(b) + np.sqrt(norm_sq) * np.linalg.norm(target, axis=1)[:, None]
    tolerance = FEASIBILITY_TOLERANCE * scale

    residual_at_target = A[..., 0] * target[:, None, 0] + A[..., 1] * target[:, None, 1] - b
    violated = line & (residual_at_target > tolerance)
    solution = target.copy()
    feasible = np.ones(count, dtype=bool)
    todo = np.flatnonzero(violated.any(axis=1))
    if len(todo):
        solution[todo], feasible[todo] = _project(
            target[todo],
            A[todo],
            b[todo],
            line[todo],
            norm_sq[todo],
            residual_at_target[todo],
            violated[todo],
            tolerance[todo],
        )
    final_residual = A[..., 0] * solution[:, None, 0] + A[..., 1] * solution[:, None, 1] - b
    active = feasible[:, None] & line & (np.abs(final_residual) <= tolerance)
    return solution, feasible, active


def _project(
    target: FloatArray,
    A: FloatArray,
    b: FloatArray,
    line: BoolArray,
    norm_sq: FloatArray,
    residual_at_target: FloatArray,
    violated: BoolArray,
    tolerance: FloatArray,
) -> tuple[FloatArray, BoolArray]:
    """Projection for robots whose target violates at least one row."""
    count, rows = b.shape
    index = np.arange(count)[:, None]
    order = np.argsort(~violated, axis=1, kind="stable")
    width = int(violated.sum(axis=1).max())
    lead = order[:, :width]
    lead_ok = violated[index, lead]
    A_lead = A[index, lead]
    A_t = A.transpose(0, 2, 1)

    # Edge candidates: projections of the target onto each violated row's line. The
    # projection onto one half-plane, if it lies in the polygon, is the projection onto
    # the polygon (the polygon is a subset of the half-plane), so it is the optimum.
    step = residual_at_target[index, lead] / np.where(lead_ok, norm_sq[index, lead], 1.0)
    edge_points = target[:, None, :] - step[..., None] * A_lead
    solution, feasible = _closest_feasible(target, edge_points, lead_ok, A_t, b, tolerance)

    rest = np.flatnonzero(~feasible)
    if len(rest):
        # At a vertex optimum with multipliers l_i, l_j >= 0 (not both zero),
        # l_i r_i + l_j r_j = ||l_i a_i + l_j a_j||^2 > 0 for the residuals r at the
        # target, so one of the two rows is violated there: pair violated rows with all.
        a1 = A_lead[rest][:, :, None, :]
        a2 = A[rest][:, None, :, :]
        det = a1[..., 0] * a2[..., 1] - a1[..., 1] * a2[..., 0]
        pair_ok = lead_ok[rest][:, :, None] & line[rest][:, None, :]
        pair_scale = np.sqrt(norm_sq[index, lead][rest][:, :, None] * norm_sq[rest][:, None, :])
        pair_ok &= np.abs(det) > PARALLEL_TOLERANCE * pair_scale
        safe_det = np.where(pair_ok, det, 1.0)
        b1 = b[index, lead][rest][:, :, None]
        b2 = b[rest][:, None, :]
        vertex_x = (b1 * a2[..., 1] - b2 * a1[..., 1]) / safe_det
        vertex_y = (a1[..., 0] * b2 - a2[..., 0] * b1) / safe_det
        vertices = np.stack([vertex_x, vertex_y], axis=-1).reshape(len(rest), width * rows, 2)
        solution[rest], feasible[rest] = _closest_feasible(
            target[rest],
            vertices,
            pair_ok.reshape(len(rest), width * rows),
            A_t[rest],
            b[rest],
            tolerance[rest],
        )
    return solution, feasible


def _closest_feasible(
    target: FloatArray,
    candidates: FloatArray,
    valid: BoolArray,
    A_t: FloatArray,
    b: FloatArray,
    tolerance: FloatArray,
) -> tuple[FloatArray, BoolArray]:
    """Closest valid candidate satisfying every row, per robot (zero if none)."""
    count = len(target)
    residual = np.matmul(candidates, A_t) - b[:, None, :]
    ok = valid & np.all(residual <= tolerance[:, None, :], axis=2)
    gap = candidates - target[:, None, :]
    distance = np.where(ok, gap[..., 0] ** 2 + gap[..., 1] ** 2, np.inf)
    best = np.argmin(distance, axis=1)
    feasible = np.isfinite(distance[np.arange(count), best])
    solution = np.where(feasible[:, None], candidates[np.arange(count), best], 0.0)
    return solution, feasible
