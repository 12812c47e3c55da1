"""How an agent treats neighbours it cannot trust fully: stale poses and lost agents.

Each neighbour j in robot i's QP gets a distance to keep ``D_ij`` (m) and a share of
the pair's row ``rho_ij`` (:meth:`cbfswarm.agent.local_cbf.LocalFilter.filter`). With
``v_max = sqrt(2) * alpha`` (the fastest a robot moves under the box ``|u|_inf <=
alpha``) and ``a = age_j + age_i`` (how old the neighbour's pose is, plus how old the
robot's own pose is, s):

1. **Fresh** (``a <= stale_after_s``): ``D_ij = Ds``, ``rho_ij = 1/2``; the ordinary
   half-shared row. The small latency below the threshold is covered by the sensing
   radius margin (:func:`cbfswarm.cbf.safe_sensing_radius_m`).
2. **Stale** (``stale_after_s < a``): ``D_ij = Ds + v_max * min(a, horizon)`` with
   ``horizon = static_after_s + motion_horizon_s``. Each robot of the pair may have
   moved at most ``v_max * age`` since its pose was measured, so keeping the *measured*
   positions ``D_ij`` apart keeps the true positions at least Ds apart.
3. **Static obstacle** (``a > static_after_s``, or the neighbour's agent is known to be
   gone: its liveliness token was withdrawn, or it never declared one): ``rho_ij = 1``.
   The neighbour is not assumed to take its half any more; robot i alone keeps the
   whole row against the neighbour's last pose (inflated as in 2 when that pose is
   old). It is never forgotten while it may still be there.

Proof sketch (single integrator, linear class-K, gamma * dt <= 1). Let ``x̂_j`` be the
last pose of j, taken ``age_j`` ago, and ``x̂_i`` robot i's own last pose. The true
positions satisfy ``||x_j - x̂_j|| <= v_max * age_j`` and ``||x_i - x̂_i|| <= v_max *
age_i``, so ``||x_i - x_j|| >= ||x̂_i - x̂_j|| - v_max * a``. Hence ``ĥ = ||x̂_i - x̂_j||^2
- D_ij^2 >= 0`` implies the true distance is at least Ds while ``a`` stays below the
horizon. In case 3, j either stands still (its agent is gone: the driver-side watchdog
stops its wheels within ``motion_horizon_s`` of its last command, as a Duckiebot does
after about 1 s) or its motion is covered by the inflation; robot i then enforces the
full CBF row ``-2 dᵀ u_i <= gamma * ĥ`` alone, the single-robot CBF condition for a
static obstacle, which keeps ``ĥ >= 0`` forward invariant by itself. In case 2 both
robots are alive and each keeps its half of a row built with the same inflated
distance against the pose it has of the other; the inflation is what absorbs the
disagreement between their two views. This is a sketch, not a proof for the discrete,
delayed closed loop: the multi-process fault tests measure the margin it leaves.

If robot i finds itself inside an inflated disc (``ĥ < 0`` because the disc grew), the
row's bound is floored (:data:`cbfswarm.agent.local_cbf.ESCAPE_FRACTION`): the robot is
asked to back away at part of its top speed instead of facing an infeasible QP and
freezing next to a neighbour it cannot see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import _validation
from cbfswarm.agent.local_cbf import DEFAULT_RESPONSIBILITY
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
        stale: Whether the neighbour's distance is inflated.
        uncooperative: Whether this robot takes the whole row (static obstacle).
    """

    safety_distance_m: FloatArray
    responsibility: FloatArray
    stale: BoolArray
    uncooperative: BoolArray


@dataclass(frozen=True)
class StalenessPolicy:
    """Thresholds of the stale-data rule (see the module docstring for the rule).

    Attributes:
        safety_distance_m: Ds (m).
        max_speed_mps: alpha, the box bound on each velocity component (m/s); a robot
            moves at most ``sqrt(2) * alpha``.
        stale_after_s: Data older than this inflates the pair's distance (s).
        static_after_s: Data older than this makes the neighbour a static obstacle
            taken with full responsibility (s).
        motion_horizon_s: How long a robot that is no longer heard may still be moving
            (its driver's watchdog; a Duckiebot stops about 1 s after its last
            command), which caps the inflation at ``v_max * (static_after_s +
            motion_horizon_s)`` (s).
    """

    safety_distance_m: float
    max_speed_mps: float
    stale_after_s: float = 0.1
    static_after_s: float = 1.0
    motion_horizon_s: float = 1.0

    def __post_init__(self) -> None:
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
        """Fastest a robot moves under the box (m/s)."""
        return math.sqrt(2.0) * self.max_speed_mps

    @property
    def max_inflation_m(self) -> float:
        """Largest amount a neighbour's distance is inflated by (m)."""
        return self.top_speed_mps * (self.static_after_s + self.motion_horizon_s)

    def assess(
        self,
        ages_s: ArrayLike,
        own_age_s: float = 0.0,
        cooperative: ArrayLike | None = None,
    ) -> NeighborTrust:
        """Distances and shares for neighbours whose poses are ``ages_s`` old.

        Args:
            ages_s: (k,) age of each neighbour's pose (s).
            own_age_s: Age of this robot's own pose (s).
            cooperative: (k,) whether each neighbour's agent is known to be alive and
                taking its half; default all.
        """
        ages = _validation.finite_array("ages_s", ages_s, (None,))
        count = len(ages)
        own_age = _validation.non_negative("own_age_s", own_age_s)
        combined = np.maximum(ages, 0.0) + own_age
        stale = combined > self.stale_after_s
        inflation = self.top_speed_mps * np.minimum(
            combined, self.static_after_s + self.motion_horizon_s
        )
        distance = np.where(stale, self.safety_distance_m + inflation, self.safety_distance_m)
        alive = (
            np.ones(count, dtype=bool)
            if cooperative is None
            else np.asarray(cooperative, dtype=bool).reshape(count)
        )
        uncooperative = ~alive | (combined > self.static_after_s)
        responsibility = np.where(uncooperative, 1.0, DEFAULT_RESPONSIBILITY)
        return NeighborTrust(distance, responsibility, stale, uncooperative)
