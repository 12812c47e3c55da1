"""Centralized CBF filter: one QP over all 2N velocities (the seed's eq. 10).

    minimize   sum_i ||u_i - û_i||^2
    subject to -2(x_i - x_j)ᵀu_i + 2(x_i - x_j)ᵀu_j <= gamma * kappa(h_ij)   for all i < j
               |u_i|_inf <= alpha

With the disc limit (``speed_limit="disc"``, ``||u_i|| <= alpha`` as the inner 32-gon of
:class:`cbfswarm.cbf.SpeedLimit`) each robot's polygon rows join the general rows (and
the working set); the box of half-width alpha stays as loose simple bounds.

Pairs are pruned only when their row is implied by the box: the left-hand side is at
most 4 alpha ||x_i - x_j||_1 over the box, so a row with gamma * kappa(h) at least that
large can never bind and dropping it leaves the feasible set unchanged.

Solving: rows are added as they are needed (a working set, i.e. constraint generation).
The QP is first solved with only the rows that bound the previous step's solution and
the rows the desired velocities violate; any row the result violates is added and the
QP solved again, until the result satisfies every row. The optimum of a relaxation
that satisfies every row is the optimum of the full QP (strictly convex objective), so
this is exact; it only makes the QPs the solver sees small (a few dozen rows where the
full QP has hundreds). Each solve is polished to the exact optimum on its active set
(:func:`cbfswarm.qp.polish`).

Infeasibility: u = 0 satisfies every row while every h_ij >= 0, so an infeasible QP
means some pair is already closer than Ds. The filter then returns status
``infeasible`` and brakes every robot (zero velocities), for the same reason as the
local filter (see :mod:`cbfswarm.agent.local_cbf`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import _validation
from cbfswarm.cbf import (
    CertificateRows,
    FilterParams,
    FilterStatus,
    look_ahead_points,
    pad_robot_rows,
)
from cbfswarm.config import SwarmConfig
from cbfswarm.errors import InvalidParameterError
from cbfswarm.qp import QPSolution, polish, solve_projection

__all__ = [
    "CentralFilter",
    "CentralFilterResult",
    "central_rows",
    "central_shares",
    "filter_swarm",
]

FloatArray = NDArray[np.float64]

ACTIVE_TOLERANCE = 1e-7  # relative slack under which a row counts as active
CHANGED_TOLERANCE_MPS = 1e-9
WORKING_SET_TOLERANCE = 1e-12  # relative violation above which a row joins the working set
MAX_WORKING_SET_ROUNDS = 50  # then the full QP is solved at once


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
        shares: Each robot's share of every pair row, split with this solution
            (:func:`central_shares`), when asked for (``filter(..., shares=True)``):
            what a unicycle's executed motion is certified against.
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
    shares: CertificateRows | None = None


def central_rows(
    params: FilterParams, positions: FloatArray, prune: bool = True
) -> tuple[FloatArray, FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """Pair rows ``C u <= b`` of the centralized QP (u stacked as [u_0x, u_0y, u_1x, ...]).

    Returns:
        (C, b, first, second): C (M, 2N), b (M,), and the robot indices of each row.
    """
    count = len(positions)
    first, second = _pairs(count)
    offsets = positions[first] - positions[second]
    normal, rhs = params.pair_terms(offsets)
    if prune:
        keep = rhs < 2.0 * params.limit().reach(normal)
        first, second, normal, rhs = first[keep], second[keep], normal[keep], rhs[keep]
    rows = np.arange(len(rhs))
    C = np.zeros((len(rhs), 2 * count))
    for axis in range(2):
        C[rows, 2 * first + axis] = -normal[:, axis]
        C[rows, 2 * second + axis] = normal[:, axis]
    return C, rhs, first, second


def central_shares(
    params: FilterParams, positions: FloatArray, planned: FloatArray
) -> CertificateRows:
    """Each robot's share of every centralized pair row, split with a plan ``planned``.

    For the pair (i, j), ``d = x_i - x_j`` and budget ``B = gamma * kappa(h_ij)``, the
    central row ``-2 dᵀu_i + 2 dᵀu_j <= B`` is split into robot i's row
    ``-2 dᵀw_i <= beta_i`` and robot j's ``2 dᵀw_j <= beta_j`` with ``beta_i + beta_j = B``:
    with the plan's terms ``a_i = -2 dᵀu_i*``, ``a_j = 2 dᵀu_j*`` and slack
    ``s = B - a_i - a_j``, ``beta_i = clip(a_i + s / 2, 0, B)`` (``B / 2`` if ``B < 0``).
    Summing the two shares gives the central row back; both are >= 0 whenever h >= 0
    (standing still is always allowed); a plan that meets the central row meets both
    shares unless it has one robot retreat so the other can advance (then the clip
    gives the advancing robot the whole budget, what it could use beside a robot
    standing still). The proof is in :mod:`cbfswarm.agent.certificate`.

    Rows the central filter prunes (``B >= 4 alpha ||d||_1``) get no share: the box on
    both robots' velocities implies them. Shares implied by the box
    (``beta >= 2 alpha ||d||_1``) are dropped as well.

    Args:
        params: Ds, gamma, alpha, class-K of the rows (at the robot centres).
        positions: (N, 2) positions (m).
        planned: (N, 2) the velocities the split should fit (m/s), e.g. the central
            solution.
    """
    count = len(positions)
    first, second = _pairs(count)
    offsets = positions[first] - positions[second]
    normal, budget = params.pair_terms(offsets)  # normal = 2 d
    alpha = params.max_speed_mps
    keep = budget < 2.0 * alpha * np.abs(normal).sum(axis=1)
    first, second, normal, budget = first[keep], second[keep], normal[keep], budget[keep]
    a_i = -(normal[:, 0] * planned[first, 0] + normal[:, 1] * planned[first, 1])
    a_j = normal[:, 0] * planned[second, 0] + normal[:, 1] * planned[second, 1]
    slack = budget - a_i - a_j
    beta_i = np.where(
        budget >= 0.0,
        np.clip(a_i + 0.5 * slack, 0.0, np.maximum(budget, 0.0)),
        0.5 * budget,
    )
    beta_j = budget - beta_i
    owner = np.concatenate([first, second]).astype(np.int64)
    row_normal = np.concatenate([-normal, normal])
    row_bound = np.concatenate([beta_i, beta_j])
    implied = row_bound >= alpha * np.abs(row_normal).sum(axis=1)
    return pad_robot_rows(count, owner[~implied], row_normal[~implied], row_bound[~implied], alpha)


@functools.lru_cache(maxsize=8)
def _pairs(count: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """All index pairs (i < j), cached per swarm size (read-only)."""
    first, second = np.triu_indices(count, k=1)
    first.setflags(write=False)
    second.setflags(write=False)
    return first, second


class CentralFilter:
    """Centralized CBF filter over the whole swarm.

    Args:
        params: Ds, gamma, alpha, class-K and speed limit (:class:`~cbfswarm.cbf.FilterParams`).
        prune: Drop rows that provably cannot bind (exact; on by default).
        solver: ``"daqp"`` (dual active set: exact, 3-5x faster than proxsuite here and
            free of proxsuite's false infeasibility verdicts; see benchmarks/README.md),
            ``"proxsuite"``, or ``"auto"`` (daqp when installed, else proxsuite).
        working_set: Solve with a growing, warm-started working set of rows (exact;
            default on; ``False`` solves every row that survives pruning at once).
    """

    def __init__(
        self,
        params: FilterParams,
        *,
        prune: bool = True,
        solver: str = "auto",
        working_set: bool | None = None,
    ) -> None:
        if not isinstance(params, FilterParams):
            raise InvalidParameterError("params", params, "must be a FilterParams")
        self.params = params
        self.prune = bool(prune)
        if solver == "auto":
            solver = "daqp" if _daqp_available() else "proxsuite"
        if solver not in ("proxsuite", "daqp"):
            raise InvalidParameterError("solver", solver, "must be 'auto', 'proxsuite' or 'daqp'")
        self.solver = solver
        # Measured (benchmarks/central.py): the working set speeds both solvers up
        # (proxsuite 1.1-4.5x, most where pruning leaves many rows).
        self.working_set = True if working_set is None else bool(working_set)
        # Pairs (as first * N + second) that bound the previous solution: the warm start.
        self._warm_keys = np.zeros(0, dtype=np.int64)
        self._warm_count = -1
        self._warm_box = np.zeros(0, dtype=np.int8)  # components at +box / -box

    @classmethod
    def from_config(cls, config: SwarmConfig, **options: Any) -> CentralFilter:
        """The centralized filter of a swarm configuration (``options``: ``prune``,
        ``solver``, ``working_set``), at the distance its planar step keeps
        (:meth:`~cbfswarm.config.SwarmConfig.filter_safety_distance_m`: near-identity
        unicycles filter their look-ahead points; see :func:`filter_swarm`)."""
        params = config.filter_params().with_safety_distance(config.filter_safety_distance_m())
        return cls(params, **options)

    def filter(
        self, positions: ArrayLike, desired: ArrayLike, shares: bool = False
    ) -> CentralFilterResult:
        """Closest safe velocities to ``desired`` for robots at ``positions``.

        Args:
            positions: (N, 2) positions in the world frame (m).
            desired: (N, 2) desired velocities (m/s).
            shares: Also split every pair row between its two robots with the solution
                (``result.shares``, :func:`central_shares`); off by default because
                only unicycles need them and they cost a pass over all pairs.

        Raises:
            InvalidStateError: shapes are wrong or values non-finite.
            SolverError: proxsuite failed on a problem known to be feasible.
        """
        started = time.perf_counter()
        positions_a = _validation.finite_array("positions", positions, (None, 2))
        count = len(positions_a)
        desired_a = _validation.finite_array("desired", desired, (count, 2))
        C, b, first, second = central_rows(self.params, positions_a, self.prune)
        C_all, b_all = _with_limit_rows(self.params, count, C, b)
        box = self.params.max_speed_mps
        target = desired_a.reshape(-1)
        status = FilterStatus.OPTIMAL
        iterations = 0
        if np.all(C_all @ target <= b_all) and np.all(np.abs(target) <= box):
            # Already safe: returned exactly, without a solver round-off.
            solution = target.copy()
        else:
            keys = first * count + second
            if self.working_set:
                warm = (
                    np.isin(keys, self._warm_keys)
                    if self._warm_count == count
                    else np.zeros(len(b), dtype=bool)
                )
                warm = np.concatenate([warm, np.zeros(len(b_all) - len(b), dtype=bool)])
                warm_box = self._warm_box if self._warm_count == count else None
                qp, solution = _solve_working_set(
                    target, C_all, b_all, box, self.solver, warm, warm_box
                )
            else:
                qp = solve_projection(target, C_all, b_all, box, self.solver)
                solution = qp.x
                if qp.status == "solved":
                    polished = polish(target, C_all, b_all, box, qp.x, qp.z)
                    solution = qp.x if polished is None else polished
            iterations = qp.iterations
            if qp.status == "infeasible":
                status, solution = FilterStatus.INFEASIBLE, np.zeros_like(target)
            elif qp.status != "solved":
                status, solution = FilterStatus.SOLVER_FAILED, np.zeros_like(target)
        velocities = solution.reshape(count, 2)
        active_rows = np.zeros(count, dtype=np.int64)
        if status is FilterStatus.OPTIMAL and len(b):
            binding = b - C @ solution <= ACTIVE_TOLERANCE * (1.0 + np.abs(b))
            self._warm_keys = (first * count + second)[binding]
            self._warm_count = count
            at_box = np.abs(solution) >= box * (1.0 - ACTIVE_TOLERANCE)
            self._warm_box = (np.sign(solution) * at_box).astype(np.int8)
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
            shares=central_shares(self.params, positions_a, velocities) if shares else None,
        )


def filter_swarm(
    central: CentralFilter,
    config: SwarmConfig,
    positions: FloatArray,
    headings_rad: FloatArray,
    desired: FloatArray,
    shares: bool = True,
) -> CentralFilterResult:
    """One centralized step of a configured swarm (``central`` from
    :meth:`CentralFilter.from_config`), with the shares its unicycles are certified
    against (``result.shares``, at the centres, Ds) when the configuration certifies
    and ``shares`` is set.

    Near-identity unicycles: the QP keeps their look-ahead points apart and the shares
    are split with the centre velocity each point velocity ``u`` implies, ``(e u) e``
    (``e`` the heading): the centre of a near-identity robot moves along its heading.
    """
    shares = shares and config.certified
    if not config.filters_points:
        return central.filter(positions, desired, shares=shares)
    points = look_ahead_points(positions, headings_rad, config.projection_distance_m)
    result = central.filter(points, desired)
    if not shares:
        return result
    heading = np.column_stack([np.cos(headings_rad), np.sin(headings_rad)])
    along = heading[:, 0] * result.velocities[:, 0] + heading[:, 1] * result.velocities[:, 1]
    planned = along[:, None] * heading
    split = central_shares(config.filter_params(), positions, planned)
    return dataclasses.replace(result, shares=split)


def _with_limit_rows(
    params: FilterParams, count: int, C: FloatArray, b: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The pair rows plus, for the disc, every robot's polygon rows (block diagonal)."""
    if params.speed_limit == "box":
        return C, b
    normals, bounds = params.limit().rows()
    sides = len(bounds)
    rows = np.arange(count * sides)
    robot = np.repeat(np.arange(count), sides)
    L = np.zeros((count * sides, 2 * count))
    L[rows, 2 * robot] = np.tile(normals[:, 0], count)
    L[rows, 2 * robot + 1] = np.tile(normals[:, 1], count)
    return np.vstack([C, L]), np.concatenate([b, np.tile(bounds, count)])


def _meets_rows(x: FloatArray, C: FloatArray, b: FloatArray, box: float, scale: FloatArray) -> bool:
    """Whether ``x`` meets every row to ``WORKING_SET_TOLERANCE`` (relative) and the box."""
    return bool(
        np.all(C @ x - b <= WORKING_SET_TOLERANCE * scale)
        and np.all(np.abs(x) <= box * (1.0 + 1e-15))
    )


def _daqp_available() -> bool:
    try:
        import daqp  # noqa: F401
    except ImportError:  # pragma: no cover - daqp is a dependency
        return False
    return True


def _solve_working_set(
    target: FloatArray,
    C: FloatArray,
    b: FloatArray,
    box: float,
    solver: str,
    warm: NDArray[np.bool_],
    warm_box: NDArray[np.int8] | None = None,
) -> tuple[QPSolution, FloatArray]:
    """Exact optimum through a growing working set of rows (see the module docstring).

    If the solver gives up on a round, or the rounds run out, the full QP is solved
    with proxsuite instead. Returns the last solve's outcome (iterations summed over
    rounds) and the solution.
    """
    scale = 1.0 + np.abs(b)
    working = warm | (C @ target - b > WORKING_SET_TOLERANCE * scale)
    iterations = 0
    for _ in range(MAX_WORKING_SET_ROUNDS):
        rows = np.flatnonzero(working)
        C_w, b_w = C[rows], b[rows]
        qp = solve_projection(
            target, C_w, b_w, box, solver, active_rows=warm[rows], active_box=warm_box
        )
        iterations += qp.iterations
        if qp.status == "infeasible":
            # A subset of the rows already infeasible: so is the whole QP.
            return QPSolution(qp.x, qp.z, qp.status, iterations), qp.x
        if qp.status != "solved":
            break  # the solver gave up (e.g. an iteration limit): full QP, proxsuite
        if solver == "daqp" and _meets_rows(qp.x, C_w, b_w, box, scale[rows]):
            # An active-set solution is exact on its active set already; polishing is
            # only needed where a row is off by more than rounding (daqp's 1e-10).
            solution = qp.x
        else:
            polished = polish(target, C_w, b_w, box, qp.x, qp.z)
            solution = qp.x if polished is None else polished
        missing = ~working & (C @ solution - b > WORKING_SET_TOLERANCE * scale)
        if not missing.any():
            return QPSolution(solution, qp.z, "solved", iterations), solution
        working |= missing
    qp = solve_projection(target, C, b, box, "proxsuite")
    polished = polish(target, C, b, box, qp.x, qp.z) if qp.status == "solved" else None
    solution = qp.x if polished is None else polished
    return QPSolution(solution, qp.z, qp.status, iterations + qp.iterations), solution
