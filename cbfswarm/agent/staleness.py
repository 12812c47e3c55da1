"""How an agent treats neighbours it cannot trust fully: stale poses and lost agents.

Each neighbour j in robot i's QP gets a distance to keep ``D_ij`` (m), a share of the
pair's row ``rho_ij`` and a speed bound ``s_j`` for a neighbour that may move without
cooperating (:class:`cbfswarm.agent.rows.RowTerms`). With ``v_max`` the fastest a robot
moves under its speed limit (``sqrt(2) alpha`` at the corner of the box ``|u|_inf <=
alpha``, ``alpha`` under the disc; every executed motion, unicycle chords included, keeps
the limit):

1. **Distance.** ``D_ij = Ds + v_max * w_j + e_i``, where ``w_j`` is how long j may have
   been moving since its pose was taken: its pose's age, except for a neighbour whose
   agent is gone (liveliness token withdrawn ``lost_for`` ago), which stops within
   ``motion_horizon_s`` of its last command (the driver-side watchdog; a Duckiebot stops
   about 1 s after its last command): ``w_j = max(0, age_j - max(0, lost_for -
   motion_horizon_s))``; and ``e_i`` covers the robot's own pose. An agent that predicts
   its own pose from its stamped pose with the commands it sent since
   (:mod:`cbfswarm.agent.prediction`: the realtime agent) knows its own motion, so
   ``e_i`` is only a bound on that prediction's error (``own_error_m``: transport delay
   of its commands, slip); without a prediction, ``e_i = v_max * age_i`` (``age_i`` the
   age of its own pose: it may have moved anywhere that far). The inflation is
   continuous in the age (in lockstep, ages are 0 and ``D_ij = Ds``); the neighbour is
   reported *stale* once its age (plus ``age_i`` without a prediction) exceeds
   ``stale_after_s``.
2. **Share.** ``rho_ij = 1/2`` (the half-shared row) while j's agent is alive and its
   pose is at most ``static_after_s`` old; otherwise ``rho_ij = 1``: j is an obstacle
   robot i avoids alone, and is never forgotten while it may still be there.
3. **Speed.** A neighbour taken with ``rho_ij = 1`` that may still be moving (no agent
   ever announced for it; its agent lost less than ``motion_horizon_s`` ago; or its
   agent alive but unheard, so its disc is still growing) gets ``s_j = v_max`` and the
   robust row ``-2 dᵀu_i <= gamma h - 2 ||d|| v_max``; one that has stopped (its agent
   lost longer than ``motion_horizon_s`` ago) is static, ``s_j = 0``.

Proof sketch (linear class-K, gamma * dt <= 1; single integrators, or unicycles through
the executed-motion certificate, :mod:`cbfswarm.agent.certificate`, whose chord obeys
the same rows). Let ``x̂_j`` be j's last pose and ``x̂_i`` i's own, predicted to the
moment its command takes effect. The true positions satisfy ``||x_j - x̂_j|| <= v_max *
w_j`` and ``||x_i - x̂_i|| <= e_i`` (the prediction error; ``v_max * age_i`` for the
stamped pose itself), so ``||x_i - x_j|| >= ||x̂_i - x̂_j|| - v_max w_j - e_i``: ``ĥ =
||x̂_i - x̂_j||^2 - D_ij^2 >= 0`` implies the true distance is at least Ds. Predicting
the own pose matters twice for unicycles: the own term shrinks from ``v_max * age_i``
(the robot could be anywhere that far) to the prediction's error, and the certificate
runs at the predicted heading, along the chord the wheels will actually drive. With
``rho_ij = 1`` and ``s_j`` bounding j's speed, ``dĥ/dt >= -2 dᵀ(u_i - u_j) >= -2 dᵀu_i -
2 ||d|| s_j``, so the robust row alone gives ``dĥ/dt >= -gamma ĥ`` whatever
j does: the single-robot CBF condition, which keeps ``ĥ >= 0`` forward invariant. With
``rho_ij = 1/2``, both agents are alive and each keeps its half of a row built from its
own, recent, view of the other; the inflation absorbs the difference between the two
views (each is at most ``v_max * age`` off). This is a sketch for continuous time, not a
proof for the discrete, delayed closed loop (for one step with fresh rows it is exact:
the executed-motion certificate's chain on ``ĥ``); the property tests and the
multi-process fault tests measure the margin it leaves. The realtime argument with
commands that expire is :mod:`cbfswarm.agent.timing`. Known gap: a *frozen* agent
(process stopped, session up until its lease expires) still counts as alive until Zenoh
withdraws its token; its robot stops at its last command's deadline where that is
enforced outside the agent (the simulator), but a Duckiebot whose whole agent process is
frozen coasts until its own stop (about 1 s), which nothing here covers (use a lease <=
1 s where that matters: ``--lease-ms``).

If robot i finds itself inside an inflated disc, or cannot out-run a neighbour that may
move, the row's bound is floored (:data:`cbfswarm.agent.rows.ESCAPE_FRACTION`):
the robot backs away at part of its top speed instead of facing an infeasible QP and
freezing next to a neighbour it cannot see.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import _validation
from cbfswarm.agent.rows import DEFAULT_RESPONSIBILITY, RowTerms
from cbfswarm.cbf import SPEED_LIMITS, SpeedLimit, SpeedLimitKind
from cbfswarm.errors import InvalidParameterError

__all__ = ["NeighborTrust", "StalenessPolicy"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class NeighborTrust:
    """What the policy decided for each neighbour (all arrays (k,)).

    Attributes:
        safety_distance_m: Distance to keep from each neighbour (m), >= Ds.
        responsibility: Share of each pair's row this robot takes, 1/2 or 1.
        neighbor_speed_mps: Speed bound of a neighbour that may move without
            cooperating (m/s): ``v_max`` or 0.
        stale: Whether the neighbour's pose (plus this robot's own) is older than
            ``stale_after_s``.
        uncooperative: Whether this robot takes the whole row.
    """

    safety_distance_m: FloatArray
    responsibility: FloatArray
    neighbor_speed_mps: FloatArray
    stale: BoolArray
    uncooperative: BoolArray

    @property
    def terms(self) -> RowTerms:
        """What the rows take from this decision (:class:`~cbfswarm.agent.rows.RowTerms`)."""
        return RowTerms(self.responsibility, self.safety_distance_m, self.neighbor_speed_mps)


@dataclass(frozen=True)
class StalenessPolicy:
    """Thresholds of the stale-data rule (see the module docstring for the rule).

    Attributes:
        safety_distance_m: Ds (m).
        max_speed_mps: alpha, the box bound on each velocity component (m/s); a robot
            moves at most ``sqrt(2) * alpha``.
        stale_after_s: Data older than this is reported stale (s); the inflation itself
            grows continuously with the age.
        static_after_s: Data older than this makes this robot take the neighbour's whole
            row (s).
        motion_horizon_s: How long a robot whose agent is gone may still be moving (s):
            its last command's hold time where the deadline is enforced outside the
            agent (the simulator), a Duckiebot's own stop (about 1 s) on hardware.
        speed_limit: ``box`` or ``disc``: the limit every executed motion keeps, whose
            corner gives the fastest a robot moves (:attr:`top_speed_mps`).
    """

    safety_distance_m: float
    max_speed_mps: float
    stale_after_s: float = 0.1
    static_after_s: float = 1.0
    motion_horizon_s: float = 1.0
    speed_limit: SpeedLimitKind = "box"

    def __post_init__(self) -> None:
        if self.speed_limit not in SPEED_LIMITS:
            raise InvalidParameterError(
                "speed_limit", self.speed_limit, f"must be one of {SPEED_LIMITS}"
            )
        _validation.positive("safety_distance_m", self.safety_distance_m)
        _validation.positive("max_speed_mps", self.max_speed_mps)
        _validation.positive("stale_after_s", self.stale_after_s)
        _validation.positive("static_after_s", self.static_after_s)
        _validation.non_negative("motion_horizon_s", self.motion_horizon_s)
        if self.static_after_s < self.stale_after_s:
            raise InvalidParameterError(
                "static_after_s",
                self.static_after_s,
                f"must be >= stale_after_s = {self.stale_after_s}",
            )

    @property
    def top_speed_mps(self) -> float:
        """Fastest a robot moves under its speed limit (m/s): ``sqrt(2) alpha`` at the
        box's corner, ``alpha`` under the disc (:meth:`SpeedLimit.top_speed_mps`)."""
        return SpeedLimit(self.speed_limit, self.max_speed_mps).top_speed_mps

    def assess(
        self,
        ages_s: ArrayLike,
        own_age_s: float = 0.0,
        cooperative: ArrayLike | None = None,
        lost_for_s: ArrayLike | None = None,
        own_error_m: float | None = None,
    ) -> NeighborTrust:
        """Distances, shares and speed bounds for neighbours whose poses are ``ages_s``
        old.

        Args:
            ages_s: (k,) age of each neighbour's pose (s).
            own_age_s: Age of this robot's own pose (s); ignored with ``own_error_m``.
            cooperative: (k,) whether each neighbour's agent is known to be alive and
                taking its half; default all.
            lost_for_s: (k,) time since each neighbour's liveliness token was withdrawn
                (s), NaN for a neighbour whose agent was never lost (alive, or never
                announced); default none lost.
            own_error_m: The own pose was predicted to now (:mod:`cbfswarm.agent.prediction`)
                and is this close to the truth (m): the own term of the distance, in
                place of ``v_max * own_age_s``. ``None``: no prediction.
        """
        ages = np.maximum(_validation.finite_array("ages_s", ages_s, (None,)), 0.0)
        count = len(ages)
        own_age = _validation.non_negative("own_age_s", own_age_s)
        own_term_m = self.top_speed_mps * own_age
        if own_error_m is not None:
            own_term_m = _validation.non_negative("own_error_m", own_error_m)
            own_age = 0.0  # the own pose is as good as new, up to its error
        alive = (
            np.ones(count, dtype=bool)
            if cooperative is None
            else np.asarray(cooperative, dtype=bool).reshape(count)
        )
        lost_for = (
            np.full(count, np.nan)
            if lost_for_s is None
            else np.asarray(lost_for_s, dtype=np.float64).reshape(count)
        )
        lost = ~alive & np.isfinite(lost_for)
        stopped_for = np.where(lost, np.maximum(lost_for - self.motion_horizon_s, 0.0), 0.0)
        moving_s = np.maximum(ages - stopped_for, 0.0)
        distance = self.safety_distance_m + self.top_speed_mps * moving_s + own_term_m
        combined = ages + own_age
        stale = combined > self.stale_after_s
        uncooperative = ~alive | (combined > self.static_after_s)
        responsibility = np.where(uncooperative, 1.0, DEFAULT_RESPONSIBILITY)
        # Still moving: never announced, lost within the horizon, or alive but unheard.
        still_moving = uncooperative & ~(lost & (lost_for >= self.motion_horizon_s))
        speed = np.where(still_moving, self.top_speed_mps, 0.0)
        return NeighborTrust(distance, responsibility, speed, stale, uncooperative)
