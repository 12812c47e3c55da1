"""One robot's rows at one step: built once, then solved, certified, reported.

Build, then solve (as pink separates ``build_ik`` from ``solve_ik``): a control step
builds a :class:`RobotRows` from the neighbour table and the trust in each neighbour
(:class:`RowTerms`), and that one object goes to the 2-D QP
(:meth:`cbfswarm.agent.local_cbf.LocalFilter.solve`), to the executed-motion certificate
(:meth:`RobotRows.certificate`, :mod:`cbfswarm.agent.certificate`) and to the status
(binding rows). Nothing rebuilds the rows on the way, so the certificate cannot see
other rows than the filter solved.

A pair row of robot i toward neighbour j (``d = x_i - x_j``, ``h = ||d||^2 - D_ij^2``):

    -2 dᵀu_i <= rho_ij gamma kappa(h) - 2 ||d|| s_j

with ``rho_ij`` the responsibility (1/2 half-shared, 1 for a neighbour i avoids alone,
the adaptive share ``y_ij / b`` in realtime), ``D_ij >= Ds`` the distance kept (inflated
for stale data, :mod:`cbfswarm.agent.staleness`) and ``s_j`` the speed a non-cooperating
neighbour may still have (the robust row). A row whose distance or speed is inflated
gets an escape floor (its bound never below ``-ESCAPE_FRACTION`` times the largest
retreat rate the speed limit allows), and a row whose bound is at least the limit's
reach is pruned: it cannot bind (:mod:`cbfswarm.cbf`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import _validation
from cbfswarm.cbf import CertificateRows, FilterParams, SpeedLimit, no_bind_radius_m, pair_bound
from cbfswarm.errors import InvalidParameterError

__all__ = [
    "CHANGED_TOLERANCE_MPS",
    "DEFAULT_RESPONSIBILITY",
    "ESCAPE_FRACTION",
    "NO_BIND_MARGIN",
    "RobotRows",
    "RowKind",
    "RowTerms",
    "build_pair_rows",
    "search_radius_m",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_RESPONSIBILITY = 0.5
"""The half-shared split: each robot of a pair takes half of its row."""
ESCAPE_FRACTION = 0.5
"""Inside an inflated (stale) disc, the row asks for at least this fraction of the
largest retreat rate the speed limit allows."""
CHANGED_TOLERANCE_MPS = 1e-9
"""Below this ``||u - û||`` (m/s) a filtered command counts as unchanged."""
NO_BIND_MARGIN = 1e-9
"""Relative margin on the no-bind radius, so rounding at its boundary drops no row."""
BINDING_TOLERANCE = 1e-9
"""A row binds at a velocity when its slack is within this, relative to ``1 + |b|``."""


class RowKind(IntEnum):
    """What a row keeps the robot away from."""

    PAIR = 0
    """Another robot (a pair row, or this robot's share of one)."""
    OBSTACLE = 1
    """A static shape (taken whole: a wall does not move). Reserved."""


@dataclass(frozen=True)
class RowTerms:
    """Per-neighbour terms of one robot's pair rows (each ``(k,)``, in neighbour order).

    Attributes:
        responsibility: Share of each pair's row this robot takes, in [0, 1].
        safety_distance_m: Distance kept from each neighbour (m), each >= Ds; ``None``:
            Ds for all.
        neighbor_speed_mps: Speed bound of each neighbour that may move without
            cooperating (m/s, >= 0); ``None``: 0 for all (no robust rows).
    """

    responsibility: FloatArray
    safety_distance_m: FloatArray | None = None
    neighbor_speed_mps: FloatArray | None = None

    @classmethod
    def uniform(cls, count: int, responsibility: float = DEFAULT_RESPONSIBILITY) -> RowTerms:
        """Every neighbour at the same responsibility, Ds, no robust rows."""
        return cls(np.full(count, float(responsibility)))

    @property
    def count(self) -> int:
        """Number of neighbours k."""
        return len(self.responsibility)

    def with_responsibility(self, responsibility: ArrayLike) -> RowTerms:
        """The same terms with other responsibilities (e.g. realtime adaptive shares)."""
        return replace(self, responsibility=np.asarray(responsibility, dtype=np.float64))

    def take(self, index: IntArray) -> RowTerms:
        """The terms of the neighbours ``index`` (in that order)."""
        return RowTerms(
            self.responsibility[index],
            None if self.safety_distance_m is None else self.safety_distance_m[index],
            None if self.neighbor_speed_mps is None else self.neighbor_speed_mps[index],
        )

    def checked(self, count: int, safety_distance_m: float) -> RowTerms:
        """These terms validated for ``count`` neighbours (shapes, ranges).

        Raises:
            InvalidParameterError: a responsibility outside [0, 1], a distance below Ds
                or a negative speed.
            InvalidStateError: wrong shapes or non-finite values.
        """
        share = np.broadcast_to(np.asarray(self.responsibility, dtype=np.float64), (count,))
        if not np.all((share >= 0.0) & (share <= 1.0)):
            raise InvalidParameterError(
                "responsibility", self.responsibility, "each share must be in [0, 1]"
            )
        distance = self.safety_distance_m
        if distance is not None:
            distance = _validation.finite_array("safety_distance_m", distance, (count,))
            if np.any(distance < safety_distance_m):
                raise InvalidParameterError(
                    "safety_distance_m", distance, f"each must be >= Ds = {safety_distance_m}"
                )
        speed = self.neighbor_speed_mps
        if speed is not None:
            speed = _validation.finite_array("neighbor_speed_mps", speed, (count,))
            if np.any(speed < 0.0):
                raise InvalidParameterError("neighbor_speed_mps", speed, "must be >= 0")
        return RowTerms(np.array(share, dtype=np.float64), distance, speed)


@dataclass(frozen=True)
class RobotRows:
    """The rows ``normals @ u <= bounds`` one robot keeps at one step (pruned rows
    already gone), plus its speed limit. Built once per step (:func:`build_pair_rows`,
    :meth:`cbfswarm.agent.shares.AgentShares.step`); the solver, the certificate and the
    status all read this object.

    Attributes:
        normals: (k, 2) row normals (m): ``-2 (x_i - x_j)`` for pair rows.
        bounds: (k,) bounds (m^2/s).
        kind: (k,) :class:`RowKind` of each row.
        neighbor: (k,) index of each row's neighbour in the list the rows were built
            from (-1 for a row of no neighbour).
        responsibility: (k,) the share of the pair row each row stands for.
        safety_distance_m: (k,) the distance each row keeps (m).
        neighbor_speed_mps: (k,) the neighbour speed each row assumes (m/s).
        limit: The speed limit (its rows join every solve).
    """

    normals: FloatArray
    bounds: FloatArray
    kind: NDArray[np.int8]
    neighbor: IntArray
    responsibility: FloatArray
    safety_distance_m: FloatArray
    neighbor_speed_mps: FloatArray
    limit: SpeedLimit

    @classmethod
    def empty(cls, limit: SpeedLimit, safety_distance_m: float) -> RobotRows:
        """No rows but the speed limit."""
        return cls.of_pairs(np.zeros((0, 2)), np.zeros(0), limit, safety_distance_m)

    @classmethod
    def of_pairs(
        cls,
        normals: FloatArray,
        bounds: FloatArray,
        limit: SpeedLimit,
        safety_distance_m: float,
        neighbor: IntArray | None = None,
        responsibility: FloatArray | None = None,
    ) -> RobotRows:
        """Pair rows given as normals and bounds (at Ds, no robust term)."""
        k = len(bounds)
        return cls(
            np.asarray(normals, dtype=np.float64).reshape(k, 2),
            np.asarray(bounds, dtype=np.float64),
            np.full(k, RowKind.PAIR, dtype=np.int8),
            np.arange(k, dtype=np.int64) if neighbor is None else np.asarray(neighbor),
            np.full(k, np.nan) if responsibility is None else responsibility,
            np.full(k, float(safety_distance_m)),
            np.zeros(k),
            limit,
        )

    @property
    def count(self) -> int:
        """Number of rows k (the speed limit's not counted)."""
        return len(self.bounds)

    def joined(self, other: RobotRows) -> RobotRows:
        """These rows followed by ``other``'s (the same speed limit)."""
        return RobotRows(
            np.concatenate([self.normals, other.normals]),
            np.concatenate([self.bounds, other.bounds]),
            np.concatenate([self.kind, other.kind]),
            np.concatenate([self.neighbor, other.neighbor]),
            np.concatenate([self.responsibility, other.responsibility]),
            np.concatenate([self.safety_distance_m, other.safety_distance_m]),
            np.concatenate([self.neighbor_speed_mps, other.neighbor_speed_mps]),
            self.limit,
        )

    @property
    def impossible(self) -> bool:
        """Whether a row holds for no velocity at all: a zero normal with a negative
        bound (two robots at one point, closer than Ds). The 2-D projection skips zero
        rows, so the solvers check this first and brake."""
        zero = (self.normals[:, 0] == 0.0) & (self.normals[:, 1] == 0.0)
        return bool(np.any(zero & (self.bounds < 0.0)))

    def constraints(self) -> tuple[FloatArray, FloatArray]:
        """``(A (k + m, 2), b (k + m,))``: the rows, then the speed limit's ``m`` rows,
        in the order every solver takes them."""
        limit_normals, limit_bounds = self.limit.rows()
        return (
            np.ascontiguousarray(np.concatenate([self.normals, limit_normals])),
            np.concatenate([self.bounds, limit_bounds]),
        )

    def certificate(self) -> CertificateRows:
        """These rows as the certificate takes them: a batch of one, with the box and,
        under the disc limit, its polygon (:meth:`CertificateRows.within`)."""
        return CertificateRows(
            self.normals.reshape(1, -1, 2),
            self.bounds.reshape(1, -1),
            np.ones((1, self.count), dtype=bool),
            self.limit.alpha_mps,
        ).within(self.limit)

    def slack(self, velocity: FloatArray) -> FloatArray:
        """(k,) ``b - a u`` of every row at ``velocity`` (m^2/s; < 0: violated)."""
        return self.bounds - (self.normals[:, 0] * velocity[0] + self.normals[:, 1] * velocity[1])

    def binding(self, velocity: FloatArray) -> NDArray[np.bool_]:
        """(k,) rows that hold with equality at ``velocity`` (up to
        :data:`BINDING_TOLERANCE`)."""
        return self.slack(velocity) <= BINDING_TOLERANCE * (1.0 + np.abs(self.bounds))

    def violated(self, velocity: FloatArray) -> NDArray[np.bool_]:
        """(k,) rows that ``velocity`` breaks (strictly)."""
        return self.slack(velocity) < 0.0


@functools.lru_cache(maxsize=64)
def search_radius_m(params: FilterParams, sensing_radius_m: float = math.inf) -> float:
    """Neighbour search (and share exchange) radius (m): the sensing radius, capped by
    the no-bind radius at share 1/2 (:func:`cbfswarm.cbf.no_bind_radius_m`; beyond it
    neither a half row nor the central row can bind, so searching no farther leaves every
    robot's QP, and its solution, unchanged), with :data:`NO_BIND_MARGIN`."""
    return min(sensing_radius_m, no_bind_radius_m(params) * (1.0 + NO_BIND_MARGIN))


def build_pair_rows(
    params: FilterParams,
    position: FloatArray,
    neighbor_positions: FloatArray,
    terms: RowTerms,
    sensing_radius_m: float = np.inf,
) -> RobotRows:
    """The pair rows of the robot at ``position`` that can bind (validated terms).

    Args:
        params: Ds, gamma, alpha, class-K and speed limit.
        position: (2,) the robot's position (m).
        neighbor_positions: (k, 2) neighbour positions (m).
        terms: Each neighbour's responsibility, distance kept and speed bound
            (:meth:`RowTerms.checked` already applied).
        sensing_radius_m: Neighbours farther than this give no row (m).
    """
    offsets = position[None, :] - neighbor_positions
    distance_kept = (
        np.full(len(offsets), params.safety_distance_m)
        if terms.safety_distance_m is None
        else terms.safety_distance_m
    )
    rhs = pair_bound(offsets[:, 0], offsets[:, 1], distance_kept, params.gamma_per_s, params.cubic)
    bound = terms.responsibility * rhs
    normal = 2.0 * offsets
    distance = np.sqrt(np.einsum("jk,jk->j", offsets, offsets))
    limit = params.limit()
    # The largest value -normalᵀu takes over the speed limit.
    reach = limit.reach(normal)
    robust = np.zeros(len(bound), dtype=bool)
    speeds = np.zeros(len(bound)) if terms.neighbor_speed_mps is None else terms.neighbor_speed_mps
    if terms.neighbor_speed_mps is not None:
        bound = bound - speeds * 2.0 * distance
        robust = speeds > 0.0
    if terms.safety_distance_m is not None:
        robust |= terms.safety_distance_m > params.safety_distance_m
    if robust.any():
        bound = np.where(robust, np.maximum(bound, -ESCAPE_FRACTION * reach), bound)
    keep = np.flatnonzero((distance <= sensing_radius_m) & (bound < reach))
    return RobotRows(
        -normal[keep],
        bound[keep],
        np.full(len(keep), RowKind.PAIR, dtype=np.int8),
        keep.astype(np.int64),
        terms.responsibility[keep],
        distance_kept[keep],
        speeds[keep],
        limit,
    )
