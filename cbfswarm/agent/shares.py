"""Adaptive responsibility: each pair splits its CBF row by a distributed ADMM, one
scalar per neighbour per tick, safe at every tick.

The half-shared filter (:mod:`cbfswarm.agent.local_cbf`) gives each robot half of every
pair row. Here robot i takes share ``y_ij`` and robot j ``y_ji`` of the pair's bound b,
with ``y_ij + y_ji <= b`` at every tick, so the two local rows always imply the central
one; the split moves toward the central QP's (seed eq. 10) by one ADMM iteration per
tick, warm-started from the previous tick.

Notation: a pair in canonical order (``lo`` the robot whose id sorts first, ``hi`` the
other), ``d = x_lo - x_hi``, ``n = 2 d``, central row ``-nᵀu_lo + nᵀu_hi <= b`` with
``b = gamma kappa(h)``; robot lo's own row ``a_lo u_lo <= y_lo`` with ``a_lo = -n``, robot
hi's ``a_hi u_hi <= y_hi`` with ``a_hi = n``. Both robots compute every pair quantity
from the same data in the same order, so they get the same floats.

One tick t, robot i, for each neighbour j within the exchange radius (beyond it no row
can bind at share 1/2, so the pair exchanges nothing and keeps the half split):

1. **Range** ``[lo_i, b - lo_j]`` of i's share, from poses at t-1 and t (no message):
   ``zero``: ``lo = 0``; ``anchor``: ``lo_i = kappa a_i w_i`` with ``w_i = (x_i^t -
   x_i^{t-1}) / dt`` and ``kappa = (1 - gamma dt)(1 - 1e-9)``: a robot that was
   retreating may keep retreating, so its neighbour may take more than b.
2. **Pair update**, if i holds both messages tagged t-1 (its own q_i and j's q_j):
   ``(s_lo, s_hi)`` = projection of ``(q_lo, q_hi)`` onto ``{s_lo + s_hi <= b}``; own
   scaled dual ``w_i <- q_i - s_i``; executed shares ``y_lo = clip((b + s_lo - s_hi) /
   2, lo_lo, b - lo_hi)`` and ``y_hi = b - y_lo`` (both robots compute ``y_lo``): they
   add up to exactly b.
3. **Fallback**: without j's message for t-1 (lost, late, invalid, wrong sender):
   ``y_i = lo_i``, the smallest share any rule gives i, so whatever j decided the sum
   stays within b. w is not updated.
4. **New pair** (out of the exchange radius at t-1, which both know from poses):
   ``y_lo = clip(b/2, lo_lo, b - lo_hi)``, ``y_hi = b - y_lo``, ``w = 0``.
5. **ADMM robot update** over all exchange rows, exact over the speed-limit polygon U:
   ``u_i^A = argmin_{u in U} ||u - û_i||^2 + sum_j rho_ij/2 (a_ij u - s_ij + w_ij)^2``,
   ``rho_ij = rho / ||a_ij||^2``.
6. **Executed command** (``plan``): the exact 2-D projection of ``u_i^A`` onto the rows
   ``a_ij u <= y_ij`` that can bind and U. A robot the central optimum would move out
   of a neighbour's way thereby moves, which widens the anchored range of the
   neighbour at the next tick (the liveness rule; ``desired`` projects û instead).
7. **Message** ``q_ij = r a_ij u_i^A + (1 - r) s_ij + w_ij`` tagged t (over-relaxed
   ADMM, ``r`` = :data:`DEFAULT_RELAXATION`; r = 1 is plain ADMM, ``q`` then "usage plus
   scaled price"), one float per exchange neighbour (:class:`cbfswarm.wire.ShareClaims`).

Safety (single integrator, every command executed):

- *Shares sum to at most b.* The split uses only data both robots hold (tick-tagged
  messages; poses for b and the range). Both hold both messages: the clips mirror each
  other, the sum is b. Only one holds them: the other takes ``lo``, and the first at most
  ``b - lo``. Neither: ``lo_lo + lo_hi <= b`` (anchor lemma below; trivially for zero).
  New pair: ``clip(b/2, lo_lo, b - lo_hi) + (b - clip(...)) = b``; if one robot thinks
  the pair is new and the other holds state, the latter holds no message tagged t-1
  (none was sent) and takes lo. Shares are scaled by ``1 - 2^-50`` (toward -inf), so
  the float sum never exceeds b.
- *Every local QP is feasible.* ``kappa w_i`` lies in U (convex, contains 0 and
  ``w_i``) and meets ``a_ij (kappa w_i) = lo_ij <= y_ij`` for every j (zero range: u = 0).
  Beyond the exchange radius ``b/2 >= reach``. So the pair rows hold and h stays >= 0
  for single integrators with ``gamma dt <= 1``.
- *Anchor lemma* (linear kappa, single integrator). Let ``g = a^{t-1}_ij w_i +
  a^{t-1}_ji w_j <= b^{t-1}`` (the executed velocities obeyed their shares). Then
  ``g^t = g - 2 dt ||w_i - w_j||^2 <= g`` and ``b^t = b^{t-1} - gamma dt g + gamma dt^2
  ||w_i - w_j||^2``, so ``lo_ij + lo_ji = kappa g^t <= (1 - gamma dt) g <= b^{t-1} -
  gamma dt g <= b^t``. It needs the two pose samples both robots hold, exact
  single-integrator motion (every command executed: no braking by a watchdog), the
  linear kappa, and ``g <= b^{t-1}`` for every pair, also those that were outside the
  exchange set at t-1: true at the no-bind radius (beyond it the pair row cannot bind,
  so any velocities meet it), not with a smaller sensing radius (found by the compare
  suite's row check: a pair entering a 0.5 m radius had lo_ij + lo_ji > b, the guard
  zeroed both, a retreating robot lost its certificate, braked and broke its negative
  share). Where that is not guaranteed (realtime clocks, unicycles, noisy poses,
  the cubic kappa, injected faults) :func:`resolve_share_range` picks ``zero``, whose
  only assumption is that a robot can stop (``0 <= y``: u = 0 meets every share).

Convergence on a frozen state: this is two-block ADMM on ``min sum ||u_i - û_i||^2``
subject to ``s = a u``, the pair sets and U; it converges for any rho > 0, and where
the optimum's split lies in the range the executed command tends to the central
optimum. Where it does not (a central optimum that needs a robot to start retreating
faster than it was), the range, not the iteration, bounds what any split can reach.

A neighbour that is not cooperating (agent lost, pose too old; see
:mod:`cbfswarm.agent.staleness`) gets the existing full-responsibility row instead of a
share. Received messages are checked at the wire (:class:`cbfswarm.wire.ShareClaims`:
finite, ``|q| <= MAX_SHARE_CLAIM_M2PS``, key vs sender, roster) and here (tick): every
rejected one is counted and treated as missing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation
from cbfswarm.agent import _kernels
from cbfswarm.agent import _share_kernels as sk
from cbfswarm.agent.rows import RobotRows, search_radius_m
from cbfswarm.cbf import FilterParams, FilterStatus
from cbfswarm.config import SwarmConfig, anchor_problem
from cbfswarm.errors import InvalidParameterError

__all__ = [
    "ANCHOR_MARGIN",
    "DEFAULT_RELAXATION",
    "DEFAULT_RHO",
    "AgentShares",
    "PairShare",
    "ShareConfig",
    "ShareCounters",
    "ShareStep",
    "anchor_kappa",
    "exchange_radius_m",
    "resolve_share_range",
    "sorted_ids",
]

FloatArray = NDArray[np.float64]
ShareRangeName = Literal["zero", "anchor"]
Execute = Literal["plan", "desired"]

DEFAULT_RHO = 2.0
"""ADMM penalty scale (dimensionless; ``rho_ij = rho / ||a_ij||^2``). Measured:
closed-loop progress is flat over 0.5-8 (benchmarks/README.md)."""
DEFAULT_RELAXATION = 1.8
"""ADMM over-relaxation factor. Measured on five compare cases (circle 16 and 32, swaps,
crossing, circle 16 at gamma 3): closed-loop deviation cost above central 13/15/4/19/33 %
against 21/19/6/38/52 % without (1.0), makespans equal or shorter."""
ANCHOR_MARGIN = 1e-9
"""Relative shrink of the anchored lower ends (kappa), against rounding."""


@dataclass(frozen=True)
class ShareConfig:
    """How adaptive responsibility runs.

    Attributes:
        share_range: ``zero`` or ``anchor`` (already resolved, see
            :func:`resolve_share_range`).
        rho: ADMM penalty scale (> 0).
        execute: ``plan`` (project the ADMM iterate onto the shares: the liveness rule)
            or ``desired`` (project û).
        relaxation: ADMM over-relaxation factor in (0, 2) (1: plain ADMM); the message
            becomes ``q = r a u^A + (1 - r) s + w``.
    """

    share_range: ShareRangeName = "anchor"
    rho: float = DEFAULT_RHO
    execute: Execute = "plan"
    relaxation: float = DEFAULT_RELAXATION

    def __post_init__(self) -> None:
        if self.share_range not in ("zero", "anchor"):
            raise InvalidParameterError("share_range", self.share_range, "must be zero or anchor")
        _validation.positive("rho", self.rho)
        if self.execute not in ("plan", "desired"):
            raise InvalidParameterError("execute", self.execute, "must be plan or desired")
        if not 0.0 < self.relaxation < 2.0:
            raise InvalidParameterError("relaxation", self.relaxation, "must be in (0, 2)")


def resolve_share_range(config: SwarmConfig, exact: bool) -> ShareRangeName:
    """The share range a run uses.

    Args:
        config: The swarm's configuration (``share_range`` auto, zero or anchor).
        exact: Whether every robot's command is executed exactly and both robots of a
            pair see the same poses of the same two ticks: the in-process simulator and
            a lockstep swarm without fault injection. Realtime clocks, mocap poses and
            injected faults are not exact.

    ``auto`` gives ``anchor`` where the anchor lemma holds (``exact``, single
    integrators, linear class-K, gamma dt <= 1), else ``zero``.

    Raises:
        InvalidParameterError: ``anchor`` was asked for where it does not hold.
    """
    problem = anchor_problem(config)
    if problem is None and not exact:
        problem = (
            "the anchored range needs exact shared data (in-process or lockstep without "
            "injected faults)"
        )
    if config.share_range == "zero":
        return "zero"
    if config.share_range == "anchor":
        if problem is not None:
            raise InvalidParameterError("share_range", "anchor", f"{problem}; use zero or auto")
        return "anchor"
    return "anchor" if problem is None else "zero"


def anchor_kappa(params: FilterParams, dt_s: float) -> float:
    """kappa of the anchored range, ``(1 - gamma dt)(1 - ANCHOR_MARGIN)``."""
    return (1.0 - params.gamma_per_s * dt_s) * (1.0 - ANCHOR_MARGIN)


def exchange_radius_m(params: FilterParams, sensing_radius_m: float = math.inf) -> float:
    """Pairs within this distance exchange messages (m): the neighbour search radius
    (:func:`cbfswarm.agent.rows.search_radius_m`)."""
    return search_radius_m(params, sensing_radius_m)


@dataclass(frozen=True)
class PairShare:
    """One pair's split at one tick, as robot i sees it.

    Attributes:
        share: ``y_ij`` (m^2/s), i's bound on ``a_ij u_i``.
        bound: ``b`` (m^2/s).
        low, high: The range ``[lo_i, b - lo_j]`` of the share.
        rule: ``split`` (both messages), ``fallback`` (no message from j: lo) or
            ``new`` (pair new to the exchange set).
    """

    share: float
    bound: float
    low: float
    high: float
    rule: Literal["split", "fallback", "new"]


@dataclass
class ShareCounters:
    """What an agent's share exchange counted.

    Attributes:
        messages_sent: Scalars published (one per exchange neighbour per tick).
        splits: Pair-ticks with both messages (the adaptive split).
        fallbacks: Pair-ticks without the neighbour's message for the previous tick.
        stale: Of those, messages that arrived but carried another tick (late, early).
        new_pairs: Pairs that entered the exchange set.
        gaps: Ticks at which this robot had not stepped at the previous tick (first
            step after a restart, a missed frame): every share was its lower end.
    """

    messages_sent: int = 0
    splits: int = 0
    fallbacks: int = 0
    stale: int = 0
    new_pairs: int = 0
    gaps: int = 0


@dataclass(frozen=True)
class ShareStep:
    """One robot's tick of adaptive responsibility.

    Attributes:
        velocity: (2,) executed velocity (m/s); zero if infeasible.
        plan: (2,) the ADMM iterate ``u^A`` (m/s).
        status: ``optimal`` or ``infeasible`` (brakes).
        rows: The rows of the executed QP (this robot's shares that can bind, then
            the rows of neighbours it takes alone): what it must keep.
        blocked: Rows binding at the velocity or violated by the desired one (the
            deadlock rule's input).
        claims: ``(neighbour, q)`` to publish, tagged with this tick (m^2/s).
        pairs: Neighbour -> its :class:`PairShare`.
    """

    velocity: FloatArray
    plan: FloatArray
    status: FilterStatus
    rows: RobotRows
    blocked: int
    claims: tuple[tuple[str, float], ...]
    pairs: Mapping[str, PairShare]


@dataclass
class _PairState:
    q: float  # own message of the last tick
    w: float  # own scaled dual
    s: float  # own projected target
    tick: int


@dataclass
class AgentShares:
    """Adaptive responsibility for one robot (the per-robot twin of
    :class:`cbfswarm.agent.adaptive_batch.AdaptiveLocalFilter`).

    Args:
        robot: This robot's id (canonical pair order is id order).
        params: Filter parameters (speed limit included).
        config: Range, rho and what to execute.
        dt_s: Control period (s), for the anchored range.
        sensing_radius_m: Neighbours beyond are not sensed (m).
    """

    robot: str
    params: FilterParams
    config: ShareConfig
    dt_s: float
    sensing_radius_m: float = math.inf
    counters: ShareCounters = field(default_factory=ShareCounters)
    _pairs: dict[str, _PairState] = field(default_factory=dict, repr=False)
    _previous: dict[str, FloatArray] = field(default_factory=dict, repr=False)
    _previous_tick: int | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        _validation.positive("dt_s", self.dt_s)
        limit = self.params.limit()
        self._limit_normals, self._limit_bounds = limit.rows()
        self._vertices = limit.vertices()
        self._disc = limit.kind == "disc"
        self.radius_m = exchange_radius_m(self.params, self.sensing_radius_m)
        self._kappa = anchor_kappa(self.params, self.dt_s)

    def reset(self) -> None:
        """Forget every pair and pose (as after a restart: the next tick falls back)."""
        self._pairs.clear()
        self._previous.clear()
        self._previous_tick = None

    @property
    def last_tick(self) -> int | None:
        """The tick of the last :meth:`step` (None before the first)."""
        return self._previous_tick

    def expected(self, tick: int) -> tuple[str, ...]:
        """Neighbours whose message tagged ``tick - 1`` this robot needs at ``tick``
        (those it exchanged with at ``tick - 1``)."""
        return tuple(sorted(j for j, s in self._pairs.items() if s.tick == tick - 1))

    def step(
        self,
        tick: int,
        position: FloatArray,
        desired: FloatArray,
        neighbors: Mapping[str, FloatArray],
        claims: Mapping[str, tuple[int, float]],
        alone: RobotRows | None = None,
    ) -> ShareStep:
        """One tick.

        Args:
            tick: Tick number t (shared by the whole swarm: the simulator's).
            position: (2,) own position at t (m).
            desired: (2,) desired velocity û (m/s).
            neighbors: Cooperating neighbours' positions at t (m), by id.
            claims: Neighbour -> ``(tick, q)`` of the latest message it sent this robot
                (checked at the wire already; the tick is checked here).
            alone: Rows of neighbours this robot takes alone (not cooperating), added to
                the executed QP.
        """
        x_i = np.asarray(position, dtype=np.float64)
        desired_a = np.asarray(desired, dtype=np.float64)
        had_previous = self._previous_tick == tick - 1
        gap = not had_previous and tick > 0
        if gap:
            self.counters.gaps += 1
        previous = self._previous if had_previous else {}
        v_i = self._velocity(x_i, previous.get(self.robot))
        order = sorted(neighbors)
        pairs: dict[str, PairShare] = {}
        exchange = _Exchange(rho=self.config.rho)
        for j in order:
            x_j = np.asarray(neighbors[j], dtype=np.float64)
            pair = self._pair(tick, j, x_i, x_j, v_i, previous.get(j), claims.get(j), gap)
            if pair is None:
                continue
            share, row, state = pair
            pairs[j] = share
            exchange.add(j, row, state, share.share)
        plan_x, plan_y = sk.robot_update(
            desired_a[0],
            desired_a[1],
            exchange.normals(),
            np.array(exchange.targets, dtype=np.float64),
            np.array(exchange.penalties, dtype=np.float64),
            0,
            len(exchange.targets),
            self._vertices,
        )
        claims_out = []
        self._pairs = {}
        for j, (a0, a1), state in zip(exchange.ids, exchange.rows, exchange.states, strict=True):
            state.q = sk.message(
                a0 * plan_x + a1 * plan_y, state.s, state.w, self.config.relaxation
            )
            self._pairs[j] = state
            claims_out.append((j, float(state.q)))
        self.counters.messages_sent += len(claims_out)

        rows = exchange.executed_rows(self.params, order)
        if alone is not None and alone.count:
            rows = rows.joined(alone)
        target = (plan_x, plan_y) if self.config.execute == "plan" else desired_a
        A, b = rows.constraints()
        ux, uy, ok, active = _kernels.project_rows(target[0], target[1], A, b)
        ok = ok and not rows.impossible  # a zero row no velocity meets: brake
        blocked = 0
        for r in range(rows.count):
            if active[r] or A[r, 0] * desired_a[0] + A[r, 1] * desired_a[1] > b[r]:
                blocked += 1
        velocity = np.array([ux, uy]) if ok else np.zeros(2)

        self._previous = {j: np.asarray(neighbors[j], dtype=np.float64) for j in neighbors}
        self._previous[self.robot] = x_i.copy()
        self._previous_tick = tick
        return ShareStep(
            velocity=velocity,
            plan=np.array([plan_x, plan_y], dtype=np.float64),
            status=FilterStatus.OPTIMAL if ok else FilterStatus.INFEASIBLE,
            rows=rows,
            blocked=blocked,
            claims=tuple(claims_out),
            pairs=pairs,
        )

    def _velocity(self, now: FloatArray, before: FloatArray | None) -> FloatArray:
        """A robot's velocity over the last tick, from its two poses (zero without one)."""
        return (now - before) / self.dt_s if before is not None else np.zeros(2)

    def _pair(
        self,
        tick: int,
        j: str,
        x_i: FloatArray,
        x_j: FloatArray,
        v_i: FloatArray,
        before_j: FloatArray | None,
        message: tuple[int, float] | None,
        gap: bool,
    ) -> tuple[PairShare, tuple[float, float], _PairState] | None:
        """This robot's side of the pair with ``j`` at ``tick`` (None beyond the exchange
        radius): its share, its row normal and the state it keeps."""
        i_is_lo = self.robot < j
        x_lo, x_hi = (x_i, x_j) if i_is_lo else (x_j, x_i)
        dx = x_lo[0] - x_hi[0]
        dy = x_lo[1] - x_hi[1]
        if dx * dx + dy * dy > self.radius_m * self.radius_m:
            return None
        params = self.params
        bound = sk.pair_bound(dx, dy, params.safety_distance_m, params.gamma_per_s, params.cubic)
        n0 = 2.0 * dx
        n1 = 2.0 * dy
        v_j = self._velocity(x_j, before_j)
        v_lo, v_hi = (v_i, v_j) if i_is_lo else (v_j, v_i)
        lo_lo = lo_hi = 0.0
        if self.config.share_range == "anchor":
            lo_lo, lo_hi = sk.anchor_bounds(
                n0, n1, v_lo[0], v_lo[1], v_hi[0], v_hi[1], bound, self._kappa
            )
        own_lo, other_lo = (lo_lo, lo_hi) if i_is_lo else (lo_hi, lo_lo)
        state = self._pairs.get(j)
        known = state is not None and state.tick == tick - 1
        got = message is not None and message[0] == tick - 1
        if message is not None and not got and known:
            self.counters.stale += 1
        q_own = state.q if state is not None else 0.0
        q_other = float(message[1]) if got and message is not None else 0.0
        q_lo, q_hi = (q_own, q_other) if i_is_lo else (q_other, q_own)
        rule: Literal["split", "fallback", "new"]
        if known and got:
            code, rule = sk.SPLIT, "split"
            self.counters.splits += 1
        elif known or gap:
            # No message for t-1 from j (or this robot missed t-1): the lower end.
            code, rule = sk.FALLBACK, "fallback"
            self.counters.fallbacks += 1
        else:
            code, rule = sk.NEW, "new"
            self.counters.new_pairs += 1
        w_old = state.w if state is not None and known else 0.0
        s_old = state.s if state is not None and known else own_lo
        y, w, s_keep = sk.side_share(code, i_is_lo, bound, lo_lo, lo_hi, q_lo, q_hi, w_old, s_old)
        a0, a1 = (-n0, -n1) if i_is_lo else (n0, n1)
        share = PairShare(y, bound, own_lo, bound - other_lo, rule)
        return share, (a0, a1), _PairState(0.0, w, s_keep, tick)


@dataclass
class _Exchange:
    """The exchange rows of one tick, gathered pair by pair (neighbour id order)."""

    ids: list[str] = field(default_factory=list)
    rows: list[tuple[float, float]] = field(default_factory=list)
    states: list[_PairState] = field(default_factory=list)
    shares: list[float] = field(default_factory=list)
    targets: list[float] = field(default_factory=list)
    penalties: list[float] = field(default_factory=list)
    rho: float = DEFAULT_RHO

    def add(self, j: str, row: tuple[float, float], state: _PairState, share: float) -> None:
        self.ids.append(j)
        self.rows.append(row)
        self.states.append(state)
        self.shares.append(share)
        self.targets.append(state.s - state.w)
        self.penalties.append(sk.penalty(self.rho, row[0], row[1]))

    def normals(self) -> FloatArray:
        return np.array(self.rows, dtype=np.float64).reshape(-1, 2)

    def executed_rows(self, params: FilterParams, order: list[str]) -> RobotRows:
        """The rows the executed QP keeps: each share that can bind under the limit."""
        limit = params.limit()
        normals = self.normals()
        shares = np.array(self.shares, dtype=np.float64)
        reach = sk.limit_reach(
            normals[:, 0], normals[:, 1], params.max_speed_mps, limit.kind == "disc"
        )
        keep = np.flatnonzero(shares < reach)
        index = {j: k for k, j in enumerate(order)}
        neighbor = np.array([index[self.ids[k]] for k in keep], dtype=np.int64)
        return RobotRows.of_pairs(
            normals[keep], shares[keep], limit, params.safety_distance_m, neighbor
        )


def sorted_ids(robot_ids: Sequence[str]) -> NDArray[np.int64]:
    """Rank of each robot in id order (the canonical pair order)."""
    order = sorted(range(len(robot_ids)), key=lambda i: robot_ids[i])
    rank = np.empty(len(robot_ids), dtype=np.int64)
    rank[order] = np.arange(len(robot_ids))
    return rank
