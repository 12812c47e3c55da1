"""Executed-motion certificate: what a unicycle's wheels execute keeps every pair >= Ds.

The CBF filters certify a *planar* velocity (single-integrator model). A Duckiebot is a
unicycle: the planar velocity goes through a mapper (and a turn-rate limit, and the
wheels' saturation), and what the wheels execute is not what the filter certified.
This module certifies the executed motion itself, after everything that changes it.

**The chord.** With ``(v, omega)`` held for one step ``dt``, the robot's centre moves
exactly by

    Delta = v dt sinc(beta) [cos(th + beta), sin(th + beta)] = dt * w,
    beta = omega dt / 2,   w = v r,   r = sinc(beta) e(th + beta),

(``sinc(x) = sin(x) / x``; :func:`arc_step` integrates it in this form, which has no
cancellation at small ``omega``). ``w`` is the *chord velocity*: the constant planar
velocity that lands where the arc ends. For a fixed turn rate it is linear in ``v``.

**The certificate** (:func:`certify_speed_batch`). Robot i keeps its own rows
``a_k w <= b_k`` and the box ``|w|_inf <= alpha``. Along its chord direction ``r`` this is
an exact interval ``v in [lo, hi]`` (``c_k = a_k r``: ``c_k > 0`` bounds v above by
``b_k / c_k``, ``c_k < 0`` below; the box gives ``|v| <= alpha / max(|r_x|, |r_y|)``). If
every ``b_k >= 0`` (every pair at ``h >= 0``) the interval contains 0. ``v`` is replaced by
the point of the interval closest to it (``omega`` is kept: turning in place is always
allowed); an empty interval (a pair already inside ``Ds``, or inside an inflated stale
disc with no way out along ``r``) gives ``v = 0``.

**Its own rows** (:class:`cbfswarm.cbf.CertificateRows`):

* *Local filter, half-shared rows*: ``-2 d_ijᵀw_i <= rho_ij gamma kappa(h_ij)``,
  ``d_ij = x_i - x_j``, ``rho_ij + rho_ji <= 1`` (1/2 each), exactly the decentralized
  filter's rows and pruning (:meth:`cbfswarm.agent.local_cbf.LocalFilter.rows`, batched in
  ``LocalFilter.certificate_rows_batch``).
* *Local filter, adaptive shares* (issue 24): ``-2 d_ijᵀw_i <= y_ij``, the robot's share
  of the pair's row from the exchange (:mod:`cbfswarm.agent.shares`, zero range:
  ``0 <= y_ij``, ``y_ij + y_ji <= gamma kappa(h_ij)``; batched in
  :attr:`cbfswarm.agent.adaptive_batch.AdaptiveBatchResult.share_rows`), or, for realtime
  agents, its agreed fraction ``rho_ij`` of the row (:mod:`cbfswarm.agent.splits`,
  ``rho_ij + rho_ji <= 1``). The proof below needs nothing more than that sum: a parked
  robot that leaves most of a row to a neighbour driving at it lets that neighbour close
  in up to twice as fast as half rows allow.
* *Staleness-inflated rows* (realtime, :mod:`cbfswarm.agent.staleness`): the same rows
  with ``Ds`` replaced by ``D_ij >= Ds`` and, for a neighbour that may move without
  cooperating, the robust bound ``rho gamma kappa(h) - 2 ||d|| s_j`` with ``rho = 1``;
  the escape floor may make ``b < 0`` (then the interval may exclude 0, and the closest
  allowed ``v`` backs the robot out, or it stops).
* *Central split shares* (:func:`cbfswarm.coordinator.central_cbf.central_shares`): each
  central row ``-2 dᵀu_i + 2 dᵀu_j <= B = gamma kappa(h)`` split with the central
  solution into ``-2 dᵀw_i <= beta_i`` and ``2 dᵀw_j <= beta_j``, ``beta_i + beta_j = B``,
  both >= 0 when ``h >= 0``. Valid when both robots take their shares of the *same*
  solve (in-process, lockstep); in realtime each agent certifies the coordinator's
  answer against its own half rows instead.

**Proof** (linear kappa, ``gamma dt <= 1``; the single-integrator filter's argument,
applied to the chord). Let ``d = x_i - x_j``, ``h_k = ||d||^2 - Ds^2 >= 0`` and
``beta_ij + beta_ji <= gamma h_k`` the two robots' bounds on the pair (half rows: 1/2 +
1/2; shares: ``B``). Exactly,

    h_{k+1} = ||d + Delta_i - Delta_j||^2 - Ds^2
            = h_k + 2 dᵀ(Delta_i - Delta_j) + ||Delta_i - Delta_j||^2
           >= h_k - dt (-2 dᵀw_i) - dt (-2 (-d)ᵀw_j)
           >= h_k - dt (beta_ij + beta_ji) >= (1 - gamma dt) h_k >= 0,

because each certified chord meets its own row. Nothing is approximated: the chord is
the arc's exact displacement. Rows pruned by either filter, and neighbours beyond the
local filter's sensing radius, are covered because every certified chord also meets the
box, which is all the pruning rule and the safe-sensing-radius argument
(:func:`cbfswarm.cbf.safe_sensing_radius_m`) use. With cubic kappa the same chain gives
``h_{k+1} >= h_k - gamma dt h_k^3 >= 0`` while ``gamma dt h_k^2 <= 1``. A pair held at
exactly Ds reads ``h = 0`` up to :data:`cbfswarm.cbf.BARRIER_ROUNDING_M2`, so rounding
cannot make it drift inwards by more than that.

*Stale rows.* With inflated distances the chain holds for the inflated barrier
``ĥ = ||x̂_i - x̂_j||^2 - D_ij^2`` of the poses the robot knows; the staleness rule turns
``ĥ >= 0`` into a true distance >= Ds (its proof sketch is in
:mod:`cbfswarm.agent.staleness`), with the robot's own pose predicted to the moment its
command takes effect (:mod:`cbfswarm.agent.prediction`).

**Between samples.** Within a step the centre leaves its chord by at most
``|v omega| dt^2 / 8`` (the sagitta of the arc; 0.3 mm at 0.28 m/s, 8 rad/s, 33 ms):
the continuous-time distance is at least ``Ds - 2 |v omega|max dt^2 / 8``. Certifying at
``Ds + 2`` :func:`arc_margin_m` covers that as well.

**Wheel saturation** (:func:`certify_wheels_batch`). The certificate runs on what the
wheels execute: ``execute(v, omega)`` (a driver's calibration: duty cycles, their
saturation, and back) before it, and once more after it; if the twice-executed command
does not pass (with trim, cutting ``v`` can saturate the other wheel; or no speed meets
the rows along the chord), the robot turns in place at the executed turn rate if that
passes or moves its centre by exactly 0, else stops.
The first pass shrinks the interval by :data:`ROUNDING_SHRINK` (relative), so that
encode/decode rounding alone never trips that fallback.

**Single integrators** (:func:`certify_planar_batch`): a velocity that was not computed
from the robot's own rows (the coordinator's answer in realtime) is replaced by the
closest one that meets them (the exact 2-D projection), then made exact by the same
interval along it (``r = u``).

**Making the clip bind rarely** (:func:`chord_turn_batch`). A heading that lags the
certified direction makes a bare clip bind most of the time (measured: 30-74 % of
robot-steps, 1.3-3x longer makespans). Instead, the mapper's intended chord
``w_m = v_m r(omega_m)`` is kept bit for bit if it passes, and otherwise projected
exactly onto ``{w : own rows, box, w in the turn cone}``, where the cone
``{rho e(th + b) : |b| <= omega_max dt / 2, rho >= 0}`` (mirrored for ``v < 0``) holds
every chord the turn-rate limit reaches this step (two half-planes through 0). The
projection goes back to ``omega = 2 angle / dt``, ``v = |w| / sinc``: the robot keeps its
speed and bends its turn. The certificate still runs afterwards, so this step changes
speed, never safety.

**Assumptions**: ``(v, omega)`` is held for ``dt`` (the wheels do that); ``gamma dt <= 1``;
the guarantee is at sample times (between samples, see above); the wheels execute what
``execute`` says (calibration right, no slip).

Batched functions take every robot at once (in-process simulation); the single-robot
functions are wrappers over a batch of one, so a per-agent step computes what the
batched one does (the interval is a min/max over rows, independent of their order).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent._kernels import BOX_NORMALS as _BOX_NORMALS
from cbfswarm.agent.qp2d import project_onto_polygons
from cbfswarm.cbf import CertificateRows

__all__ = [
    "CHANGED_SPEED_MPS",
    "ROUNDING_SHRINK",
    "CertificateRows",
    "CertifiedCommand",
    "CertifiedMotion",
    "Execute",
    "arc_margin_m",
    "arc_step",
    "certify_motion",
    "certify_motion_batch",
    "certify_planar",
    "certify_planar_batch",
    "certify_speed_batch",
    "certify_wheels_batch",
    "chord_direction",
    "chord_turn_batch",
    "robot_rows",
    "speed_interval_batch",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

Execute = Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]
"""``(v, omega) -> (v, omega)`` the wheels execute (arrays of N robots, m/s and rad/s)."""

ROUNDING_SHRINK = 1e-12
"""Relative amount the interval is tightened by before a command is executed again by
the wheels' model: encode/decode rounding (~1e-16 relative) then cannot put the
executed command outside the exact interval."""

CHANGED_SPEED_MPS = 1e-9
"""A certificate that cuts ``|v|`` by more than this (m/s) counts as binding."""

_MAX_CONE_HALF_ANGLE_RAD = 0.49 * math.pi  # the cone must stay a cone (< pi)
_MOVING_MPS = 1e-12  # a projected chord shorter than this is a stop


# --------------------------------------------------------------------------- geometry


def _sinc(x: FloatArray) -> FloatArray:
    """sin(x) / x, exact at 0 (numpy's sinc is sin(pi x) / (pi x))."""
    return np.sinc(np.asarray(x, dtype=np.float64) / np.pi)


def chord_direction(headings_rad: FloatArray, omega_radps: FloatArray, dt_s: float) -> FloatArray:
    """``r = sinc(omega dt / 2) e(th + omega dt / 2)``, (N, 2): the chord velocity per unit
    ``v`` (dimensionless)."""
    beta = 0.5 * np.asarray(omega_radps, dtype=np.float64) * dt_s
    angle = np.asarray(headings_rad, dtype=np.float64) + beta
    scale = _sinc(beta)
    return np.column_stack([scale * np.cos(angle), scale * np.sin(angle)])


def arc_step(
    positions: FloatArray,
    headings_rad: FloatArray,
    v_mps: FloatArray,
    omega_radps: FloatArray,
    dt_s: float,
) -> tuple[FloatArray, FloatArray]:
    """Exact unicycle step with ``(v, omega)`` held for ``dt_s``: positions + dt v r and
    headings + omega dt (wrapped to [-pi, pi)).

    The chord form has no cancellation at small ``omega``, unlike
    ``v / omega (sin(th + omega dt) - sin(th))``, which loses ``eps / (omega dt)``
    relative accuracy.
    """
    v = np.asarray(v_mps, dtype=np.float64)
    omega = np.asarray(omega_radps, dtype=np.float64)
    step = (v * dt_s)[:, None] * chord_direction(headings_rad, omega, dt_s)
    heading_next = headings_rad + omega * dt_s
    return positions + step, (heading_next + np.pi) % (2.0 * np.pi) - np.pi


def arc_margin_m(v_max_mps: float, omega_max_radps: float, dt_s: float) -> float:
    """Largest distance between an arc of one step and its chord (m): ``|v omega| dt^2 / 8``."""
    return abs(v_max_mps * omega_max_radps) * dt_s * dt_s / 8.0


# --------------------------------------------------------------------------- the interval


def speed_interval_batch(
    rows: CertificateRows, directions: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Exact interval ``[lo, hi]`` of the scalars ``s`` for which ``s * directions[i]``
    meets robot i's rows and the box; empty (``lo > hi``) only when a row has ``b < 0``."""
    A, b = rows.A, rows.b
    # Written out (not einsum) so a batch and a batch of one round the same way.
    c = A[..., 0] * directions[:, None, 0] + A[..., 1] * directions[:, None, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = b / c
    upper = rows.used & (c > 0.0)
    lower = rows.used & (c < 0.0)
    violated_everywhere = rows.used & (c == 0.0) & (b < 0.0)
    largest = np.maximum(np.abs(directions[:, 0]), np.abs(directions[:, 1]))
    with np.errstate(divide="ignore"):
        box = np.where(largest > 0.0, rows.box_mps / largest, np.inf)
    hi = np.minimum(np.where(upper, ratio, np.inf).min(axis=1, initial=np.inf), box)
    lo = np.maximum(np.where(lower, ratio, -np.inf).max(axis=1, initial=-np.inf), -box)
    hi = np.where(violated_everywhere.any(axis=1), -np.inf, hi)
    return lo, hi


def _clip_to(v: FloatArray, lo: FloatArray, hi: FloatArray, shrink: float) -> FloatArray:
    """The point of ``[lo, hi]`` (tightened by ``shrink``, relative) closest to ``v``; 0
    where the interval is empty."""
    if shrink:
        lo = lo + shrink * np.abs(lo)
        hi = hi - shrink * np.abs(hi)
    clipped = np.minimum(np.maximum(v, lo), hi)
    return np.where(lo > hi, 0.0, clipped)


def certify_speed_batch(
    rows: CertificateRows,
    headings_rad: FloatArray,
    v_mps: FloatArray,
    omega_radps: FloatArray,
    dt_s: float,
    shrink: float = 0.0,
) -> FloatArray:
    """The certificate: each robot's ``v`` moved into its exact interval along its chord
    (``omega`` unchanged); ``shrink`` tightens the interval (see :data:`ROUNDING_SHRINK`)."""
    directions = chord_direction(headings_rad, omega_radps, dt_s)
    lo, hi = speed_interval_batch(rows, directions)
    return _clip_to(np.asarray(v_mps, dtype=np.float64), lo, hi, shrink)


def _passes(
    rows: CertificateRows, headings_rad: FloatArray, v: FloatArray, omega: FloatArray, dt_s: float
) -> BoolArray:
    lo, hi = speed_interval_batch(rows, chord_direction(headings_rad, omega, dt_s))
    return (v >= lo) & (v <= hi)


def certify_wheels_batch(
    rows: CertificateRows,
    headings_rad: FloatArray,
    v_mps: FloatArray,
    omega_radps: FloatArray,
    dt_s: float,
    execute: Execute,
) -> tuple[FloatArray, FloatArray]:
    """The certificate on what the wheels execute: ``(v, omega)`` executed, ``v``
    certified at the executed turn rate, executed again and checked against the exact
    interval; a command that then fails (with trim, cutting ``v`` can saturate the other
    wheel; or no speed meets the rows along this chord) turns in place at its executed
    turn rate if that passes or moves the centre by exactly 0, else stops.

    Returns:
        ``(v, omega)`` the wheels execute (each passes the certificate).
    """
    v1, omega1 = execute(np.asarray(v_mps, dtype=np.float64), np.asarray(omega_radps))
    v2 = certify_speed_batch(rows, headings_rad, v1, omega1, dt_s, ROUNDING_SHRINK)
    v3, omega3 = execute(v2, omega1)
    bad = ~_passes(rows, headings_rad, v3, omega3, dt_s)
    if bad.any():
        v_turn, omega_turn = execute(np.zeros_like(omega3), omega3)
        # Turning in place moves the centre by exactly 0, as standing still does: allowed
        # even where no motion meets the rows (the next step can then head away).
        turn_ok = (v_turn == 0.0) | _passes(rows, headings_rad, v_turn, omega_turn, dt_s)
        v3 = np.where(bad, np.where(turn_ok, v_turn, 0.0), v3)
        omega3 = np.where(bad, np.where(turn_ok, omega_turn, 0.0), omega3)
    return v3, omega3


# --------------------------------------------------------------------------- the turn


def chord_turn_batch(
    rows: CertificateRows,
    headings_rad: FloatArray,
    v_mps: FloatArray,
    omega_radps: FloatArray,
    dt_s: float,
    omega_max_radps: float,
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Row-aware turn: the mapper's command where its chord passes; elsewhere the chord
    closest to it (Euclidean, m/s) among those the rows, the box and the turn cone allow,
    as ``(v, omega)``. Returns ``(v, omega, turned)``."""
    count = len(headings_rad)
    v = np.asarray(v_mps, dtype=np.float64)
    omega = np.asarray(omega_radps, dtype=np.float64)
    headings = np.asarray(headings_rad, dtype=np.float64)
    directions = chord_direction(headings, omega, dt_s)
    lo, hi = speed_interval_batch(rows, directions)
    todo = np.flatnonzero(~((v >= lo) & (v <= hi)) & (v != 0.0))
    v_out, omega_out = v.copy(), omega.copy()
    turned = np.zeros(count, dtype=bool)
    if len(todo) == 0:
        return v_out, omega_out, turned
    half_angle = min(0.5 * omega_max_radps * dt_s, _MAX_CONE_HALF_ANGLE_RAD)
    sign = np.where(v[todo] >= 0.0, 1.0, -1.0)
    axis = headings[todo] + np.where(sign > 0.0, 0.0, np.pi)
    # The cone {w : n_left w <= 0, n_right w <= 0}, its edges at axis +- half_angle.
    n_left = np.column_stack([-np.sin(axis + half_angle), np.cos(axis + half_angle)])
    n_right = np.column_stack([np.sin(axis - half_angle), -np.cos(axis - half_angle)])
    A = np.concatenate(
        [
            rows.A[todo],
            np.broadcast_to(_BOX_NORMALS, (len(todo), 4, 2)),
            n_left[:, None, :],
            n_right[:, None, :],
        ],
        axis=1,
    )
    b = np.concatenate(
        [
            np.where(rows.used[todo], rows.b[todo], 0.0),
            np.full((len(todo), 4), rows.box_mps),
            np.zeros((len(todo), 2)),
        ],
        axis=1,
    )
    used = np.concatenate([rows.used[todo], np.ones((len(todo), 6), dtype=bool)], axis=1)
    target = v[todo, None] * directions[todo]  # the chord the mapper meant
    # numpy path always: the same arithmetic in every process (agents run without numba).
    projection = project_onto_polygons(target, A, b, used, compiled=False)
    w = np.where(projection.feasible[:, None], projection.solution, 0.0)
    speed = np.hypot(w[:, 0], w[:, 1])
    angle = np.angle(np.exp(1j * (np.arctan2(w[:, 1], w[:, 0]) - axis)))
    angle = np.clip(angle, -half_angle, half_angle)
    moving = speed > _MOVING_MPS
    omega_out[todo] = np.where(moving, 2.0 * angle / dt_s, omega[todo])
    v_out[todo] = np.where(moving, sign * speed / _sinc(angle), 0.0)
    turned[todo] = True
    return v_out, omega_out, turned


# --------------------------------------------------------------------------- the whole step


@dataclass(frozen=True)
class CertifiedMotion:
    """Certified commands of N robots.

    Attributes:
        v_mps, omega_radps: (N,) what the wheels execute (m/s, rad/s).
        turned: (N,) the row-aware turn replaced the mapper's command.
        clipped: (N,) the certificate cut the speed by more than rounding.
    """

    v_mps: FloatArray
    omega_radps: FloatArray
    turned: BoolArray
    clipped: BoolArray


def certify_motion_batch(
    rows: CertificateRows,
    headings_rad: FloatArray,
    v_mps: FloatArray,
    omega_radps: FloatArray,
    dt_s: float,
    *,
    turn: bool,
    omega_max_radps: float,
    execute: Execute,
) -> CertifiedMotion:
    """Mapper's ``(v, omega)`` -> [row-aware turn] -> wheels + certificate, for N robots."""
    v = np.asarray(v_mps, dtype=np.float64)
    omega = np.asarray(omega_radps, dtype=np.float64)
    turned = np.zeros(len(v), dtype=bool)
    if turn:
        v, omega, turned = chord_turn_batch(rows, headings_rad, v, omega, dt_s, omega_max_radps)
    v_exec, omega_exec = certify_wheels_batch(rows, headings_rad, v, omega, dt_s, execute)
    clipped = np.abs(v) - np.abs(v_exec) > CHANGED_SPEED_MPS
    return CertifiedMotion(v_exec, omega_exec, turned, clipped)


def certify_planar_batch(
    rows: CertificateRows, velocities_mps: FloatArray
) -> tuple[FloatArray, BoolArray]:
    """Single integrators: each velocity replaced by the closest one its rows and the box
    allow (the exact 2-D projection of the local filter's own solver), then scaled into
    its exact interval (a no-op but for the projection's 1e-12 feasibility tolerance).
    A velocity that passes is kept as is. Returns ``(velocities, changed)``."""
    velocities = np.asarray(velocities_mps, dtype=np.float64)
    count = len(velocities)
    A = np.concatenate([rows.A, np.broadcast_to(_BOX_NORMALS, (count, 4, 2))], axis=1)
    b = np.concatenate(
        [np.where(rows.used, rows.b, 0.0), np.full((count, 4), rows.box_mps)], axis=1
    )
    used = np.concatenate([rows.used, np.ones((count, 4), dtype=bool)], axis=1)
    lo, hi = speed_interval_batch(rows, velocities)
    passes = (lo <= 1.0) & (hi >= 1.0)
    projected = velocities.copy()
    todo = np.flatnonzero(~passes)
    if len(todo):
        projection = project_onto_polygons(
            velocities[todo], A[todo], b[todo], used[todo], compiled=False
        )
        projected[todo] = np.where(projection.feasible[:, None], projection.solution, 0.0)
        lo, hi = speed_interval_batch(rows, projected)
        factor = _clip_to(np.ones(count), lo, hi, 0.0)
        projected[todo] = factor[todo, None] * projected[todo]
    changed = np.linalg.norm(velocities - projected, axis=1) > CHANGED_SPEED_MPS
    return np.where(changed[:, None], projected, velocities), changed


# --------------------------------------------------------------------------- one robot


def robot_rows(A: FloatArray, b: FloatArray, box_mps: float) -> CertificateRows:
    """One robot's rows ``A (k, 2) w <= b (k,)`` as a batch of one."""
    A1 = np.asarray(A, dtype=np.float64).reshape(1, -1, 2)
    b1 = np.asarray(b, dtype=np.float64).reshape(1, -1)
    return CertificateRows(A1, b1, np.ones(b1.shape, dtype=bool), float(box_mps))


@dataclass(frozen=True)
class CertifiedCommand:
    """One robot's certified command: what its wheels execute.

    Attributes:
        v_mps: Forward speed (m/s).
        omega_radps: Turn rate (rad/s, counter-clockwise positive).
        turned: The row-aware turn replaced the mapper's command.
        clipped: The certificate cut the speed by more than rounding.
    """

    v_mps: float
    omega_radps: float
    turned: bool
    clipped: bool


def certify_motion(
    rows: CertificateRows,
    heading_rad: float,
    v_mps: float,
    omega_radps: float,
    dt_s: float,
    *,
    turn: bool,
    omega_max_radps: float,
    execute: Execute,
) -> CertifiedCommand:
    """:func:`certify_motion_batch` for one robot (``rows``: :func:`robot_rows`)."""
    motion = certify_motion_batch(
        rows,
        np.array([heading_rad], dtype=np.float64),
        np.array([v_mps], dtype=np.float64),
        np.array([omega_radps], dtype=np.float64),
        dt_s,
        turn=turn,
        omega_max_radps=omega_max_radps,
        execute=execute,
    )
    return CertifiedCommand(
        float(motion.v_mps[0]),
        float(motion.omega_radps[0]),
        bool(motion.turned[0]),
        bool(motion.clipped[0]),
    )


def certify_planar(rows: CertificateRows, velocity_mps: FloatArray) -> tuple[FloatArray, bool]:
    """:func:`certify_planar_batch` for one robot."""
    scaled, clipped = certify_planar_batch(rows, np.asarray(velocity_mps).reshape(1, 2))
    return scaled[0], bool(clipped[0])
