"""Centralized CBF filter: one QP over all 2N velocities (the seed's eq. 10).

    minimize   sum_i ||u_i - û_i||^2
    subject to -2(x_i - x_j)ᵀu_i + 2(x_i - x_j)ᵀu_j <= gamma * kappa(h_ij)   for all i < j
               |u_i|_inf <= alpha

Pairs are pruned only when their row is implied by the box: the left-hand side is at
most 4 alpha ||x_i - x_j||_1 over the box, so a row with gamma * kappa(h) at least that
large can never bind and dropping it leaves the feasible set unchanged.

Infeasibility: u = 0 satisfies every row while every h_ij >= 0, so an infeasible QP
means some pair is already closer than Ds. The filter then returns status
``infeasible`` and brakes every robot (zero velocities), for the same reason as the
local filter (see :mod:`cbfswarm.agent.local_cbf`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import _validation
from cbfswarm.cbf import ClassK, FilterParams, FilterStatus
from cbfswarm.qp import polish, solve_dense_qp

__all__ = ["CentralFilter", "CentralFilterResult", "central_rows"]

FloatArray = NDArray[np.float64]

ACTIVE_TOLERANCE = 1e-7  # relative slack under which a row counts as active
CHANGED_TOLERANCE_MPS = 1e-9


@dataclass(frozen=True)
class CentralFilterResult:
    """The swarm's filtered commands.

    Attributes:
        velocities: (N, 2) safe velocities in the world frame (m/s).
        status: Outcome of the solve.
        solve_time_s: Wall time of the call, matrix building included (s).
        active_constraints: Pair rows that bind at the solution.
        rows: Pair rows in the QP after pruning.
        pairs: All pairs, N (N - 1) / 2.
        modified: (N,) whether each robot's command changed.
        iterations: Solver iterations (0 when no row was left).
        active_rows: (N,) binding pair rows that involve each robot.
    """

    velocities: FloatArray
    status: FilterStatus
    solve_time_s: float
    active_constraints: int
    rows: int
    pairs: int
    modified: NDArray[np.bool_]
    iterations: int
    active_rows: NDArray[np.int64]


def central_rows(
    params: FilterParams, positions: FloatArray, prune: bool = True
) -> tuple[FloatArray, FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """Pair rows ``C u <= b`` of the centralized QP (u stacked as [u_0x, u_0y, u_1x, ...]).

    Returns:
        (C, b, first, second): C (M, 2N), b (M,), and the robot indices of each row.
    """
    count = len(positions)
    first, second = np.triu_indices(count, k=1)
    offsets = positions[first] - positions[second]
    normal, rhs = params.pair_terms(offsets)
    if prune:
        keep = rhs < 2.0 * params.max_speed_mps * np.abs(normal).sum(axis=1)
        first, second, normal, rhs = first[keep], second[keep], normal[keep], rhs[keep]
    rows = np.arange(len(rhs))
    C = np.zeros((len(rhs), 2 * count))
    for axis in range(2):
        C[rows, 2 * first + axis] = -normal[:, axis]
        C[rows, 2 * second + axis] = normal[:, axis]
    return C, rhs, first, second


class CentralFilter:
    """Centralized CBF filter over the whole swarm, solved with proxsuite.

    Args:
        safety_distance: Ds, centre-to-centre distance to keep (m).
        gamma: CBF gain (1/s for the linear class-K function).
        max_speed: alpha, bound on each velocity component (m/s).
        class_k: ``"linear"`` (kappa(h) = h) or ``"cubic"`` (kappa(h) = h^3).
        prune: Drop rows that provably cannot bind (exact; on by default).
    """

    def __init__(
        self,
        safety_distance: float,
        gamma: float,
        max_speed: float,
        class_k: ClassK | str = ClassK.LINEAR,
        prune: bool = True,
    ) -> None:
        self.params = FilterParams(safety_distance, gamma, max_speed, class_k)  # type: ignore[arg-type]
        self.prune = bool(prune)

    def filter(self, positions: ArrayLike, desired: ArrayLike) -> CentralFilterResult:
        """Closest safe velocities to ``desired`` for robots at ``positions``.

        Args:
            positions: (N, 2) positions in the world frame (m).
            desired: (N, 2) desired velocities (m/s).

        Raises:
            InvalidStateError: shapes are wrong or values non-finite.
            SolverError: proxsuite failed on a problem known to be feasible.
        """
        started = time.perf_counter()
        positions_a = _validation.finite_array("positions", positions, (None, 2))
        count = len(positions_a)
        desired_a = _validation.finite_array("desired", desired, (count, 2))
        C, b, first, second = central_rows(self.params, positions_a, self.prune)
        box = self.params.max_speed_mps
        target = desired_a.reshape(-1)
        status = FilterStatus.OPTIMAL
        iterations = 0
        if np.all(C @ target <= b) and np.all(np.abs(target) <= box):
            # Already safe: returned exactly, without a solver round-off.
            solution = target.copy()
        else:
            qp = solve_dense_qp(target, C, b, box)
            iterations = qp.iterations
            if qp.status == "solved":
                polished = polish(target, C, b, box, qp.x, qp.z)
                solution = qp.x if polished is None else polished
            elif qp.status == "infeasible":
                status, solution = FilterStatus.INFEASIBLE, np.zeros_like(target)
            else:
                status, solution = FilterStatus.SOLVER_FAILED, np.zeros_like(target)
        velocities = solution.reshape(count, 2)
        active_rows = np.zeros(count, dtype=np.int64)
        if status is FilterStatus.OPTIMAL and len(b):
            binding = b - C @ solution <= ACTIVE_TOLERANCE * (1.0 + np.abs(b))
            active_rows = np.bincount(
                np.concatenate([first[binding], second[binding]]), minlength=count
            ).astype(np.int64)
        active = int(active_rows.sum()) // 2
        return CentralFilterResult(
            velocities=velocities,
            status=status,
            solve_time_s=time.perf_counter() - started,
            active_constraints=active,
            rows=len(b),
            pairs=count * (count - 1) // 2,
            modified=np.linalg.norm(velocities - desired_a, axis=1) > CHANGED_TOLERANCE_MPS,
            iterations=iterations,
            active_rows=active_rows,
        )
