"""The local (decentralized) filter: each robot solves its own 2-variable QP.

This is the door to the local filter, for both responsibilities:

* **Adaptive responsibility** (the default, ``--responsibility auto``/``adaptive``): each
  pair splits its row by one ADMM iteration per tick, one scalar per neighbour per tick
  (:class:`AgentShares` for one robot, :class:`AdaptiveLocalFilter` for an in-process
  swarm; the algorithm and its proofs in :mod:`cbfswarm.agent.shares`). Re-exported here.
* **Half-shared rows** (``--responsibility half``, the seed's filter): :class:`LocalFilter`
  below; also what adaptive responsibility falls back to for neighbours it cannot share
  with, and the rows every robot keeps toward a neighbour it takes alone.

Either way a step builds the robot's rows once (:mod:`cbfswarm.agent.rows`) and solves
them exactly (:mod:`cbfswarm.agent.qp2d`); :class:`cbfswarm.agent.pipeline.RobotController`
runs the whole step (commander, deadlock rule, filter, mapper, certificate).

Robot i keeps, for every neighbour j within its sensing radius, the half-shared row

    -2 (x_i - x_j)ᵀ u_i <= rho_ij * gamma * kappa(h_ij)

with responsibility rho_ij = 1/2 by default (1 for a neighbour that does not cooperate,
e.g. stopped or failed). If both robots of a pair obey their halves (1/2 + 1/2 = 1), the
centralized pair row of the seed's eq. 5 holds. With the speed limit U (the box
|u_i|_inf <= alpha, or the disc), the QP is

    minimize ||u_i - û_i||^2  subject to those rows and u_i in U.

Rows that cannot bind under the limit are pruned (exact, see :mod:`cbfswarm.cbf`), and the
rest are solved exactly by :mod:`cbfswarm.agent.qp2d` (default) or by proxsuite.

Infeasibility: with every h_ij >= 0, u_i = 0 satisfies every row, so the QP is feasible.
It can only be infeasible when a pair is already closer than Ds. Then the filter returns
status ``infeasible`` and brakes (zero velocity): a robot standing still cannot close a
gap through its own motion, whereas a "least violating" velocity would be computed from
data that has just been shown to be inconsistent with the safety assumptions.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import _validation
from cbfswarm.agent import _kernels
from cbfswarm.agent.adaptive_batch import AdaptiveLocalFilter
from cbfswarm.agent.qp2d import project_onto_polygons
from cbfswarm.agent.rows import (
    CHANGED_TOLERANCE_MPS,
    DEFAULT_RESPONSIBILITY,
    RobotRows,
    RowTerms,
    build_pair_rows,
    search_radius_m,
)
from cbfswarm.agent.shares import AgentShares
from cbfswarm.cbf import CertificateRows, ClassK, FilterParams, FilterStatus
from cbfswarm.errors import InvalidParameterError, InvalidStateError, SolverError

__all__ = [
    "AdaptiveLocalFilter",
    "AgentShares",
    "BatchLocalResult",
    "LocalFilter",
    "LocalFilterResult",
    "all_pairs_within",
    "candidate_pairs",
]

FloatArray = NDArray[np.float64]
Solver = Literal["exact", "proxsuite"]


@dataclass(frozen=True)
class LocalFilterResult:
    """One robot's filtered command.

    Attributes:
        velocity: (2,) safe velocity in the world frame (m/s); zero when not optimal.
        status: Outcome of the solve.
        solve_time_s: Wall time of the call, row building included (s).
        active_neighbors: Indices (into the ``neighbor_positions`` given) of the
            neighbours whose rows bind at the solution.
        rows: The rows the QP kept (after sensing-radius selection and pruning of rows
            that cannot bind): what the certificate and the status read.
        modified: Whether the velocity differs from the desired one.
    """

    velocity: FloatArray
    status: FilterStatus
    solve_time_s: float
    active_neighbors: tuple[int, ...]
    rows: RobotRows
    modified: bool


@dataclass(frozen=True)
class BatchLocalResult:
    """Filtered commands of N robots, each from its own local QP.

    Attributes:
        velocities: (N, 2) safe velocities (m/s).
        status: (N,) array of :class:`FilterStatus` values (as ``str``).
        active_rows: (N,) number of binding neighbour rows per robot.
        rows: (N,) number of neighbour rows per robot's QP after pruning.
        modified: (N,) whether each robot's command changed.
        solve_time_s: Wall time of the whole batch (s).
    """

    velocities: FloatArray
    status: NDArray[np.str_]
    active_rows: NDArray[np.int64]
    rows: NDArray[np.int64]
    modified: NDArray[np.bool_]
    solve_time_s: float

    @property
    def infeasible_count(self) -> int:
        """Number of robots whose QP had no solution (and that brake)."""
        return int(np.count_nonzero(self.status == FilterStatus.INFEASIBLE.value))


class LocalFilter:
    """Decentralized half-shared CBF filter for one robot (or a batch of robots).

    A step is :meth:`build` (the robot's rows, :class:`~cbfswarm.agent.rows.RobotRows`,
    from its neighbours and the terms it holds for each) then :meth:`solve`; the same
    rows then go to the certificate and the status. :meth:`filter` does both.

    Args:
        params: Ds, gamma, alpha, class-K and speed limit (:class:`~cbfswarm.cbf.FilterParams`).
        sensing_radius_m: Neighbours farther than this are ignored (m); ``inf`` means all.
            See :func:`cbfswarm.cbf.safe_sensing_radius_m` for the smallest safe value and
            :func:`cbfswarm.cbf.no_bind_radius_m` for the radius beyond which it no
            longer changes the solution.
        solver: ``"exact"`` (closed-form 2-D projection) or ``"proxsuite"``.
        compiled: Use the numba kernels of :mod:`cbfswarm.agent._kernels` for the exact
            solver (same results, ~20x faster per solve); ``None``: when numba is
            installed, unless the environment variable ``CBFSWARM_KERNELS`` says
            otherwise: ``numpy`` selects the numpy path (CI runs the filter tests once
            so, to keep the fallback honest), ``compiled`` insists on the kernels,
            ``auto`` is the default (:func:`cbfswarm.agent._kernels.use_by_default`).
            numba adds ~140 MB to a process, so agent processes, which solve one small
            QP per step, run with ``False`` (see
            :class:`cbfswarm.agent.runtime.AgentOptions`).
    """

    def __init__(
        self,
        params: FilterParams,
        sensing_radius_m: float = float("inf"),
        *,
        solver: Solver = "exact",
        compiled: bool | None = None,
    ) -> None:
        if not isinstance(params, FilterParams):
            raise InvalidParameterError("params", params, "must be a FilterParams")
        self.params = params
        self.limit = self.params.limit()
        self._limit_normals, self._limit_bounds = self.limit.rows()
        self.sensing_radius_m = _validation.positive_or_inf("sensing_radius_m", sensing_radius_m)
        if solver not in ("exact", "proxsuite"):
            raise InvalidParameterError("solver", solver, "must be 'exact' or 'proxsuite'")
        self.solver: Solver = solver
        self.compiled = _kernels.use_by_default() if compiled is None else bool(compiled)
        if self.compiled and not _kernels.AVAILABLE:
            raise InvalidParameterError("compiled", compiled, "numba is not installed")

    def build(
        self,
        position: ArrayLike,
        neighbor_positions: ArrayLike,
        terms: RowTerms | None = None,
    ) -> RobotRows:
        """The robot's rows that can bind (see :mod:`cbfswarm.agent.rows`).

        Args:
            position: (2,) the robot's position in the world frame (m).
            neighbor_positions: (k, 2) positions of the other robots it knows (m); those
                beyond the sensing radius give no row.
            terms: Each neighbour's responsibility (in [0, 1]; 0: it does not approach
                that neighbour at all, as adaptive responsibility may decide), distance
                to keep (>= Ds; a row whose distance is inflated above Ds, a stale
                neighbour, gets an escape floor: its bound is never below
                ``-ESCAPE_FRACTION`` times the limit's reach, so a robot found inside an
                inflated disc is asked to move away rather than face an infeasible QP)
                and speed bound of a neighbour that may move without cooperating (its
                row is the robust one, ``-2 dᵀu_i <= rho gamma kappa(h) - 2 ||d|| s_j``);
                default: 1/2 each, Ds, none moving.

        Raises:
            InvalidStateError: shapes are wrong or values non-finite.
            InvalidParameterError: a responsibility is outside [0, 1], a safety distance
                below Ds or a speed bound negative.
        """
        position_a = _validation.finite_array("position", position, (2,))
        neighbors = _validation.finite_array(
            "neighbor_positions",
            np.reshape(neighbor_positions, (-1, 2))
            if np.size(neighbor_positions) == 0
            else neighbor_positions,
            (None, 2),
        )
        count = len(neighbors)
        checked = (RowTerms.uniform(count) if terms is None else terms).checked(
            count, self.params.safety_distance_m
        )
        return build_pair_rows(self.params, position_a, neighbors, checked, self.sensing_radius_m)

    def solve(self, rows: RobotRows, desired: ArrayLike) -> LocalFilterResult:
        """Closest velocity to ``desired`` (m/s, world frame) that keeps ``rows`` and the
        speed limit; zero (and ``infeasible``) when none does."""
        started = time.perf_counter()
        desired_a = _validation.finite_array("desired", desired, (2,))
        count = rows.count
        if self.solver == "exact":
            A, b = rows.constraints()
            if self.compiled:
                velocity, feasible, active_all = _kernels.project_single(desired_a, A, b)
                active_mask = active_all[:count]
            else:
                projection = project_onto_polygons(
                    desired_a[None], A[None], b[None], compiled=False
                )
                feasible = bool(projection.feasible[0])
                velocity = projection.solution[0]
                active_mask = projection.active[0, :count]
        else:
            feasible, velocity, active_mask = self._proxsuite(desired_a, rows.normals, rows.bounds)
        if not feasible or rows.impossible:
            feasible = False
            velocity = np.zeros(2)
            active_mask = np.zeros(count, dtype=bool)
        modified = bool(np.linalg.norm(velocity - desired_a) > CHANGED_TOLERANCE_MPS)
        return LocalFilterResult(
            velocity=velocity,
            status=FilterStatus.OPTIMAL if feasible else FilterStatus.INFEASIBLE,
            solve_time_s=time.perf_counter() - started,
            active_neighbors=tuple(int(i) for i in rows.neighbor[active_mask]),
            rows=rows,
            modified=modified,
        )

    def filter(
        self,
        position: ArrayLike,
        desired: ArrayLike,
        neighbor_positions: ArrayLike,
        terms: RowTerms | None = None,
    ) -> LocalFilterResult:
        """:meth:`build`, then :meth:`solve` (the solve time counts the build too)."""
        started = time.perf_counter()
        result = self.solve(self.build(position, neighbor_positions, terms), desired)
        return dataclasses.replace(result, solve_time_s=time.perf_counter() - started)

    def _proxsuite(
        self, desired: FloatArray, A: FloatArray, b: FloatArray
    ) -> tuple[bool, FloatArray, NDArray[np.bool_]]:
        """The proxsuite path; the disc's polygon rows join the general rows."""
        if self.limit.kind == "box":
            return _solve_proxsuite(desired, A, b, self.params.max_speed_mps)
        k = len(b)
        ok, velocity, active = _solve_proxsuite(
            desired,
            np.concatenate([A, self._limit_normals]),
            np.concatenate([b, self._limit_bounds]),
            self.params.max_speed_mps,
        )
        return ok, velocity, active[:k]

    def filter_batch(
        self,
        positions: ArrayLike,
        desired: ArrayLike,
        cooperative: ArrayLike | None = None,
    ) -> BatchLocalResult:
        """Filter all N robots of an in-process simulation, each with its own neighbours.

        Robot i's QP holds its half rows for every other robot within the sensing
        radius, exactly as :meth:`filter` would build them from the positions it knows.

        Args:
            positions: (N, 2) positions in the world frame (m).
            desired: (N, 2) desired velocities (m/s).
            cooperative: (N,) bool; robots taking their half. A row toward a robot that
                does not cooperate uses responsibility 1. Default: all cooperate.
        """
        started = time.perf_counter()
        positions_a = _validation.finite_array("positions", positions, (None, 2))
        count = len(positions_a)
        desired_a = _validation.finite_array("desired", desired, (count, 2))
        if cooperative is None:
            share_of = np.full(count, DEFAULT_RESPONSIBILITY)
        else:
            coop = np.asarray(cooperative, dtype=bool)
            if coop.shape != (count,):
                raise InvalidStateError("cooperative", "expected shape (N,)", tuple(coop.shape))
            share_of = np.where(coop, DEFAULT_RESPONSIBILITY, 1.0)

        box = self.params.max_speed_mps
        radius = search_radius_m(self.params, self.sensing_radius_m)
        if self.solver == "exact" and self.compiled:
            # Neighbour search (grid), rows, pruning and projection in one compiled call.
            velocities, feasible, rows_per_robot, active_count = _kernels.local_step(
                positions_a,
                desired_a,
                share_of,
                self.params.safety_distance_m,
                self.params.gamma_per_s,
                box,
                self.params.class_k is ClassK.CUBIC,
                radius,
                self._limit_normals,
                self._limit_bounds,
                self.limit.kind == "disc",
            )
        else:
            A_rows, b_rows, used, _ = self._batch_rows(positions_a, share_of, radius)
            rows_per_robot = used.sum(axis=1)
            if self.solver == "exact":
                n_limit = len(self._limit_bounds)
                A = np.concatenate(
                    [A_rows, np.broadcast_to(self._limit_normals, (count, n_limit, 2))], axis=1
                )
                b = np.concatenate(
                    [b_rows, np.broadcast_to(self._limit_bounds, (count, n_limit))], axis=1
                )
                mask = np.concatenate([used, np.ones((count, n_limit), dtype=bool)], axis=1)
                projection = project_onto_polygons(desired_a, A, b, mask, compiled=False)
                feasible = projection.feasible
                velocities = projection.solution
                active = projection.active[:, : A_rows.shape[1]]
            else:
                feasible = np.zeros(count, dtype=bool)
                velocities = np.zeros((count, 2))
                active = np.zeros(used.shape, dtype=bool)
                for i in range(count):
                    rows_i = used[i]
                    ok, vel, act = self._proxsuite(
                        desired_a[i], A_rows[i, rows_i], b_rows[i, rows_i]
                    )
                    feasible[i], velocities[i] = ok, vel
                    active[i, np.flatnonzero(rows_i)] = act
            velocities[~feasible] = 0.0
            active &= feasible[:, None]
            active_count = active.sum(axis=1)
        status = np.where(feasible, FilterStatus.OPTIMAL.value, FilterStatus.INFEASIBLE.value)
        modified = np.linalg.norm(velocities - desired_a, axis=1) > CHANGED_TOLERANCE_MPS
        return BatchLocalResult(
            velocities=velocities,
            status=status,
            active_rows=np.asarray(active_count, dtype=np.int64),
            rows=np.asarray(rows_per_robot, dtype=np.int64),
            modified=modified,
            solve_time_s=time.perf_counter() - started,
        )

    def certificate_rows_batch(
        self, positions: ArrayLike, cooperative: ArrayLike | None = None
    ) -> CertificateRows:
        """Every robot's own half rows, as :meth:`filter_batch` builds them (sensing radius,
        shares, pruning): what a unicycle's executed motion is certified against
        (:mod:`cbfswarm.agent.certificate`)."""
        positions_a = _validation.finite_array("positions", positions, (None, 2))
        count = len(positions_a)
        share_of = np.full(count, DEFAULT_RESPONSIBILITY)
        if cooperative is not None:
            share_of = np.where(np.asarray(cooperative, dtype=bool), share_of, 1.0)
        radius = search_radius_m(self.params, self.sensing_radius_m)
        A, b, used, _ = self._batch_rows(positions_a, share_of, radius)
        return CertificateRows(A, b, used, self.params.max_speed_mps)

    def _batch_rows(
        self, positions: FloatArray, share_of: FloatArray, radius: float | None = None
    ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], NDArray[np.int64]]:
        """Padded rows of every robot: A (N, K, 2), b (N, K), used (N, K), neighbour (N, K).

        ``radius`` is the neighbour search radius (default: :func:`_search_radius`).
        """
        count = len(positions)
        if radius is None:
            radius = search_radius_m(self.params, self.sensing_radius_m)
        first, second = candidate_pairs(positions, radius)
        offsets = positions[first] - positions[second]
        normal, rhs = self.params.pair_terms(offsets)
        limit = self.limit.reach(normal)
        # Robot `first` takes share_of[second] of the pair, robot `second` share_of[first].
        owner = np.concatenate([first, second])
        other = np.concatenate([second, first])
        row_normal = np.concatenate([-normal, normal])
        row_bound = np.concatenate([share_of[second] * rhs, share_of[first] * rhs])
        row_limit = np.concatenate([limit, limit])
        keep = row_bound < row_limit
        owner, other, row_normal, row_bound = (
            owner[keep],
            other[keep],
            row_normal[keep],
            row_bound[keep],
        )
        order = np.argsort(owner, kind="stable")
        owner, other, row_normal, row_bound = (
            owner[order],
            other[order],
            row_normal[order],
            row_bound[order],
        )
        per_robot = np.bincount(owner, minlength=count)
        width = int(per_robot.max()) if len(owner) else 0
        starts = np.concatenate([[0], np.cumsum(per_robot)[:-1]])
        slot = np.arange(len(owner)) - starts[owner]
        A = np.zeros((count, width, 2))
        b = np.zeros((count, width))
        used = np.zeros((count, width), dtype=bool)
        neighbor = np.full((count, width), -1, dtype=np.int64)
        A[owner, slot] = row_normal
        b[owner, slot] = row_bound
        used[owner, slot] = True
        neighbor[owner, slot] = other
        return A, b, used, neighbor


GRID_MIN_COUNT = 64
"""From this many robots on, candidate pairs come from a uniform grid, not all pairs."""


def candidate_pairs(
    positions: FloatArray, radius: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Index pairs (i < j) of robots within ``radius`` of each other, sorted by (i, j).

    All pairs for an infinite radius or few robots; otherwise a uniform grid with cells
    at least ``radius`` wide (neighbours lie in the 3 x 3 block around a robot's cell),
    O(N) for bounded density, with the same result as checking every pair.
    """
    count = len(positions)
    if not np.isfinite(radius) or count < GRID_MIN_COUNT:
        return all_pairs_within(positions, radius)
    low = positions.min(axis=0)
    extent = positions.max(axis=0) - low
    # At most about 4 cells per robot, so a sparse swarm does not allocate a huge grid.
    cell = max(
        radius,
        float(np.sqrt(extent[0] * extent[1] / (4.0 * count))),
        float(extent.max() / (4.0 * count + 1.0)),
    )
    shape = (extent // cell).astype(np.int64) + 1
    grid = np.minimum(((positions - low) // cell).astype(np.int64), shape - 1)
    key = grid[:, 0] * shape[1] + grid[:, 1]
    order = np.argsort(key, kind="stable")
    cells = np.arange(shape[0] * shape[1] + 1)
    bounds = np.searchsorted(key[order], cells)
    firsts, seconds = [], []
    for gx, gy in ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1)):
        other = grid + np.array([gx, gy])
        inside = np.all((other >= 0) & (other < shape), axis=1)
        robots = np.flatnonzero(inside)
        other_key = other[robots, 0] * shape[1] + other[robots, 1]
        begin, end = bounds[other_key], bounds[other_key + 1]
        length = end - begin
        owner = np.repeat(robots, length)
        within = np.arange(int(length.sum())) - np.repeat(np.cumsum(length) - length, length)
        mate = order[np.repeat(begin, length) + within]
        if (gx, gy) == (0, 0):
            keep = owner < mate  # each pair of a cell once
            owner, mate = owner[keep], mate[keep]
        firsts.append(np.minimum(owner, mate))
        seconds.append(np.maximum(owner, mate))
    first = np.concatenate(firsts)
    second = np.concatenate(seconds)
    offsets = positions[first] - positions[second]
    close = np.einsum("pk,pk->p", offsets, offsets) <= radius * radius
    first, second = first[close], second[close]
    ranked = np.lexsort((second, first))
    return first[ranked].astype(np.int64), second[ranked].astype(np.int64)


def all_pairs_within(
    positions: FloatArray, radius: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Brute force: every pair (i < j), kept if within ``radius`` (when finite)."""
    count = len(positions)
    first, second = np.triu_indices(count, k=1)
    if np.isfinite(radius):
        offsets = positions[first] - positions[second]
        close = np.einsum("pk,pk->p", offsets, offsets) <= radius * radius
        first, second = first[close], second[close]
    return first, second


def _solve_proxsuite(
    desired: FloatArray, A: FloatArray, b: FloatArray, box: float
) -> tuple[bool, FloatArray, NDArray[np.bool_]]:
    """Reference path: the same QP through proxsuite (dense, box constraints)."""
    from cbfswarm.qp import polish, proxsuite_solver

    solution = proxsuite_solver.solve(desired[None, :].reshape(-1), A, b, box)
    if solution.status == "infeasible":
        return False, np.zeros(2), np.zeros(len(b), dtype=bool)
    if solution.status != "solved":
        raise SolverError("proxsuite", solution.status)
    polished = polish(desired, A, b, box, solution.x, solution.z)
    velocity = solution.x if polished is None else polished
    return True, velocity, np.abs(A @ velocity - b) <= 1e-7 * (1.0 + np.abs(b))
