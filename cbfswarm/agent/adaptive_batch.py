"""Adaptive responsibility for a whole in-process swarm: one call per tick.

The batched twin of :class:`cbfswarm.agent.shares.AgentShares` (the algorithm, its
proof and its notation are in :mod:`cbfswarm.agent.shares`): the same scalar kernels
(:mod:`cbfswarm.agent._share_kernels`) over every pair of the swarm in one compiled
call, with the pair state (messages, duals, targets) kept between calls. N agents in
lockstep reproduce its trajectory.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import _validation
from cbfswarm.agent import _kernels
from cbfswarm.agent import _share_kernels as sk
from cbfswarm.agent.rows import CHANGED_TOLERANCE_MPS
from cbfswarm.agent.shares import (
    ShareConfig,
    anchor_kappa,
    exchange_radius_m,
    sorted_ids,
)
from cbfswarm.cbf import CertificateRows, ClassK, FilterParams, FilterStatus, pad_robot_rows
from cbfswarm.errors import InvalidParameterError, InvalidStateError

__all__ = ["AdaptiveBatchResult", "AdaptiveLocalFilter"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class AdaptiveBatchResult:
    """One tick of adaptive responsibility for N robots.

    Attributes:
        velocities: (N, 2) executed velocities (m/s).
        status: (N,) :class:`FilterStatus` values (as ``str``).
        active_rows: (N,) rows binding at the velocity or violated by the desired one
            (the deadlock rule's input).
        rows: (N,) neighbour rows in each robot's executed QP.
        modified: (N,) whether each robot's command changed.
        solve_time_s: Wall time of the tick (s).
        plans: (N, 2) ADMM iterates (m/s).
        pairs: Pairs in the exchange set.
        messages: Scalars sent this tick (two per exchange pair: one per neighbour).
        fallbacks: Pair sides that took their lower end (no message for the last tick).
        max_pair_excess: Largest ``(y_ij + y_ji - b) / (1 + |b|)`` (must be <= 0).
        min_anchor_slack: Smallest ``b - lo_ij - lo_ji`` (anchored range; >= 0).
        share_rows: Every robot's own rows ``-2 (x_i - x_j)ᵀw <= y_ij`` with its share
            ``y_ij`` of each exchange pair (``y_ij + y_ji <= b``), pruned ones included:
            what a unicycle's executed motion is certified against
            (:mod:`cbfswarm.agent.certificate`; pairs beyond the exchange radius are
            covered by the box, as the filter's own argument).
    """

    velocities: FloatArray
    status: NDArray[np.str_]
    active_rows: NDArray[np.int64]
    rows: NDArray[np.int64]
    modified: NDArray[np.bool_]
    solve_time_s: float
    plans: FloatArray
    pairs: int
    messages: int
    fallbacks: int
    max_pair_excess: float
    min_anchor_slack: float
    share_rows: CertificateRows

    @property
    def infeasible_count(self) -> int:
        """Robots whose QP had no solution (and that brake)."""
        return int(np.count_nonzero(self.status == FilterStatus.INFEASIBLE.value))


class AdaptiveLocalFilter:
    """Decentralized filter with adaptive responsibility, for every robot at once.

    Stateful: call :meth:`filter_batch` once per tick, in order; :meth:`reset` before a
    new run.

    Args:
        params: Filter parameters (class-K and speed limit included).
        dt_s: Control period (s).
        config: Range (resolved), rho, what to execute.
        sensing_radius_m: Neighbours beyond are not sensed (m).
        robot_ids: Ids in index order; pairs are taken in id order, as agents take them
            (default: the index order).
        compiled: Use numba (default: when installed).
        drop_probability: Each directed message is lost with this probability (tests
            the fallback; a late message is a lost one for its tick).
        seed: Seed of the losses.
    """

    def __init__(
        self,
        params: FilterParams,
        dt_s: float,
        config: ShareConfig | None = None,
        sensing_radius_m: float = math.inf,
        robot_ids: Sequence[str] | None = None,
        compiled: bool | None = None,
        drop_probability: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.params = params
        self.dt_s = _validation.positive("dt_s", dt_s)
        self.config = config or ShareConfig()
        self.sensing_radius_m = _validation.positive_or_inf("sensing_radius_m", sensing_radius_m)
        self.robot_ids = None if robot_ids is None else tuple(robot_ids)
        self._rank = None if self.robot_ids is None else sorted_ids(self.robot_ids)
        self.compiled = _kernels.AVAILABLE if compiled is None else bool(compiled)
        if self.compiled and not _kernels.AVAILABLE:
            raise InvalidParameterError("compiled", compiled, "numba is not installed")
        if not 0.0 <= drop_probability < 1.0:
            raise InvalidParameterError("drop_probability", drop_probability, "must be in [0, 1)")
        self.drop_probability = drop_probability
        self.seed = seed
        limit = params.limit()
        self._limit_normals, self._limit_bounds = limit.rows()
        self._vertices = limit.vertices()
        self._disc = limit.kind == "disc"
        self.radius_m = exchange_radius_m(params, self.sensing_radius_m)
        self._kappa = anchor_kappa(params, dt_s)
        self.reset()

    def reset(self) -> None:
        """Forget the pair state and the previous positions (a new run)."""
        self._keys = np.zeros(0, dtype=np.int64)
        empty = np.zeros(0)
        self._q_lo = self._q_hi = self._w_lo = self._w_hi = self._s_lo = self._s_hi = empty
        self._got_lo = self._got_hi = np.zeros(0, dtype=np.bool_)
        self._previous: FloatArray | None = None
        self._rng = np.random.default_rng(self.seed)
        self.messages = 0
        self.fallbacks = 0
        self.dropped = 0
        self.max_pair_excess = -math.inf
        self.min_anchor_slack = math.inf

    def filter_batch(
        self,
        positions: ArrayLike,
        desired: ArrayLike,
        velocity_prev: ArrayLike | None = None,
    ) -> AdaptiveBatchResult:
        """One tick for N robots.

        Args:
            positions: (N, 2) positions (m).
            desired: (N, 2) desired velocities (m/s).
            velocity_prev: (N, 2) each robot's velocity over the last tick (m/s), for
                the anchored range; default ``(x^t - x^{t-1}) / dt`` from the previous
                call's positions (zero at the first call).
        """
        started = time.perf_counter()
        positions_a = _validation.finite_array("positions", positions, (None, 2))
        count = len(positions_a)
        desired_a = _validation.finite_array("desired", desired, (count, 2))
        if self.robot_ids is not None and len(self.robot_ids) != count:
            raise InvalidStateError("positions", f"expected {len(self.robot_ids)} robots", (count,))
        if velocity_prev is not None:
            velocity = _validation.finite_array("velocity_prev", velocity_prev, (count, 2))
        elif self._previous is None or len(self._previous) != count:
            velocity = np.zeros((count, 2))
        else:
            velocity = (positions_a - self._previous) / self.dt_s
        if self._previous is not None and len(self._previous) != count:
            self.reset()
        rank = self._rank if self._rank is not None else np.arange(count, dtype=np.int64)
        params = self.params
        out = sk.adaptive_step(
            sk.contiguous(positions_a),
            sk.contiguous(desired_a),
            sk.contiguous(velocity),
            sk.contiguous(rank, np.int64),
            params.safety_distance_m,
            params.gamma_per_s,
            params.class_k is ClassK.CUBIC,
            params.max_speed_mps,
            self._disc,
            self.config.share_range == "anchor",
            self._kappa,
            self.config.rho,
            self.radius_m,
            self._limit_normals,
            self._limit_bounds,
            self._vertices,
            self._keys,
            self._q_lo,
            self._q_hi,
            self._w_lo,
            self._w_hi,
            self._s_lo,
            self._s_hi,
            self._got_lo,
            self._got_hi,
            self.config.execute == "plan",
            self.config.relaxation,
            compiled=self.compiled,
        )
        (velocities, feasible, rows, blocked, plans, keys, q_lo, q_hi, w_lo, w_hi, s_lo, s_hi) = (
            out[:12]
        )
        fallbacks, max_excess, min_slack = int(out[12]), float(out[13]), float(out[14])
        row_start, row_normal, row_share = out[15], out[16], out[17]
        pairs = len(keys)
        self._keys, self._q_lo, self._q_hi = keys, q_lo, q_hi
        self._w_lo, self._w_hi, self._s_lo, self._s_hi = w_lo, w_hi, s_lo, s_hi
        if self.drop_probability > 0.0:
            self._got_lo = self._rng.random(pairs) >= self.drop_probability
            self._got_hi = self._rng.random(pairs) >= self.drop_probability
            self.dropped += int(pairs * 2 - self._got_lo.sum() - self._got_hi.sum())
        else:
            self._got_lo = np.ones(pairs, dtype=np.bool_)
            self._got_hi = np.ones(pairs, dtype=np.bool_)
        self._previous = positions_a.copy()
        self.messages += 2 * pairs
        self.fallbacks += fallbacks
        self.max_pair_excess = max(self.max_pair_excess, max_excess)
        self.min_anchor_slack = min(self.min_anchor_slack, min_slack)
        status = np.where(feasible, FilterStatus.OPTIMAL.value, FilterStatus.INFEASIBLE.value)
        return AdaptiveBatchResult(
            velocities=velocities,
            status=status,
            active_rows=blocked,
            rows=rows,
            modified=np.linalg.norm(velocities - desired_a, axis=1) > CHANGED_TOLERANCE_MPS,
            solve_time_s=time.perf_counter() - started,
            plans=plans,
            pairs=pairs,
            messages=2 * pairs,
            fallbacks=fallbacks,
            max_pair_excess=max_excess,
            min_anchor_slack=min_slack,
            share_rows=pad_robot_rows(
                count,
                np.repeat(np.arange(count, dtype=np.int64), np.diff(row_start)),
                row_normal,
                row_share,
                params.max_speed_mps,
            ),
        )
