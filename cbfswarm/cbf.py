"""Shared pieces of the CBF filters: parameters, class-K functions, pair rows, pruning.

Notation (the seed paper, eqs. 3-10): robot i at planar position x_i (m, world frame)
wants velocity û_i (m/s). For a pair, d = x_i - x_j and the barrier is

    h_ij = ||d||^2 - Ds^2                                    (m^2)

Its time derivative under single-integrator motion is -2 dᵀu_i + 2 dᵀu_j, and the CBF
condition keeps it above -gamma * kappa(h_ij). With the box |u_i|_inf <= alpha, the
largest value the left-hand side can take is 4 * alpha * ||d||_1 (centralized row) or
2 * alpha * ||d||_1 (one robot's half), which gives the exact pruning rules below: a row
whose right-hand side is at least that large is implied by the box, so dropping it leaves
the feasible set, and therefore the optimum, unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation
from cbfswarm.errors import InvalidParameterError

__all__ = [
    "CertificateRows",
    "ClassK",
    "FilterParams",
    "FilterStatus",
    "class_k_value",
    "look_ahead_points",
    "no_bind_radius_m",
    "pad_robot_rows",
    "safe_sensing_radius_m",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

BARRIER_ROUNDING_M2 = 1e-8
"""Barrier values in (-this, 0) are rounding noise and read as 0 (m^2)."""


class ClassK(StrEnum):
    """Extended class-K function kappa applied to the barrier value h."""

    LINEAR = "linear"
    """kappa(h) = h (the seed paper)."""
    CUBIC = "cubic"
    """kappa(h) = h^3 (the Robotarium's barrier certificates)."""


class FilterStatus(StrEnum):
    """Outcome of one filter call."""

    OPTIMAL = "optimal"
    """The QP was solved; the velocity is its optimum."""
    INFEASIBLE = "infeasible"
    """No velocity satisfies the rows; the robot brakes (zero velocity)."""
    SOLVER_FAILED = "solver_failed"
    """The solver did not converge; the robot brakes (zero velocity)."""
    NO_ANSWER = "no_answer"
    """The centralized filter did not answer in time; the robot brakes (zero velocity)."""


def class_k_value(h: FloatArray | float, kind: ClassK) -> FloatArray:
    """kappa(h) for barrier values ``h`` (m^2); returns m^2 (linear) or m^6 (cubic)."""
    h_arr = np.asarray(h, dtype=np.float64)
    if kind is ClassK.LINEAR:
        return h_arr
    return h_arr * h_arr * h_arr


@dataclass(frozen=True)
class FilterParams:
    """Parameters shared by the centralized and the decentralized filter.

    Attributes:
        safety_distance_m: Ds, the centre-to-centre distance every pair must keep (m).
        gamma_per_s: CBF gain gamma (1/s for the linear class-K function). In discrete
            time with step dt, single-integrator robots keep h >= 0 exactly whenever
            gamma * dt <= 1; the seed's "per-step" gamma equals gamma_per_s * dt.
        max_speed_mps: alpha, the bound on each velocity component, |u|_inf <= alpha (m/s).
        class_k: Which class-K function multiplies gamma.
    """

    safety_distance_m: float
    gamma_per_s: float
    max_speed_mps: float
    class_k: ClassK = ClassK.LINEAR

    def __post_init__(self) -> None:
        _validation.positive("safety_distance_m", self.safety_distance_m)
        _validation.positive("gamma_per_s", self.gamma_per_s)
        _validation.positive("max_speed_mps", self.max_speed_mps)
        try:
            kind = ClassK(self.class_k)
        except ValueError:
            raise InvalidParameterError(
                "class_k", self.class_k, f"must be one of {[k.value for k in ClassK]}"
            ) from None
        object.__setattr__(self, "class_k", kind)

    def pair_terms(
        self, offsets: FloatArray, safety_distance_m: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Barrier data for offsets d = x_i - x_j of shape (..., 2).

        Args:
            offsets: (..., 2) offsets d (m).
            safety_distance_m: Per-pair distance to keep, broadcast against
                ``offsets[..., 0]`` (m); default Ds. Larger values are used for
                neighbours whose pose is stale (see :mod:`cbfswarm.agent.staleness`).

        Returns:
            (normal, rhs): ``normal = 2 d`` (so a robot's own row reads
            ``-normalᵀ u_i <= share * rhs``) and ``rhs = gamma * kappa(h)``.
        """
        distance = self.safety_distance_m if safety_distance_m is None else safety_distance_m
        h = offsets[..., 0] ** 2 + offsets[..., 1] ** 2 - np.square(distance)
        # A pair held at exactly Ds drifts to h = -1e-17 by rounding; reading that as a
        # violation would make the QP spuriously infeasible.
        h = np.where((h < 0.0) & (h > -BARRIER_ROUNDING_M2), 0.0, h)
        return 2.0 * offsets, self.gamma_per_s * class_k_value(h, self.class_k)


def look_ahead_points(
    positions: FloatArray, headings_rad: FloatArray, distance_m: float
) -> FloatArray:
    """(N, 2) points ``distance_m`` ahead of each robot along its heading (m): what the
    near-identity mapper steers, and what the filter then keeps apart."""
    return positions + distance_m * np.column_stack([np.cos(headings_rad), np.sin(headings_rad)])


def no_bind_radius_m(params: FilterParams, share: float = 0.5) -> float:
    """Distance beyond which a robot's own half row can never bind (m).

    A half row ``-2dᵀu_i <= share * gamma * kappa(h)`` is implied by the box when
    ``share * gamma * kappa(||d||^2 - Ds^2) >= 2 alpha ||d||_1``; since ||d||_1 <= sqrt(2)||d||,
    it suffices that ``share * gamma * kappa(r^2 - Ds^2) >= 2 sqrt(2) alpha r``. The
    returned r is the smallest such radius (found by bisection for the cubic kappa). A
    sensing radius at least this large makes each local solution equal to what the same
    half-shared rows give with every robot included.
    """
    _validation.positive("share", share)
    alpha = params.max_speed_mps
    ds = params.safety_distance_m

    def slack(r: float) -> float:
        h = r * r - ds * ds
        return share * params.gamma_per_s * float(class_k_value(h, params.class_k)) - (
            2.0 * math.sqrt(2.0) * alpha * r
        )

    if params.class_k is ClassK.LINEAR:
        # share*gamma*(r^2 - Ds^2) = c r with c = 2 sqrt(2) alpha; positive root.
        c = 2.0 * math.sqrt(2.0) * alpha / (share * params.gamma_per_s)
        return 0.5 * (c + math.sqrt(c * c + 4.0 * ds * ds))
    lo, hi = ds, ds + 1.0
    while slack(hi) < 0.0:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if slack(mid) < 0.0 else (lo, mid)
    return hi


def safe_sensing_radius_m(params: FilterParams, dt_s: float, latency_s: float = 0.0) -> float:
    """Smallest sensing radius that keeps robots safe (m).

    Two robots that do not see each other each move at most sqrt(2) alpha per second
    (the box's corner), so their distance shrinks by at most 2 sqrt(2) alpha (dt + latency)
    before either can react. If their distance exceeds ``Ds + 2 sqrt(2) alpha (dt +
    latency)``, it is still above Ds when they next see each other, and from there the
    half-shared rows keep h >= 0 (single integrator, gamma * dt <= 1).
    """
    _validation.positive("dt_s", dt_s)
    _validation.non_negative("latency_s", latency_s)
    return params.safety_distance_m + 2.0 * math.sqrt(2.0) * params.max_speed_mps * (
        dt_s + latency_s
    )


@dataclass(frozen=True)
class CertificateRows:
    """Each robot's own rows ``A[i, k] w <= b[i, k]`` on its own velocity, padded to a
    common width (``used`` marks the real rows), plus the box ``|w|_inf <= box_mps``.

    The rows a robot must keep by itself for the pair rows to hold: its half of each
    decentralized row, or its share of each centralized one (see
    :mod:`cbfswarm.agent.certificate`, which certifies executed unicycle motion against
    them).

    Attributes:
        A: (N, K, 2) row normals, ``-2 (x_i - x_j)`` (m).
        b: (N, K) bounds (m^2/s: the robot's share of ``gamma * kappa(h_ij)``).
        used: (N, K) which slots hold a row.
        box_mps: alpha, the bound on each velocity component (m/s).
    """

    A: FloatArray
    b: FloatArray
    used: BoolArray
    box_mps: float

    @property
    def count(self) -> int:
        """Number of robots N."""
        return int(self.b.shape[0])

    def of_robot(self, index: int) -> tuple[FloatArray, FloatArray]:
        """Robot ``index``'s real rows: ``A (k, 2)``, ``b (k,)``."""
        keep = self.used[index]
        return self.A[index, keep], self.b[index, keep]


def pad_robot_rows(
    count: int,
    owner: NDArray[np.int64],
    normal: FloatArray,
    bound: FloatArray,
    box_mps: float,
) -> CertificateRows:
    """Rows given as a flat list (row ``r`` belongs to robot ``owner[r]``) in the padded
    per-robot form; each robot's rows keep their order in the list."""
    order = np.argsort(owner, kind="stable")
    owner, normal, bound = owner[order], normal[order], bound[order]
    per_robot = np.bincount(owner, minlength=count)
    width = int(per_robot.max()) if len(owner) else 0
    starts = np.concatenate([[0], np.cumsum(per_robot)[:-1]]).astype(np.int64)
    slot = np.arange(len(owner)) - starts[owner]
    A = np.zeros((count, width, 2))
    b = np.zeros((count, width))
    used = np.zeros((count, width), dtype=bool)
    A[owner, slot] = normal
    b[owner, slot] = bound
    used[owner, slot] = True
    return CertificateRows(A, b, used, float(box_mps))
