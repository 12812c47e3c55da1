"""Scalar kernels of adaptive responsibility (:mod:`cbfswarm.agent.shares`), numba-able.

The same functions serve both implementations: the batched in-process filter
(:func:`adaptive_step`, one compiled call per tick for the whole swarm) and the per-robot
one an agent runs (:class:`cbfswarm.agent.shares.AgentShares`, which calls the scalar
helpers below as plain Python unless told to compile them). Because both evaluate the
same expressions in the same order, N agents in lockstep reproduce the batched
trajectory (the tests check 1e-9; in practice it is bit for bit).

As in :mod:`cbfswarm.agent._kernels`, numba is optional and imported on the first call
of :func:`compile_kernels`; until then every function is plain Python.

Notation (see :mod:`cbfswarm.agent.shares` for the algorithm and its proof): a pair is
always taken in canonical order, ``lo`` the robot whose id sorts first and ``hi`` the
other; ``d = x_lo - x_hi``, ``n = 2 d``; robot lo's row is ``-nᵀu_lo <= y_lo`` and robot
hi's ``nᵀu_hi <= y_hi``; the pair bound is ``b = gamma kappa(h)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cbfswarm.agent import _kernels
from cbfswarm.agent._jit import Kernels
from cbfswarm.cbf import limit_reach as cbf_limit_reach
from cbfswarm.cbf import pair_bound as cbf_pair_bound

__all__ = [
    "FALLBACK",
    "NEW",
    "SHARE_ROUNDING",
    "SPLIT",
    "adaptive_step",
    "compile_kernels",
    "limit_reach",
    "pair_bound",
    "side_share",
]

SHARE_ROUNDING = 1.0 - 2.0**-50
"""Every share is scaled by this (rounded toward -inf when negative) so that the float
sum of a pair's two shares never exceeds its bound (the exact sum is b)."""
POLYGON_TOLERANCE = 1e-15  # inside test of the polygon minimizer (m/s scale)

KERNELS = Kernels(globals(), after=(_kernels.KERNELS,))
_jit = KERNELS  # the decorator
"""This module's kernels (compiled on first use, after :mod:`._kernels`')."""

# The pair-row formulas, written once in cbfswarm.cbf and compiled here too.
pair_bound = _jit.adopt(cbf_pair_bound)
limit_reach = _jit.adopt(cbf_limit_reach)

SPLIT, FALLBACK, NEW = 0, 1, 2
"""The rule a pair's share follows at a tick (:func:`side_share`)."""


def compile_kernels() -> None:
    """Compile every kernel of this module (and :mod:`._kernels`, which they call)."""
    KERNELS.compile()


# ------------------------------------------------------------------------ pair terms


@_jit
def anchor_bounds(n0, n1, v_lo_x, v_lo_y, v_hi_x, v_hi_y, bound, kappa):
    """Lower ends of the anchored range: ``lo_lo = kappa (-n)ᵀv_lo``, ``lo_hi = kappa
    nᵀv_hi`` with v the robots' velocities over the last tick; both 0 if they would not
    fit in the bound (never when the lemma's assumptions hold)."""
    lo_lo = kappa * (-(n0 * v_lo_x + n1 * v_lo_y))
    lo_hi = kappa * (n0 * v_hi_x + n1 * v_hi_y)
    if lo_lo + lo_hi > bound:
        return 0.0, 0.0
    return lo_lo, lo_hi


@_jit
def project_pair(q_lo, q_hi, bound):
    """Euclidean projection of (q_lo, q_hi) onto ``{s_lo + s_hi <= b}``."""
    if q_lo + q_hi > bound:
        excess = 0.5 * (q_lo + q_hi - bound)
        s_lo = q_lo - excess
        return s_lo, bound - s_lo
    return q_lo, q_hi


@_jit
def round_share(y):
    """``y`` moved toward -inf by a relative 2^-50 (see :data:`SHARE_ROUNDING`)."""
    y = y * SHARE_ROUNDING
    if y < 0.0:
        y = y / (SHARE_ROUNDING * SHARE_ROUNDING)
    return y


@_jit
def split_share_lo(bound, s_lo, s_hi, lo_lo, lo_hi):
    """Robot lo's share when it holds both messages: half the bound plus half the
    difference of the projected messages, clipped to its range ``[lo_lo, b - lo_hi]``.
    Robot hi takes ``b - split_share_lo(...)`` (both compute this same value), so the two
    shares add up to b up to one rounding of that subtraction, relative to robot hi's
    share, which the share rounding covers. (Computing each robot's share from its own
    side's formula instead loses up to 1e-16 of the messages' magnitude, which can be far
    larger than the shares: the property test found a 9e-19 m^2/s excess that way.)"""
    y = 0.5 * (bound + s_lo - s_hi)
    return min(max(y, lo_lo), bound - lo_hi)


@_jit
def fresh_share_lo(bound, lo_lo, lo_hi):
    """Share of robot lo for a pair new to the exchange set (b/2 clipped to its range);
    robot hi takes ``b - fresh_share_lo`` (computed the same way by both)."""
    return min(max(0.5 * bound, lo_lo), bound - lo_hi)


@_jit
def message(usage, target, dual, relaxation):
    """The message ``q = r a u^A + (1 - r) s + w`` (over-relaxed ADMM; r = 1: plain)."""
    if relaxation == 1.0:
        return usage + dual
    return relaxation * usage + (1.0 - relaxation) * target + dual


@_jit
def penalty(rho, n0, n1):
    """The ADMM penalty ``rho / ||a||^2`` of a row; 0 for a zero row (two robots at one
    point: no direction to price, and the robot brakes on that row anyway)."""
    norm_sq = n0 * n0 + n1 * n1
    return rho / norm_sq if norm_sq > 0.0 else 0.0


@_jit
def side_share(rule, is_lo, bound, lo_lo, lo_hi, q_lo, q_hi, w_old, s_old):
    """One robot's share of a pair at a tick: the share rules, written once (the agent's
    :class:`~cbfswarm.agent.shares.AgentShares` calls it for its side of each pair, the
    batched :func:`adaptive_step` for both sides).

    Args:
        rule: :data:`SPLIT` (this robot holds both messages of the last tick),
            :data:`FALLBACK` (it lacks one: its lower end) or :data:`NEW` (the pair
            entered the exchange set).
        is_lo: Whether this robot is the pair's ``lo``.
        bound: The pair bound b.
        lo_lo, lo_hi: The range's lower ends of lo and hi.
        q_lo, q_hi: The two messages of the last tick (used by ``SPLIT``).
        w_old, s_old: This robot's scaled dual and target kept from the last tick
            (used by ``FALLBACK``).

    Returns:
        ``(y, w, s)``: the share (rounded toward -inf), the scaled dual and the target
        to keep. With ``SPLIT`` robot hi takes exactly ``b - y_lo`` of the very ``y_lo``
        robot lo computes, so the two add up to b before rounding.
    """
    if rule == SPLIT:
        s_lo, s_hi = project_pair(q_lo, q_hi, bound)
        y_lo = split_share_lo(bound, s_lo, s_hi, lo_lo, lo_hi)
        if is_lo:
            return round_share(y_lo), q_lo - s_lo, s_lo
        return round_share(bound - y_lo), q_hi - s_hi, s_hi
    if rule == FALLBACK:
        return round_share(lo_lo if is_lo else lo_hi), w_old, s_old
    y_lo = fresh_share_lo(bound, lo_lo, lo_hi)
    y = round_share(y_lo if is_lo else bound - y_lo)
    return y, 0.0, y


# ------------------------------------------------------------------------ robot update


@_jit
def polygon_minimizer(q00, q01, q11, r0, r1, vertices):
    """argmin ``1/2 uᵀQu - rᵀu`` over the convex polygon with ``vertices`` (ccw), exact:
    the unconstrained minimizer if it lies inside, else the best point of the edges."""
    det = q00 * q11 - q01 * q01
    ux = (q11 * r0 - q01 * r1) / det
    uy = (-q01 * r0 + q00 * r1) / det
    count = vertices.shape[0]
    inside = True
    for k in range(count):
        ax = vertices[k, 0]
        ay = vertices[k, 1]
        bx = vertices[(k + 1) % count, 0]
        by = vertices[(k + 1) % count, 1]
        if (bx - ax) * (uy - ay) - (by - ay) * (ux - ax) < -POLYGON_TOLERANCE:
            inside = False
            break
    if inside:
        return ux, uy
    best = math.inf
    px = 0.0
    py = 0.0
    for k in range(count):
        ax = vertices[k, 0]
        ay = vertices[k, 1]
        ex = vertices[(k + 1) % count, 0] - ax
        ey = vertices[(k + 1) % count, 1] - ay
        qe0 = q00 * ex + q01 * ey
        qe1 = q01 * ex + q11 * ey
        curvature = ex * qe0 + ey * qe1
        slope = ax * qe0 + ay * qe1 - (r0 * ex + r1 * ey)
        t = -slope / curvature
        t = min(max(t, 0.0), 1.0)
        cx = ax + t * ex
        cy = ay + t * ey
        value = 0.5 * (q00 * cx * cx + 2.0 * q01 * cx * cy + q11 * cy * cy) - (r0 * cx + r1 * cy)
        if value < best:
            best = value
            px = cx
            py = cy
    return px, py


@_jit
def robot_update(desired_x, desired_y, normals, targets, penalties, first, stop, vertices):
    """One robot's ADMM iterate ``argmin_{u in U} ||u - û||^2 + sum_r rho_r/2 (a_rᵀu -
    t_r)^2`` over its rows ``first <= r < stop``, exactly over the limit polygon U."""
    q00 = 2.0
    q01 = 0.0
    q11 = 2.0
    r0 = 2.0 * desired_x
    r1 = 2.0 * desired_y
    for r in range(first, stop):
        ax = normals[r, 0]
        ay = normals[r, 1]
        p = penalties[r]
        q00 += p * ax * ax
        q01 += p * ax * ay
        q11 += p * ay * ay
        r0 += p * ax * targets[r]
        r1 += p * ay * targets[r]
    return polygon_minimizer(q00, q01, q11, r0, r1, vertices)


# ------------------------------------------------------------------------ batched step


@_jit
def _grid_pairs(positions, radius):
    """Pairs within ``radius`` as (first, second) index arrays, first < second, sorted by
    the key ``first * N + second`` (uniform grid with cells at least ``radius`` wide;
    each robot's partners sorted in place, so no global sort is needed)."""
    count = positions.shape[0]
    radius_sq = radius * radius
    xmin = positions[0, 0]
    xmax = xmin
    ymin = positions[0, 1]
    ymax = ymin
    for i in range(count):
        xmin = min(xmin, positions[i, 0])
        xmax = max(xmax, positions[i, 0])
        ymin = min(ymin, positions[i, 1])
        ymax = max(ymax, positions[i, 1])
    cell = max(radius, math.sqrt((xmax - xmin) * (ymax - ymin) / (4.0 * count)))
    cell = max(cell, (xmax - xmin) / (4.0 * count + 1.0), (ymax - ymin) / (4.0 * count + 1.0))
    if cell <= 0.0:
        cell = 1.0
    nx = int((xmax - xmin) / cell) + 1
    ny = int((ymax - ymin) / cell) + 1
    cx = np.empty(count, dtype=np.int64)
    cy = np.empty(count, dtype=np.int64)
    cell_of = np.empty(count, dtype=np.int64)
    for i in range(count):
        cx[i] = min(int((positions[i, 0] - xmin) / cell), nx - 1)
        cy[i] = min(int((positions[i, 1] - ymin) / cell), ny - 1)
        cell_of[i] = cx[i] * ny + cy[i]
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for i in range(count):
        start[cell_of[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    members = np.empty(count, dtype=np.int64)
    for i in range(count):
        members[fill[cell_of[i]]] = i
        fill[cell_of[i]] += 1
    capacity = 16 * count + 64
    first = np.empty(capacity, dtype=np.int64)
    second = np.empty(capacity, dtype=np.int64)
    found = 0
    buffer = np.empty(count, dtype=np.int64)
    for i in range(count):
        m = 0
        for gx in range(max(cx[i] - 1, 0), min(cx[i] + 2, nx)):
            for gy in range(max(cy[i] - 1, 0), min(cy[i] + 2, ny)):
                c = gx * ny + gy
                for s in range(start[c], start[c + 1]):
                    j = members[s]
                    if j <= i:
                        continue
                    dx = positions[i, 0] - positions[j, 0]
                    dy = positions[i, 1] - positions[j, 1]
                    if dx * dx + dy * dy <= radius_sq:
                        buffer[m] = j
                        m += 1
        for a in range(1, m):
            value = buffer[a]
            t = a - 1
            while t >= 0 and buffer[t] > value:
                buffer[t + 1] = buffer[t]
                t -= 1
            buffer[t + 1] = value
        if found + m > capacity:
            capacity = 2 * (found + m)
            grown_first = np.empty(capacity, dtype=np.int64)
            grown_second = np.empty(capacity, dtype=np.int64)
            grown_first[:found] = first[:found]
            grown_second[:found] = second[:found]
            first = grown_first
            second = grown_second
        for a in range(m):
            first[found] = i
            second[found] = buffer[a]
            found += 1
    keys = first[:found] * count + second[:found]
    return keys, first[:found], second[:found]


@_jit
def _lookup(sorted_keys, key):
    """Index of ``key`` in ``sorted_keys``, or -1."""
    low = 0
    high = sorted_keys.shape[0]
    while low < high:
        middle = (low + high) // 2
        if sorted_keys[middle] < key:
            low = middle + 1
        else:
            high = middle
    if low < sorted_keys.shape[0] and sorted_keys[low] == key:
        return low
    return -1


@_jit
def _adaptive_step(
    positions,
    desired,
    velocity_prev,
    rank,
    safety_distance,
    gamma,
    cubic,
    alpha,
    disc,
    anchored,
    kappa,
    rho,
    radius,
    limit_normals,
    limit_bounds,
    vertices,
    old_keys,
    old_q_lo,
    old_q_hi,
    old_w_lo,
    old_w_hi,
    old_s_lo,
    old_s_hi,
    got_lo,
    got_hi,
    plan,
    relaxation,
):
    """One tick of adaptive responsibility for N robots (see :func:`adaptive_step`)."""
    count = positions.shape[0]
    if count < 2:
        keys = np.zeros(0, dtype=np.int64)
        lo = keys.copy()
        hi = keys.copy()
    else:
        keys, lo, hi = _grid_pairs(positions, radius)
    pairs = keys.shape[0]
    for p in range(pairs):  # canonical order: lo is the robot whose id sorts first
        if rank[hi[p]] < rank[lo[p]]:
            lo[p], hi[p] = hi[p], lo[p]
    normal = np.empty((pairs, 2))
    y_lo = np.empty(pairs)
    y_hi = np.empty(pairs)
    reach = np.empty(pairs)
    w_lo = np.empty(pairs)
    w_hi = np.empty(pairs)
    s_lo = np.empty(pairs)
    s_hi = np.empty(pairs)
    fallbacks = 0
    max_excess = -math.inf
    min_slack = math.inf
    for p in range(pairs):
        a = lo[p]
        c = hi[p]
        dx = positions[a, 0] - positions[c, 0]
        dy = positions[a, 1] - positions[c, 1]
        bound = pair_bound(dx, dy, safety_distance, gamma, cubic)
        n0 = 2.0 * dx
        n1 = 2.0 * dy
        normal[p, 0] = n0
        normal[p, 1] = n1
        reach[p] = limit_reach(n0, n1, alpha, disc)
        lo_lo = 0.0
        lo_hi = 0.0
        if anchored:
            lo_lo, lo_hi = anchor_bounds(
                n0,
                n1,
                velocity_prev[a, 0],
                velocity_prev[a, 1],
                velocity_prev[c, 0],
                velocity_prev[c, 1],
                bound,
                kappa,
            )
            min_slack = min(min_slack, bound - lo_lo - lo_hi)
        k = _lookup(old_keys, keys[p])
        if k >= 0:
            q_lo_old = old_q_lo[k]
            q_hi_old = old_q_hi[k]
            rule_lo = SPLIT if got_lo[k] else FALLBACK  # robot lo holds hi's message
            rule_hi = SPLIT if got_hi[k] else FALLBACK
            fallbacks += (rule_lo == FALLBACK) + (rule_hi == FALLBACK)
            yl, wl, sl = side_share(
                rule_lo, True, bound, lo_lo, lo_hi, q_lo_old, q_hi_old, old_w_lo[k], old_s_lo[k]
            )
            yh, wh, sh = side_share(
                rule_hi, False, bound, lo_lo, lo_hi, q_lo_old, q_hi_old, old_w_hi[k], old_s_hi[k]
            )
        else:
            yl, wl, sl = side_share(NEW, True, bound, lo_lo, lo_hi, 0.0, 0.0, 0.0, 0.0)
            yh, wh, sh = side_share(NEW, False, bound, lo_lo, lo_hi, 0.0, 0.0, 0.0, 0.0)
        w_lo[p] = wl
        s_lo[p] = sl
        w_hi[p] = wh
        s_hi[p] = sh
        y_lo[p] = yl
        y_hi[p] = yh
        max_excess = max(max_excess, (yl + yh - bound) / (1.0 + abs(bound)))

    # Rows per robot, ordered by the other robot's rank (as an agent orders them): each
    # robot's slots in pair order, then an insertion sort of slot indices by rank (no
    # swaps when the rank is the index order, the pairs' own order).
    row_start = np.zeros(count + 1, dtype=np.int64)
    for p in range(pairs):
        row_start[lo[p] + 1] += 1
        row_start[hi[p] + 1] += 1
    for i in range(count):
        row_start[i + 1] += row_start[i]
    fill = row_start[:-1].copy()
    rows = 2 * pairs
    slot_pair = np.empty(rows, dtype=np.int64)  # pair of each slot; side: sign of index
    slot_key = np.empty(rows, dtype=np.int64)
    for p in range(pairs):
        r = fill[lo[p]]
        fill[lo[p]] += 1
        slot_pair[r] = 2 * p
        slot_key[r] = rank[hi[p]]
        r = fill[hi[p]]
        fill[hi[p]] += 1
        slot_pair[r] = 2 * p + 1
        slot_key[r] = rank[lo[p]]
    for i in range(count):
        for r in range(row_start[i] + 1, row_start[i + 1]):
            key = slot_key[r]
            value = slot_pair[r]
            t = r - 1
            while t >= row_start[i] and slot_key[t] > key:
                slot_key[t + 1] = slot_key[t]
                slot_pair[t + 1] = slot_pair[t]
                t -= 1
            slot_key[t + 1] = key
            slot_pair[t + 1] = value
    row_normal = np.empty((rows, 2))
    row_target = np.empty(rows)
    row_penalty = np.empty(rows)
    row_share = np.empty(rows)
    row_reach = np.empty(rows)
    row_pair = np.empty(rows, dtype=np.int64)
    row_is_lo = np.empty(rows, dtype=np.bool_)
    for r in range(rows):
        p = slot_pair[r] // 2
        is_lo = slot_pair[r] % 2 == 0
        sign = -1.0 if is_lo else 1.0
        row_normal[r, 0] = sign * normal[p, 0]
        row_normal[r, 1] = sign * normal[p, 1]
        row_target[r] = (s_lo[p] - w_lo[p]) if is_lo else (s_hi[p] - w_hi[p])
        row_penalty[r] = penalty(rho, normal[p, 0], normal[p, 1])
        row_share[r] = y_lo[p] if is_lo else y_hi[p]
        row_reach[r] = reach[p]
        row_pair[r] = p
        row_is_lo[r] = is_lo

    n_limit = limit_bounds.shape[0]
    width = 0
    for i in range(count):
        width = max(width, row_start[i + 1] - row_start[i])
    A = np.empty((width + n_limit, 2))
    b = np.empty(width + n_limit)
    nsq = np.empty(width + n_limit)
    tol = np.empty(width + n_limit)
    res0 = np.empty(width + n_limit)
    act = np.empty(width + n_limit, dtype=np.bool_)
    order = np.empty(width + n_limit, dtype=np.int64)
    velocities = np.zeros((count, 2))
    plans = np.zeros((count, 2))
    feasible = np.ones(count, dtype=np.bool_)
    rows_used = np.zeros(count, dtype=np.int64)
    blocked = np.zeros(count, dtype=np.int64)
    q_lo = np.empty(pairs)
    q_hi = np.empty(pairs)
    for i in range(count):
        ax, ay = robot_update(
            desired[i, 0],
            desired[i, 1],
            row_normal,
            row_target,
            row_penalty,
            row_start[i],
            row_start[i + 1],
            vertices,
        )
        plans[i, 0] = ax
        plans[i, 1] = ay
        m = 0
        for r in range(row_start[i], row_start[i + 1]):
            usage = row_normal[r, 0] * ax + row_normal[r, 1] * ay
            p = row_pair[r]
            if row_is_lo[r]:
                q_lo[p] = message(usage, s_lo[p], w_lo[p], relaxation)
            else:
                q_hi[p] = message(usage, s_hi[p], w_hi[p], relaxation)
            if row_share[r] < row_reach[r]:
                A[m, 0] = row_normal[r, 0]
                A[m, 1] = row_normal[r, 1]
                b[m] = row_share[r]
                m += 1
        kept = m
        for r in range(n_limit):
            A[m, 0] = limit_normals[r, 0]
            A[m, 1] = limit_normals[r, 1]
            b[m] = limit_bounds[r]
            m += 1
        tx = ax if plan else desired[i, 0]
        ty = ay if plan else desired[i, 1]
        ux, uy, ok = _kernels.project_rows_into(tx, ty, A, b, m, nsq, tol, res0, act, order)
        feasible[i] = ok
        if ok:
            velocities[i, 0] = ux
            velocities[i, 1] = uy
        rows_used[i] = kept
        held = 0
        for r in range(kept):
            if act[r] or A[r, 0] * desired[i, 0] + A[r, 1] * desired[i, 1] > b[r]:
                held += 1
        blocked[i] = held
    return (
        velocities,
        feasible,
        rows_used,
        blocked,
        plans,
        keys,
        q_lo,
        q_hi,
        w_lo,
        w_hi,
        s_lo,
        s_hi,
        fallbacks,
        max_excess,
        min_slack,
        row_start,
        row_normal,
        row_share,
    )


def adaptive_step(*args: Any, compiled: bool = True) -> tuple[Any, ...]:
    """One tick of adaptive responsibility for the whole swarm (compiled on request).

    Arguments, in order: positions (N, 2), desired (N, 2), velocity_prev (N, 2; the
    velocity over the last tick, for the anchored range), rank (N,; canonical order),
    Ds, gamma, cubic, alpha, disc, anchored, kappa (anchor factor), rho, radius,
    limit normals (L, 2), limit bounds (L,), limit vertices (V, 2), then the previous
    tick's pair state (sorted keys, q_lo, q_hi, w_lo, w_hi, s_lo, s_hi, got_lo, got_hi)
    ``plan`` (execute the ADMM iterate's projection, else the desired velocity's) and the
    over-relaxation factor (1: plain ADMM).

    Returns (velocities, feasible, rows, blocked, plans, keys, q_lo, q_hi, w_lo, w_hi,
    s_lo, s_hi, fallbacks, max_pair_excess, min_anchor_slack, row_start, row_normal,
    row_share): robot i's share rows, pruned or not, are ``row_normal[r] u <= row_share[r]``
    for ``r`` in ``row_start[i]:row_start[i + 1]`` (a unicycle's certificate keeps them).
    """
    if compiled:
        compile_kernels()
    return tuple(_adaptive_step(*args))


def contiguous(array: Any, dtype: Any = np.float64) -> np.ndarray:
    """``array`` as a C-contiguous array of ``dtype`` (kernel arguments)."""
    return np.ascontiguousarray(array, dtype=dtype)
