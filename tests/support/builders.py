"""Shared problem builders and exact reference solvers for the filter tests."""

from __future__ import annotations

import numpy as np
import quadprog
from numpy.typing import NDArray

from cbfswarm.cbf import FilterParams

FloatArray = NDArray[np.float64]

SAFETY_DISTANCE_M = 0.17
MAX_SPEED_MPS = 0.2
QUADPROG_AGREEMENT_MPS = 1e-8
"""The exact filters (either path) agree with the quadprog references below to this (m/s);
the two paths agree with each other far closer (:data:`cbfswarm.agent._kernels.AGREEMENT_MPS`)."""


def random_swarm(
    rng: np.random.Generator,
    count: int,
    safety_distance_m: float = SAFETY_DISTANCE_M,
    density: float = 0.5,
) -> FloatArray:
    """``count`` positions (m) pairwise farther apart than Ds, packed so rows bind.

    ``density`` is the share of the arena covered by safety discs; higher packs tighter.
    """
    side = np.sqrt(count * np.pi * (safety_distance_m / 2.0) ** 2 / density) + safety_distance_m
    points: list[FloatArray] = []
    while len(points) < count:
        candidate = rng.uniform(-side / 2.0, side / 2.0, size=2)
        if all(np.linalg.norm(candidate - p) > safety_distance_m * 1.0001 for p in points):
            points.append(candidate)
    return np.array(points)


def random_desired(
    rng: np.random.Generator, count: int, max_speed_mps: float = MAX_SPEED_MPS
) -> FloatArray:
    """Desired velocities inside the box |u|_inf <= max_speed (m/s)."""
    return rng.uniform(-max_speed_mps, max_speed_mps, size=(count, 2))


def quadprog_projection(
    target: FloatArray, A: FloatArray, b: FloatArray, box: float
) -> FloatArray | None:
    """Exact projection of ``target`` onto {A x <= b, |x|_inf <= box} (None if infeasible)."""
    n = len(target)
    G = np.vstack([-A, -np.eye(n), np.eye(n)]) if len(A) else np.vstack([-np.eye(n), np.eye(n)])
    h = np.concatenate([-b, -np.full(n, box), -np.full(n, box)]) if len(A) else -np.full(2 * n, box)
    try:
        return quadprog.solve_qp(np.eye(n), target, G.T, h)[0]
    except ValueError:
        return None


def central_reference(
    params: FilterParams, positions: FloatArray, desired: FloatArray
) -> FloatArray | None:
    """The centralized QP over all pairs, unpruned, solved by quadprog."""
    count = len(positions)
    rows, rhs = [], []
    for i in range(count):
        for j in range(i + 1, count):
            normal, bound = params.pair_terms(positions[i] - positions[j])
            row = np.zeros(2 * count)
            row[2 * i : 2 * i + 2] = -normal
            row[2 * j : 2 * j + 2] = normal
            rows.append(row)
            rhs.append(float(bound))
    if params.speed_limit == "disc":  # the polygon's rows; the box stays, loose
        normals, bounds = params.limit().rows()
        for i in range(count):
            for normal, bound in zip(normals, bounds, strict=True):
                row = np.zeros(2 * count)
                row[2 * i : 2 * i + 2] = normal
                rows.append(row)
                rhs.append(float(bound))
    solution = quadprog_projection(
        desired.reshape(-1),
        np.array(rows).reshape(-1, 2 * count),
        np.array(rhs),
        params.max_speed_mps,
    )
    return None if solution is None else solution.reshape(count, 2)


def local_reference(
    params: FilterParams,
    position: FloatArray,
    desired: FloatArray,
    neighbors: FloatArray,
    share: float = 0.5,
) -> FloatArray | None:
    """One robot's half-shared QP with every given neighbour, unpruned, by quadprog."""
    rows, rhs = [], []
    for other in neighbors:
        normal, bound = params.pair_terms(position - other)
        rows.append(-normal)
        rhs.append(share * float(bound))
    if params.speed_limit == "disc":
        normals, bounds = params.limit().rows()
        rows += list(normals)
        rhs += list(bounds)
    return quadprog_projection(
        desired, np.array(rows).reshape(-1, 2), np.array(rhs), params.max_speed_mps
    )


def central_violation(params: FilterParams, positions: FloatArray, velocities: FloatArray) -> float:
    """Largest violation of any centralized pair row (positive = violated)."""
    worst = -np.inf
    count = len(positions)
    for i in range(count):
        for j in range(i + 1, count):
            normal, bound = params.pair_terms(positions[i] - positions[j])
            lhs = -normal @ velocities[i] + normal @ velocities[j]
            worst = max(worst, float(lhs - bound))
    return worst
