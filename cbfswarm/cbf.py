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

Speed limit (:class:`SpeedLimit`): the seed's box ``|u|_inf <= alpha`` (``box``, the
default), or the disc ``||u|| <= alpha`` a robot's forward-speed limit really is
(``disc``), as an inner regular polygon with :data:`DISC_SIDES` sides whose vertices lie
on the circle (so the axes are driven at full speed; every edge is at distance
``alpha cos(pi / sides)``, 0.9952 alpha for 32 sides). The polygon's rows are exact in
both solvers; the pruning bound ``reach`` uses the circumscribed disc
(``alpha ||n||``), an upper bound, so pruning stays exact. The box lets a robot drive
diagonally at up to sqrt(2) alpha, the disc never above alpha.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation
from cbfswarm.errors import InvalidParameterError

__all__ = [
    "DISC_SIDES",
    "SPEED_LIMITS",
    "CertificateRows",
    "ClassK",
    "FilterParams",
    "FilterStatus",
    "SpeedLimit",
    "SpeedLimitKind",
    "class_k_value",
    "limit_reach",
    "look_ahead_points",
    "no_bind_radius_m",
    "pad_robot_rows",
    "pair_bound",
    "safe_sensing_radius_m",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

BARRIER_ROUNDING_M2 = 1e-8
"""Barrier values in (-this, 0) are rounding noise and read as 0 (m^2)."""

SpeedLimitKind = Literal["box", "disc"]
SPEED_LIMITS: tuple[SpeedLimitKind, ...] = ("box", "disc")
DISC_SIDES = 32
"""Sides of the inner polygon that stands for the disc ``||u|| <= alpha``."""


@dataclass(frozen=True)
class SpeedLimit:
    """Per-robot speed limit as rows ``L u <= l`` (a convex polygon around 0).

    Attributes:
        kind: ``box`` (``|u|_inf <= alpha``, the seed's eq. 9) or ``disc``
            (``||u|| <= alpha``: an inner regular polygon, vertex k at angle
            ``2 pi k / sides``, so the axes are driven at full speed).
        alpha_mps: alpha (m/s).
        sides: Sides of the disc's polygon (>= 8); unused for the box.
    """

    kind: SpeedLimitKind = "box"
    alpha_mps: float = 0.2
    sides: int = DISC_SIDES

    def __post_init__(self) -> None:
        if self.kind not in SPEED_LIMITS:
            raise InvalidParameterError("speed_limit", self.kind, f"must be one of {SPEED_LIMITS}")
        _validation.positive("alpha_mps", self.alpha_mps)
        if not isinstance(self.sides, int) or self.sides < 8:
            raise InvalidParameterError("sides", self.sides, "must be an integer >= 8")

    def rows(self) -> tuple[FloatArray, FloatArray]:
        """(L (m, 2), l (m,)): the limit as rows ``L u <= l`` (the box: +x, -x, +y, -y)."""
        if self.kind == "box":
            normals = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
            return normals, np.full(4, self.alpha_mps)
        sides = self.sides
        middle = 2.0 * np.pi * (np.arange(sides) + 0.5) / sides  # edge normals
        normals = np.column_stack([np.cos(middle), np.sin(middle)])
        return normals, np.full(sides, self.alpha_mps * math.cos(math.pi / sides))

    def vertices(self) -> FloatArray:
        """(m, 2) vertices, counter-clockwise (m/s)."""
        a = self.alpha_mps
        if self.kind == "box":
            return np.array([[a, -a], [a, a], [-a, a], [-a, -a]], dtype=np.float64)
        angle = 2.0 * np.pi * np.arange(self.sides) / self.sides
        return np.column_stack([a * np.cos(angle), a * np.sin(angle)])

    def reach(self, normal: FloatArray) -> FloatArray:
        """The largest ``normalᵀu`` over the limit, for normals (..., 2)
        (:func:`limit_reach`)."""
        return np.asarray(
            limit_reach(normal[..., 0], normal[..., 1], self.alpha_mps, self.kind == "disc")
        )

    def corner_factor(self) -> float:
        """``||u|| <= corner_factor * alpha`` over the limit (sqrt 2 for the box, 1 for
        the disc): the fastest a robot moves is ``corner_factor * alpha``."""
        return math.sqrt(2.0) if self.kind == "box" else 1.0

    @property
    def top_speed_mps(self) -> float:
        """The fastest a robot moves under the limit (m/s)."""
        return self.corner_factor() * self.alpha_mps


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


def pair_bound(dx, dy, safety_distance_m, gamma_per_s, cubic, rounding=BARRIER_ROUNDING_M2):
    """``gamma kappa(h)``, ``h = dx^2 + dy^2 - D^2``: the right side of a pair row.

    The one place the formula is written: plain Python on floats or numpy arrays (the
    numpy rows of :mod:`cbfswarm.agent.rows`), and compiled by numba for the kernels of
    :mod:`cbfswarm.agent._kernels` and :mod:`cbfswarm.agent._share_kernels`, so every
    path rounds alike. A barrier in ``(-rounding, 0)`` reads as 0: a pair held at
    exactly D drifts to ``h = -1e-17`` by rounding, and reading that as a violation would
    make the QP spuriously infeasible. ``cubic``: ``kappa(h) = h^3``, else ``h``.
    """
    h = dx * dx + dy * dy - safety_distance_m * safety_distance_m
    # Branch-free, so the same code runs on arrays and compiled scalars (h - h = +0).
    h = h - h * ((h < 0.0) & (h > -rounding))
    return gamma_per_s * (h * h * h if cubic else h)


def limit_reach(n0, n1, alpha_mps, disc):
    """The largest ``nᵀu`` over the speed limit for normals ``(n0, n1)``: exact for the
    box (``alpha ||n||_1``), the circumscribed disc's ``alpha ||n||`` for the disc (an
    upper bound, so pruning with it stays exact). Floats or arrays; numba compiles it
    for the kernels (the one place the formula is written)."""
    if disc:
        return alpha_mps * np.sqrt(n0 * n0 + n1 * n1)
    return alpha_mps * (np.abs(n0) + np.abs(n1))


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
        max_speed_mps: alpha (m/s): the bound on each velocity component
            (``|u|_inf <= alpha``, the box) or on the speed (``||u|| <= alpha``, the disc).
        class_k: Which class-K function multiplies gamma.
        speed_limit: ``box`` or ``disc`` (see :class:`SpeedLimit`).
    """

    safety_distance_m: float
    gamma_per_s: float
    max_speed_mps: float
    class_k: ClassK = ClassK.LINEAR
    speed_limit: SpeedLimitKind = "box"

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
        if self.speed_limit not in SPEED_LIMITS:
            raise InvalidParameterError(
                "speed_limit", self.speed_limit, f"must be one of {SPEED_LIMITS}"
            )

    def limit(self) -> SpeedLimit:
        """The speed limit as a polygon (:class:`SpeedLimit`)."""
        return _limit(self.speed_limit, self.max_speed_mps)

    @property
    def cubic(self) -> bool:
        """Whether kappa is the cubic class-K function."""
        return self.class_k is ClassK.CUBIC

    def with_safety_distance(self, safety_distance_m: float) -> FilterParams:
        """These parameters at another distance to keep (m)."""
        return dataclasses.replace(self, safety_distance_m=safety_distance_m)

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
        rhs = pair_bound(offsets[..., 0], offsets[..., 1], distance, self.gamma_per_s, self.cubic)
        return 2.0 * offsets, np.asarray(rhs, dtype=np.float64)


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
    half-shared rows give with every robot included. With the disc limit the factor
    sqrt(2) is 1 (the reach is ``alpha ||2d||``), so the radius is smaller.
    """
    _validation.positive("share", share)
    alpha = params.max_speed_mps
    ds = params.safety_distance_m
    corner = params.limit().corner_factor()

    def slack(r: float) -> float:
        h = r * r - ds * ds
        return share * params.gamma_per_s * float(class_k_value(h, params.class_k)) - (
            2.0 * corner * alpha * r
        )

    if params.class_k is ClassK.LINEAR:
        # share*gamma*(r^2 - Ds^2) = c r with c = 2 sqrt(2) alpha; positive root.
        c = 2.0 * corner * alpha / (share * params.gamma_per_s)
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

    Two robots that do not see each other each move at most v = sqrt(2) alpha per second
    (the box's corner; v = alpha with the disc), so their distance shrinks by at most
    2 v (dt + latency) before either can react. If their distance exceeds ``Ds + 2 v (dt
    + latency)``, it is still above Ds when they next see each other, and from there the
    half-shared rows keep h >= 0 (single integrator, gamma * dt <= 1).
    """
    _validation.positive("dt_s", dt_s)
    _validation.non_negative("latency_s", latency_s)
    return params.safety_distance_m + 2.0 * params.limit().top_speed_mps * (dt_s + latency_s)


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

    def within(self, limit: SpeedLimit) -> CertificateRows:
        """These rows, also keeping every robot inside ``limit``: the box is always
        there (``box_mps``); the disc's polygon joins the rows, so that every certified
        motion keeps the limit the neighbours' stale-data bounds assume (its corner
        speed, :meth:`SpeedLimit.top_speed_mps`)."""
        if limit.kind == "box":
            return self
        normals, bounds = limit.rows()
        count, sides = self.count, len(bounds)
        return CertificateRows(
            np.concatenate([self.A, np.broadcast_to(normals, (count, sides, 2))], axis=1),
            np.concatenate([self.b, np.broadcast_to(bounds, (count, sides))], axis=1),
            np.concatenate([self.used, np.ones((count, sides), dtype=bool)], axis=1),
            self.box_mps,
        )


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


@functools.lru_cache(maxsize=16)
def _limit(kind: SpeedLimitKind, alpha_mps: float) -> SpeedLimit:
    return SpeedLimit(kind, alpha_mps)
