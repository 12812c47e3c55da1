"""The executed-motion certificate: after it, the exact arcs keep every pair safe.

Properties over random states (many pairs within a hair of Ds), headings, gains, steps,
both robot models, both filters, both mappers (and raw commands), with and without the
row-aware turn, and with wheel calibrations that saturate: the one-step barrier
condition ``h_{k+1} >= (1 - gamma dt) h_k`` must hold to rounding for every pair.

The robots are moved with an arc integration of the tests' own
(:func:`tests.support.arcs.exact_arc`, the textbook closed form), not with the
certificate's ``arc_step`` (which the simulator uses too): an error in the chord would
otherwise be certified and integrated alike, and pass.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent import _kernels
from cbfswarm.agent.certificate import (
    CertifiedMotion,
    arc_margin_m,
    arc_step,
    certify_motion,
    certify_motion_batch,
    certify_planar,
    certify_planar_batch,
    certify_speed_batch,
    chord_turn_batch,
    robot_rows,
    speed_interval_batch,
)
from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.agent.mapper import WheelCalibration, executed_by_wheels_batch
from cbfswarm.agent.pipeline import (
    RobotController,
    certify_unicycles,
    make_commander,
    map_to_unicycle,
)
from cbfswarm.agent.rows import RowTerms
from cbfswarm.cbf import CertificateRows, FilterParams
from cbfswarm.coordinator.central_cbf import central_shares
from cbfswarm.sim.runner import SimConfig, make_step_filter
from cbfswarm.sim.world import integrate_single_integrator
from tests.support.arcs import exact_arc

DS = 0.17
ALPHA = 0.2
ROUNDING = 1e-12  # m^2: what the one-step condition may miss by

seeds = st.integers(min_value=0, max_value=2**32 - 1)
counts = st.integers(min_value=2, max_value=6)
gammas = st.floats(min_value=0.1, max_value=3.0)
steps_s = st.floats(min_value=0.01, max_value=0.05)
filters = st.sampled_from(["local", "central"])
mappers = st.sampled_from(["algorithm1", "near_identity"])
certificates = st.sampled_from(["turn", "clip"])


def tight_swarm(rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` positions pairwise >= Ds apart, most placed a hair outside Ds of another
    (gaps 0 to 2 % of Ds, exactly 0 included): the rows all bind."""
    points = [rng.uniform(-0.3, 0.3, 2)]
    while len(points) < count:
        if rng.uniform() < 0.7:
            base = points[int(rng.integers(len(points)))]
            angle = rng.uniform(0.0, 2.0 * np.pi)
            gap = float(rng.choice([0.0, 1e-9, 1e-4, 1e-3, 0.02]))
            candidate = base + DS * (1.0 + gap) * np.array([np.cos(angle), np.sin(angle)])
        else:
            candidate = rng.uniform(-0.4, 0.4, 2)
        if all(np.dot(candidate - p, candidate - p) >= DS * DS for p in points):
            points.append(candidate)
    return np.array(points)


def barriers(positions: np.ndarray, distance_m: float = DS) -> np.ndarray:
    first, second = np.triu_indices(len(positions), k=1)
    gap = positions[first] - positions[second]
    return np.einsum("pk,pk->p", gap, gap) - distance_m**2


def calibration(rng: np.random.Generator) -> WheelCalibration:
    """Duckietown's defaults, or a random one whose duty cycles saturate."""
    if rng.uniform() < 0.5:
        return WheelCalibration()
    return WheelCalibration(
        gain=float(rng.uniform(0.7, 1.5)),
        trim=float(rng.uniform(-0.3, 0.3)),
        limit=float(rng.uniform(0.2, 1.0)),
    )


def chord_per_unit_speed(headings: np.ndarray, omega: np.ndarray, dt: float) -> np.ndarray:
    """The chord velocity per unit ``v`` (N, 2) of the exact arcs: displacement / dt."""
    end, _ = exact_arc(np.zeros((len(headings), 2)), headings, 1.0, omega, dt)
    return end / dt


def mapped_and_certified(
    config: SimConfig, outcome: Any, headings: np.ndarray, wheels: WheelCalibration
) -> CertifiedMotion:
    """The simulator's step after the filter: the mapper, then the certificate on what
    wheels of calibration ``wheels`` execute."""
    v, omega = map_to_unicycle(config, outcome.velocities, headings)
    return certify_unicycles(
        config,
        outcome.rows,
        headings,
        v,
        omega,
        lambda v_, w_: executed_by_wheels_batch(v_, w_, wheels),
    )


def assert_barrier_condition(before: np.ndarray, after: np.ndarray, gamma: float, dt: float):
    slack = barriers(after) - (1.0 - gamma * dt) * barriers(before)
    assert slack.min() >= -ROUNDING, f"worst slack {slack.min():.3e}"


# ---------------------------------------------------------------------------- unicycles


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    seed=seeds,
    count=counts,
    gamma=gammas,
    dt=steps_s,
    filter_name=filters,
    mapper=mappers,
    certificate=certificates,
)
def test_the_simulators_unicycle_step_keeps_every_pair(
    seed: int,
    count: int,
    gamma: float,
    dt: float,
    filter_name: str,
    mapper: str,
    certificate: str,
) -> None:
    """The in-process step as the simulator runs it (planar filter on centres or
    look-ahead points, mapper, turn-rate limit, certificate on what saturating wheels
    execute), then the exact arcs."""
    rng = np.random.default_rng(seed)
    positions = tight_swarm(rng, count)
    headings = rng.uniform(-np.pi, np.pi, count)
    desired = rng.uniform(-ALPHA, ALPHA, (count, 2))
    config = SimConfig(
        filter=filter_name,  # type: ignore[arg-type]
        dynamics="unicycle",
        mapper=mapper,  # type: ignore[arg-type]
        certificate=certificate,  # type: ignore[arg-type]
        gamma_per_s=gamma,
        dt_s=dt,
    )
    wheels = calibration(rng)
    outcome = make_step_filter(config)(positions, desired, headings)
    motion = mapped_and_certified(config, outcome, headings, wheels)
    # What the wheels execute is what was certified (nothing saturates any more).
    again = executed_by_wheels_batch(motion.v_mps, motion.omega_radps, wheels)
    np.testing.assert_allclose(again, (motion.v_mps, motion.omega_radps), atol=1e-12)
    after, _ = exact_arc(positions, headings, motion.v_mps, motion.omega_radps, dt)
    assert_barrier_condition(positions, after, gamma, dt)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    seed=seeds,
    count=st.integers(min_value=2, max_value=8),
    gamma=gammas,
    dt=steps_s,
    mapper=mappers,
    certificate=certificates,
)
def test_adaptive_unicycle_steps_keep_every_pair(
    seed: int, count: int, gamma: float, dt: float, mapper: str, certificate: str
) -> None:
    """Adaptive shares for unicycles (issue 24): several ticks of the in-process local
    filter with adaptive responsibility (the ADMM state carried from tick to tick, so
    the shares are uneven), each robot's executed chord certified against its own
    shares, exact arcs: every tick keeps the one-step barrier condition."""
    rng = np.random.default_rng(seed)
    positions = tight_swarm(rng, count)
    headings = rng.uniform(-np.pi, np.pi, count)
    config = SimConfig(
        filter="local",
        dynamics="unicycle",
        mapper=mapper,  # type: ignore[arg-type]
        certificate=certificate,  # type: ignore[arg-type]
        responsibility="adaptive",
        gamma_per_s=gamma,
        dt_s=dt,
    )
    assert config.shares_adaptively
    step = make_step_filter(config)
    wheels = calibration(rng)
    # Pushing toward the swarm's centre keeps the rows binding from tick to tick.
    goals = positions.mean(axis=0) + rng.uniform(-0.05, 0.05, (count, 2))
    for _ in range(6):
        desired = np.clip(2.0 * (goals - positions), -ALPHA, ALPHA)
        outcome = step(positions, desired, headings)
        assert outcome.rows is not None
        motion = mapped_and_certified(config, outcome, headings, wheels)
        after, headings = exact_arc(positions, headings, motion.v_mps, motion.omega_radps, dt)
        assert_barrier_condition(positions, after, gamma, dt)
        positions = after


def test_adaptive_unicycle_shares_are_uneven_and_sum_to_the_pair_row() -> None:
    """The certificate above is given uneven shares (not half rows in disguise): a
    parked unicycle leaves most of each row to the one that drives at it, and the two
    shares of a pair add up to the pair's bound."""
    config = SimConfig(filter="local", dynamics="unicycle", responsibility="adaptive")
    step = make_step_filter(config)
    positions = np.array([[0.0, 0.0], [0.3, 0.0]])
    headings = np.array([0.0, np.pi])
    desired = np.array([[0.2, 0.0], [0.0, 0.0]])  # robot 0 drives at parked robot 1
    for _ in range(20):
        outcome = step(positions, desired, headings)
    assert outcome.rows is not None
    (A0, b0), (A1, b1) = outcome.rows.of_robot(0), outcome.rows.of_robot(1)
    bound = FilterParams(DS, config.gamma_per_s, ALPHA).pair_terms(positions[:1] - positions[1:])[1]
    assert b0[0] > 0.8 * bound[0] and b1[0] < 0.2 * bound[0]
    assert b0[0] + b1[0] <= bound[0]
    np.testing.assert_allclose(A0[0], -A1[0])


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    seed=seeds,
    count=counts,
    gamma=gammas,
    dt=steps_s,
    filter_name=filters,
    turn=st.booleans(),
    any_plan=st.booleans(),
)
def test_any_command_is_made_safe(
    seed: int,
    count: int,
    gamma: float,
    dt: float,
    filter_name: str,
    turn: bool,
    any_plan: bool,
) -> None:
    """Raw (v, omega), up to 0.5 m/s and 10 rad/s (beyond the wheels' limits), against
    local half rows or central shares split with any plan (not only the solution)."""
    rng = np.random.default_rng(seed)
    positions = tight_swarm(rng, count)
    headings = rng.uniform(-np.pi, np.pi, count)
    params = FilterParams(DS, gamma, ALPHA)
    if filter_name == "local":
        rows = LocalFilter(FilterParams(DS, gamma, ALPHA)).certificate_rows_batch(positions)
    else:
        plan = rng.uniform(-ALPHA, ALPHA, (count, 2)) if any_plan else np.zeros((count, 2))
        rows = central_shares(params, positions, plan)
    v = rng.uniform(-0.5, 0.5, count)
    omega = rng.uniform(-10.0, 10.0, count) * (rng.uniform(size=count) < 0.8)
    wheels = calibration(rng)
    motion = certify_motion_batch(
        rows,
        headings,
        v,
        omega,
        dt,
        turn=turn,
        omega_max_radps=8.0,
        execute=lambda v_, w_: executed_by_wheels_batch(v_, w_, wheels),
    )
    after, _ = exact_arc(positions, headings, motion.v_mps, motion.omega_radps, dt)
    assert_barrier_condition(positions, after, gamma, dt)
    # Turning in place is always allowed (every b >= 0): the clip only ever cuts v
    # towards 0, never grows or flips it, where the wheels did not saturate.
    v_wheels, omega_wheels = executed_by_wheels_batch(v, omega, wheels)
    plain = np.isclose(v_wheels, v, rtol=0, atol=1e-12) & (omega_wheels == omega)
    if not turn:
        assert np.all(np.abs(motion.v_mps[plain]) <= np.abs(v[plain]) + 1e-12)
        # (a cut to 0 comes back from the wheels' round trip as +-1e-17: rounding)
        assert np.all(motion.v_mps[plain] * np.sign(v[plain]) >= -1e-15)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(seed=seeds, count=counts, gamma=gammas, dt=steps_s, turn=st.booleans())
def test_stale_inflated_rows_keep_the_inflated_barrier(
    seed: int, count: int, gamma: float, dt: float, turn: bool
) -> None:
    """Every robot certified against its own half rows at inflated distances D_ij >= Ds
    (the stale-data rule, one common inflation per pair): the inflated barrier obeys
    the one-step condition."""
    rng = np.random.default_rng(seed)
    inflation = float(rng.choice([0.0, 0.005, 0.02]))
    distance = DS + inflation
    positions = tight_swarm(rng, count) * (distance / DS)
    headings = rng.uniform(-np.pi, np.pi, count)
    local = LocalFilter(FilterParams(DS, gamma, ALPHA))
    v_out, omega_out = np.zeros(count), np.zeros(count)
    for i in range(count):
        others = np.delete(positions, i, axis=0)
        rows = local.build(
            positions[i], others, RowTerms(np.full(count - 1, 0.5), np.full(count - 1, distance))
        )
        command = certify_motion(
            rows.certificate(),
            float(headings[i]),
            float(rng.uniform(-0.3, 0.3)),
            float(rng.uniform(-8.0, 8.0)),
            dt,
            turn=turn,
            omega_max_radps=8.0,
            execute=executed_by_wheels_batch,
        )
        v_out[i], omega_out[i] = command.v_mps, command.omega_radps
    after, _ = exact_arc(positions, headings, v_out, omega_out, dt)
    slack = barriers(after, distance) - (1.0 - gamma * dt) * barriers(positions, distance)
    assert slack.min() >= -ROUNDING


@settings(max_examples=200, deadline=None, derandomize=True)
@given(seed=seeds, gamma=gammas, dt=steps_s, turn=st.booleans())
def test_a_robust_row_holds_whatever_the_neighbour_does(
    seed: int, gamma: float, dt: float, turn: bool
) -> None:
    """A neighbour taken alone with a speed bound (robust row): whatever it does within
    that bound, the barrier obeys the one-step condition (where the escape floor is
    not what limits the row)."""
    rng = np.random.default_rng(seed)
    speed = math.sqrt(2.0) * ALPHA
    angle = rng.uniform(0.0, 2.0 * np.pi)
    gap = DS + float(rng.choice([0.0, 1e-4, 0.01, 0.05, 0.2]))
    positions = np.array([[0.0, 0.0], gap * np.array([np.cos(angle), np.sin(angle)])])
    local = LocalFilter(FilterParams(DS, gamma, ALPHA))
    rows = local.build(positions[0], positions[1:], RowTerms(np.ones(1), None, np.array([speed])))
    A, b = rows.normals, rows.bounds
    _, rhs = local.params.pair_terms(positions[:1] - positions[1:])
    unfloored = rhs - 2.0 * np.linalg.norm(positions[0] - positions[1]) * speed
    heading = float(rng.uniform(-np.pi, np.pi))
    command = certify_motion(
        robot_rows(A, b, ALPHA),
        heading,
        float(rng.uniform(-0.3, 0.3)),
        float(rng.uniform(-8.0, 8.0)),
        dt,
        turn=turn,
        omega_max_radps=8.0,
        execute=executed_by_wheels_batch,
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        command.v_mps = 0.0  # type: ignore[misc]  # a certified command is not edited
    if len(b) and b[0] > unfloored[0]:
        return  # the escape floor binds: the robot backs out, no one-step guarantee
    chord = command.v_mps * chord_per_unit_speed(
        np.array([heading]), np.array([command.omega_radps]), dt
    )
    if len(b) and (A @ chord[0])[0] > b[0] + 1e-12:
        # No chord it can drive this step out-runs a neighbour coming at full speed (a
        # unicycle cannot retreat sideways): it stops, and nothing is guaranteed.
        assert command.v_mps == 0.0
        return
    mine, _ = exact_arc(
        positions[:1],
        np.array([heading]),
        np.array([command.v_mps]),
        np.array([command.omega_radps]),
        dt,
    )
    direction = rng.uniform(0.0, 2.0 * np.pi)
    theirs = positions[1:] + speed * dt * rng.uniform() * np.array(
        [[np.cos(direction), np.sin(direction)]]
    )
    worst = positions[1:] - speed * dt * (positions[1:] - positions[:1]) / np.linalg.norm(
        positions[1:] - positions[:1]
    )  # straight at it
    for neighbour in (theirs, worst):
        before = barriers(positions)
        after = barriers(np.vstack([mine, neighbour]))
        assert after[0] - (1.0 - gamma * dt) * before[0] >= -ROUNDING


# ---------------------------------------------------------------------------- single integrators


@settings(max_examples=200, deadline=None, derandomize=True)
@given(seed=seeds, count=counts, gamma=gammas, dt=steps_s, filter_name=filters)
def test_planar_velocities_scaled_into_their_rows_keep_every_pair(
    seed: int, count: int, gamma: float, dt: float, filter_name: str
) -> None:
    """Single integrators with velocities that did not come from their own rows (the
    coordinator's answer in realtime): scaled into the rows, the step is safe."""
    rng = np.random.default_rng(seed)
    positions = tight_swarm(rng, count)
    velocities = rng.uniform(-ALPHA, ALPHA, (count, 2))
    if filter_name == "local":
        rows = LocalFilter(FilterParams(DS, gamma, ALPHA)).certificate_rows_batch(positions)
    else:
        rows = central_shares(
            FilterParams(DS, gamma, ALPHA), positions, rng.uniform(-ALPHA, ALPHA, (count, 2))
        )
    scaled, _ = certify_planar_batch(rows, velocities)
    assert np.all(np.linalg.norm(scaled, axis=1) <= np.linalg.norm(velocities, axis=1) + 1e-15)
    after = integrate_single_integrator(positions, scaled, dt)
    assert_barrier_condition(positions, after, gamma, dt)


# ---------------------------------------------------------------------------- the parts


@settings(max_examples=200, deadline=None, derandomize=True)
@given(seed=seeds, count=counts, gamma=gammas)
def test_central_shares_split_each_row_and_allow_standing_still(
    seed: int, count: int, gamma: float
) -> None:
    rng = np.random.default_rng(seed)
    positions = tight_swarm(rng, count)
    params = FilterParams(DS, gamma, ALPHA)
    plan = rng.uniform(-ALPHA, ALPHA, (count, 2))
    shares = central_shares(params, positions, plan)
    assert np.all(shares.b[shares.used] >= 0.0)  # h >= 0: v = 0 always allowed
    # The two shares of a pair add up to its whole budget.
    first, second = np.triu_indices(count, k=1)
    normal, budget = params.pair_terms(positions[first] - positions[second])
    for i, j, n, B in zip(first, second, normal, budget, strict=True):
        mine = [bb for a, bb in zip(*shares.of_robot(i), strict=True) if np.allclose(a, -n)]
        theirs = [bb for a, bb in zip(*shares.of_robot(j), strict=True) if np.allclose(a, n)]
        if mine and theirs:
            assert math.isclose(mine[0] + theirs[0], B, rel_tol=1e-12, abs_tol=1e-15)


def test_the_interval_is_exact_along_the_chord() -> None:
    """A robot 1 mm outside Ds, heading straight at its neighbour: its half row allows
    exactly the speed that closes half the barrier budget."""
    positions = np.array([[0.0, 0.0], [DS + 0.001, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    direction = chord_per_unit_speed(np.array([0.0, np.pi]), np.zeros(2), 0.033)
    lo, hi = speed_interval_batch(rows, direction)
    h = (DS + 0.001) ** 2 - DS**2
    expected = 0.5 * h / (2.0 * (DS + 0.001))
    np.testing.assert_allclose(hi, [expected, expected], rtol=1e-12)
    np.testing.assert_allclose(lo, [-ALPHA, -ALPHA])


def test_the_clip_keeps_the_largest_safe_speed() -> None:
    """Driving at a neighbour 1 mm outside Ds: the clip cuts v to its interval's bound,
    it does not stop the robot (stopping is the fallback, not the certificate)."""
    positions = np.array([[0.0, 0.0], [DS + 0.001, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    headings, omega = np.array([0.1, np.pi]), np.array([1.0, 0.0])
    _, hi = speed_interval_batch(rows, chord_per_unit_speed(headings, omega, 0.033))
    motion = certify_motion_batch(
        rows,
        headings,
        np.array([0.2, 0.0]),
        omega,
        0.033,
        turn=False,
        omega_max_radps=8.0,
        execute=executed_by_wheels_batch,
    )
    assert motion.clipped[0] and not motion.clipped[1]
    np.testing.assert_allclose(motion.v_mps[0], hi[0], rtol=1e-9)
    assert motion.v_mps[0] > 0.0


def test_backing_away_keeps_the_allowed_negative_speed() -> None:
    """The interval's lower end is a speed too: a robot backing away from a neighbour
    keeps its reverse speed (up to the box), and one with a neighbour 1 mm behind it gets
    exactly the reverse speed that row allows, not 0 (0 is the fallback's answer)."""
    gap = DS + 0.001
    facing = np.array([[0.0, 0.0], [gap, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(facing)
    headings, omega = np.array([0.0, np.pi]), np.zeros(2)  # each faces the other
    # Robot 0 asks -0.1 m/s (allowed: kept); robot 1 -0.5 m/s, beyond the box: -alpha.
    v = certify_speed_batch(rows, headings, np.array([-0.1, -0.5]), omega, 0.033)
    np.testing.assert_array_equal(v, [-0.1, -ALPHA])

    sandwiched = np.array([[0.0, 0.0], [gap, 0.0], [-gap, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(sandwiched)
    allowed = -0.5 * (gap**2 - DS**2) / (2.0 * gap)  # half the budget of the row behind
    lo, _ = speed_interval_batch(rows, chord_per_unit_speed(np.zeros(3), np.zeros(3), 0.033))
    np.testing.assert_allclose(lo[0], allowed, rtol=1e-12)
    motion = certify_motion_batch(
        rows,
        np.zeros(3),
        np.array([-0.15, 0.0, 0.0]),
        np.zeros(3),
        0.033,
        turn=False,
        omega_max_radps=8.0,
        execute=executed_by_wheels_batch,
    )
    assert motion.clipped[0] and motion.v_mps[0] < 0.0
    np.testing.assert_allclose(motion.v_mps[0], allowed, rtol=1e-9)


def test_the_box_along_a_diagonal_chord_allows_more_speed() -> None:
    """The box bounds each component: along a 45-degree chord, |v| up to sqrt(2) alpha."""
    rows = CertificateRows(np.zeros((4, 0, 2)), np.zeros((4, 0)), np.zeros((4, 0), bool), ALPHA)
    headings = np.array([0.25 * np.pi, 0.0, 0.5 * np.pi, np.pi / 3.0])
    lo, hi = speed_interval_batch(rows, chord_per_unit_speed(headings, np.zeros(4), 0.033))
    expected = [math.sqrt(2.0) * ALPHA, ALPHA, ALPHA, ALPHA / math.sin(np.pi / 3.0)]
    np.testing.assert_allclose(hi, expected, rtol=1e-12)
    np.testing.assert_allclose(lo, -hi, rtol=1e-12)


def test_a_robot_with_no_speed_left_along_its_chord_still_turns_in_place() -> None:
    """Robot 0 inside Ds of a neighbour ahead and one behind: no speed along its chord
    meets both rows (the interval is empty), so it turns in place (its centre does not
    move, which is always allowed) rather than stop turning."""
    positions = np.array([[0.0, 0.0], [0.9 * DS, 0.0], [-0.9 * DS, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    lo, hi = speed_interval_batch(rows, chord_per_unit_speed(np.zeros(3), np.zeros(3), 0.033))
    assert lo[0] > hi[0]
    motion = certify_motion_batch(
        rows,
        np.zeros(3),
        np.array([0.2, 0.0, 0.0]),
        np.array([3.0, 0.0, 0.0]),
        0.033,
        turn=False,
        omega_max_radps=8.0,
        execute=lambda v, omega: (v, omega),
    )
    assert motion.v_mps[0] == 0.0 and motion.omega_radps[0] == 3.0
    # The bare certificate says 0 for an empty interval; the turn finds no chord either.
    speeds = certify_speed_batch(rows, np.zeros(3), np.array([0.2, 0.0, 0.0]), np.zeros(3), 0.033)
    assert speeds[0] == 0.0
    turned = certify_motion_batch(
        rows,
        np.zeros(3),
        np.array([0.2, 0.0, 0.0]),
        np.array([3.0, 0.0, 0.0]),
        0.033,
        turn=True,
        omega_max_radps=8.0,
        execute=lambda v, omega: (v, omega),
    )
    assert turned.v_mps[0] == 0.0 and turned.omega_radps[0] == 3.0


def test_inside_ds_a_robot_may_back_out_but_not_slide_along() -> None:
    """Robot 0 inside Ds of a neighbour ahead: backing out is allowed (its row's bound is
    negative, the interval excludes 0 but not reverse speeds). Robot 2 inside Ds of a
    neighbour exactly to its left, heading +x: no speed along its chord changes the
    distance, and none meets the row, so it gets 0."""
    positions = np.array([[0.0, 0.0], [0.9 * DS, 0.0], [5.0, 0.0], [5.0, 0.9 * DS]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    lo, hi = speed_interval_batch(rows, chord_per_unit_speed(np.zeros(4), np.zeros(4), 0.033))
    assert lo[0] == -ALPHA and -ALPHA < hi[0] < 0.0
    assert lo[2] > hi[2]
    v = certify_speed_batch(rows, np.zeros(4), np.array([-0.15, 0.0, 0.1, 0.0]), np.zeros(4), 0.033)
    assert v[0] == -0.15 and v[2] == 0.0
    # Standing still is not a command to bend: the turn leaves v = 0 to the certificate,
    # which backs robot 0 out (the closest allowed speed).
    motion = certify_motion_batch(
        rows,
        np.zeros(4),
        np.zeros(4),
        np.zeros(4),
        0.033,
        turn=True,
        omega_max_radps=8.0,
        execute=lambda v, omega: (v, omega),
    )
    assert not motion.turned.any()
    assert motion.v_mps[0] == pytest.approx(hi[0], rel=1e-9) and motion.v_mps[0] < 0.0


def test_a_planar_velocity_too_slow_to_get_out_is_made_faster() -> None:
    """Inside Ds of a neighbour ahead, backing out at 6 mm/s is too slow for the row (it
    asks for 1.5 times that): the certificate projects it to the closest velocity that
    backs out fast enough."""
    positions = np.array([[0.0, 0.0], [0.9 * DS, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    slow = np.array([[-0.006, 0.0], [0.0, 0.0]])
    lo, _ = speed_interval_batch(rows, slow)
    assert 1.0 < lo[0] < 2.0
    certified, changed = certify_planar_batch(rows, slow)
    (row,) = np.flatnonzero(rows.used[0])
    assert changed[0] and rows.A[0, row] @ certified[0] <= rows.b[0, row]
    np.testing.assert_allclose(certified[0], lo[0] * slow[0], rtol=1e-9)


def test_one_robots_planar_certificate_is_its_batch_of_one() -> None:
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(
        np.array([[0.0, 0.0], [DS + 0.001, 0.0], [0.0, DS + 0.001]])
    )
    wanted = np.array([[0.2, 0.1], [0.0, 0.1], [0.0, 0.0]])
    batch, changed = certify_planar_batch(rows, wanted)
    one = robot_rows(rows.A[0][rows.used[0]], rows.b[0][rows.used[0]], ALPHA)
    assert one.A.shape == (1, 2, 2)  # both neighbours' rows, not one
    velocity, clipped = certify_planar(one, wanted[0])
    assert velocity.shape == (2,) and clipped == changed[0] and clipped and not changed[2]
    np.testing.assert_array_equal(velocity, batch[0])


def test_a_robot_the_turn_cannot_move_keeps_its_turn_rate() -> None:
    """At exactly Ds, facing the neighbour: no chord of the turn cone moves it; it keeps
    its own turn rate and speed 0, and nothing was cut by the clip."""
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(
        np.array([[0.0, 0.0], [DS, 0.0]])
    )
    motion = certify_motion_batch(
        rows,
        np.array([0.0, np.pi]),
        np.array([0.2, 0.0]),
        np.array([0.5, 0.0]),
        0.033,
        turn=True,
        omega_max_radps=8.0,
        execute=lambda v, omega: (v, omega),
    )
    assert motion.turned[0] and not motion.clipped[0]
    assert (motion.v_mps[0], motion.omega_radps[0]) == (0.0, 0.5)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    seed=seeds,
    scale=st.sampled_from([0.0, 1e-9, 1e-4, 1.0]),
    dt=steps_s,
)
def test_arc_step_is_the_exact_arc(seed: int, scale: float, dt: float) -> None:
    """The step the simulator takes (and the certificate's chord form) is the closed-form
    arc, tiny turn rates included; headings wrap to [-pi, pi)."""
    rng = np.random.default_rng(seed)
    count = 8
    positions = rng.uniform(-1.0, 1.0, (count, 2))
    headings = rng.uniform(-np.pi, np.pi, count)
    headings[0] = np.pi - 1e-3  # turning across the wrap
    v = rng.uniform(-0.5, 0.5, count)
    omega = scale * rng.uniform(-10.0, 10.0, count)
    omega[0] = 8.0
    moved, turned = arc_step(positions, headings, v, omega, dt)
    expected, expected_heading = exact_arc(positions, headings, v, omega, dt)
    np.testing.assert_allclose(moved, expected, rtol=0, atol=1e-15)
    assert np.all((turned >= -np.pi) & (turned < np.pi))
    np.testing.assert_allclose(turned, expected_heading, atol=1e-12)


def test_a_saturated_turn_rate_is_certified_as_executed() -> None:
    """A turn rate beyond the wheels' limit (10 > 8 rad/s) is clipped by the wheels; the
    speed is certified along the chord the wheels will drive (8 rad/s), so it passes
    as is rather than through the stop fallback."""
    positions = np.array([[0.0, 0.0], [DS + 0.001, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    headings = np.array([-0.1, np.pi])
    motion = certify_motion_batch(
        rows,
        headings,
        np.array([0.2, 0.0]),
        np.array([10.0, 0.0]),
        0.033,
        turn=False,
        omega_max_radps=8.0,
        execute=executed_by_wheels_batch,
    )
    _, hi = speed_interval_batch(rows, chord_per_unit_speed(headings, np.array([8.0, 0.0]), 0.033))
    np.testing.assert_allclose(motion.omega_radps[0], 8.0, rtol=1e-12)
    np.testing.assert_allclose(motion.v_mps[0], hi[0], rtol=1e-9)
    assert motion.v_mps[0] > 0.0


def test_a_passing_command_is_kept_bit_for_bit() -> None:
    """Any command inside its interval, at its ends too (robots 2 and 3 drive at exactly
    the box along +x, forward and backward): not turned, not clipped, the same floats."""
    rows = CertificateRows(np.zeros((4, 0, 2)), np.zeros((4, 0)), np.zeros((4, 0), bool), ALPHA)
    headings = np.array([0.3, 2.0, 0.0, 0.0])
    v, omega = np.array([0.15, -0.1, ALPHA, -ALPHA]), np.array([1.3, -7.9, 0.0, 0.0])
    v_t, omega_t, turned = chord_turn_batch(rows, headings, v, omega, 0.033, 8.0)
    assert not turned.any()
    assert np.array_equal(v_t, v) and np.array_equal(omega_t, omega)
    motion = certify_motion_batch(
        rows,
        headings,
        v,
        omega,
        0.033,
        turn=True,
        omega_max_radps=8.0,
        execute=lambda v_, w_: (v_, w_),
    )
    assert not motion.turned.any() and not motion.clipped.any()
    np.testing.assert_allclose(motion.v_mps, v, rtol=1e-11)
    assert np.array_equal(motion.omega_radps, omega)


def test_the_turn_bends_the_arc_instead_of_braking() -> None:
    """Passing a neighbour 1 mm outside Ds, heading 2 degrees into it: the bare clip all
    but stops the robot; the turn keeps it at full speed, turning away."""
    positions = np.array([[0.0, 0.0], [DS + 0.001, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    heading, v, omega = np.array([0.49 * np.pi, 0.0]), np.array([0.2, 0.0]), np.zeros(2)
    clip = certify_motion_batch(
        rows,
        heading,
        v,
        omega,
        0.033,
        turn=False,
        omega_max_radps=8.0,
        execute=executed_by_wheels_batch,
    )
    turn = certify_motion_batch(
        rows,
        heading,
        v,
        omega,
        0.033,
        turn=True,
        omega_max_radps=8.0,
        execute=executed_by_wheels_batch,
    )
    assert clip.v_mps[0] < 0.02 and clip.clipped[0]
    assert turn.turned[0] and turn.v_mps[0] > 0.19 and turn.omega_radps[0] > 0.0


@pytest.mark.parametrize("side", [1.0, -1.0])
@pytest.mark.parametrize(("dt", "off_axis_deg"), [(0.033, 85.0), (0.05, 80.0)])
@pytest.mark.parametrize("frame", [0.0, 1.0])
@pytest.mark.parametrize("reverse", [False, True])
def test_the_turn_bends_either_way_within_the_turn_rate_limit(
    side: float, dt: float, off_axis_deg: float, frame: float, reverse: bool
) -> None:
    """Moving along ``frame`` (forward, or backing up while facing the other way) with a
    neighbour 1 mm outside Ds at 85 (80) degrees to its right (left): going straight
    closes on it; the closest allowed chord turns about 5 (10) degrees away, inside the
    7.6 (11.5) degrees a step of 8 rad/s allows, keeps nearly full speed, and ends on the
    row's boundary (the closest chord, not a shorter one)."""
    bearing = frame - side * np.radians(off_axis_deg)
    neighbour = (DS + 0.001) * np.array([np.cos(bearing), np.sin(bearing)])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(
        np.array([[0.0, 0.0], neighbour])
    )
    heading = frame + np.pi if reverse else frame
    speed = -0.2 if reverse else 0.2
    motion = certify_motion_batch(
        rows,
        np.array([heading, bearing + np.pi]),
        np.array([speed, 0.0]),
        np.zeros(2),
        dt,
        turn=True,
        omega_max_radps=8.0,
        execute=lambda v, omega: (v, omega),
    )
    assert motion.turned[0] and not motion.clipped[0]
    assert abs(motion.v_mps[0]) > 0.19 and np.sign(motion.v_mps[0]) == np.sign(speed)
    turn = side * motion.omega_radps[0] * dt / 2.0  # the chord's angle, away from it
    assert np.radians(90.0 - off_axis_deg - 0.5) < turn <= np.radians(90.0 - off_axis_deg)
    chord = (
        motion.v_mps[0] * chord_per_unit_speed(np.array([heading]), motion.omega_radps[:1], dt)[0]
    )
    (row,) = np.flatnonzero(rows.used[0])
    assert abs(rows.A[0, row] @ chord - rows.b[0, row]) <= 1e-10
    with pytest.raises(dataclasses.FrozenInstanceError):
        motion.turned = motion.turned  # type: ignore[misc]


@pytest.mark.parametrize(
    ("omega_max", "dt", "off_axis_deg"), [(8.0, 0.033, 80.0), (100.0, 0.05, 45.0)]
)
def test_the_turn_never_bends_beyond_the_turn_rate_limit(
    omega_max: float, dt: float, off_axis_deg: float
) -> None:
    """Getting clear of a neighbour 80 degrees to the right would take a 10-degree bend;
    a step of 8 rad/s allows 7.6: the turn stays within it. A fast turner (100 rad/s,
    50 ms: past a quarter turn, where the cone is capped at 0.49 pi) bends the full 45
    degrees a neighbour 45 degrees to its right asks for."""
    bearing = -np.radians(off_axis_deg)
    neighbour = (DS + 0.001) * np.array([np.cos(bearing), np.sin(bearing)])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(
        np.array([[0.0, 0.0], neighbour])
    )
    motion = certify_motion_batch(
        rows,
        np.array([0.0, bearing + np.pi]),
        np.array([0.2, 0.0]),
        np.zeros(2),
        dt,
        turn=True,
        omega_max_radps=omega_max,
        execute=lambda v, omega: (v, omega),
    )
    assert motion.turned[0]
    turn = motion.omega_radps[0] * dt / 2.0
    limit = min(0.5 * omega_max * dt, 0.49 * np.pi)
    assert 0.0 < turn <= limit + 1e-12
    if limit > np.radians(90.0 - off_axis_deg):
        assert turn == pytest.approx(np.radians(90.0 - off_axis_deg), abs=np.radians(0.5))


def test_the_certificate_never_calls_the_compiled_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    """Agents run without numba: the certificate's projections take the numpy path."""

    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("the certificate called a compiled kernel")

    monkeypatch.setattr(_kernels, "project_batch", forbidden)
    positions = np.array([[0.0, 0.0], [DS + 0.001, 0.0]])
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    certify_planar_batch(rows, np.array([[0.2, 0.1], [-0.2, 0.0]]))
    chord_turn_batch(rows, np.array([0.1, np.pi]), np.array([0.2, 0.2]), np.zeros(2), 0.033, 8.0)


def test_the_arc_margin_bounds_how_far_an_arc_leaves_its_chord() -> None:
    """|v omega| dt^2 / 8 (0.3 mm at 0.28 m/s, 8 rad/s, 33 ms), the sagitta to leading
    order: measured on the exact arc, at the middle of the step."""
    v, omega, dt = 0.28, 8.0, 0.033
    assert arc_margin_m(v, omega, dt) == pytest.approx(v * omega * dt * dt / 8.0, rel=1e-15)
    assert arc_margin_m(-v, omega, dt) == arc_margin_m(v, -omega, dt) > 0.0
    start = np.zeros((1, 2))
    end, _ = exact_arc(start, [0.0], [v], [omega], dt)
    middle, _ = exact_arc(start, [0.0], [v], [omega], dt / 2.0)
    chord = end[0] / np.linalg.norm(end[0])
    off = abs(chord[0] * middle[0, 1] - chord[1] * middle[0, 0])  # distance to the chord
    assert off <= arc_margin_m(v, omega, dt) <= off * 1.01


def test_wheels_that_creep_when_turning_in_place_make_the_fallback_stop() -> None:
    """Wheels that add 5 cm/s to every command (a bad calibration): at exactly Ds from a
    neighbour ahead no forward speed passes, and turning in place creeps forward too,
    so the robot stops: no speed, no turn."""
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(
        np.array([[0.0, 0.0], [DS, 0.0]])
    )
    motion = certify_motion_batch(
        rows,
        np.array([0.0, 0.5 * np.pi]),
        np.array([0.3, 0.0]),
        np.array([2.0, 0.0]),
        0.033,
        turn=False,
        omega_max_radps=8.0,
        execute=lambda v, omega: (v + 0.05, omega),
    )
    assert (motion.v_mps[0], motion.omega_radps[0]) == (0.0, 0.0)


def test_the_planar_certificate_takes_the_closest_velocity_in_the_box() -> None:
    """Beyond the box in one component: the closest velocity inside it keeps the other
    component (not the whole velocity scaled down)."""
    rows = CertificateRows(np.zeros((5, 0, 2)), np.zeros((5, 0)), np.zeros((5, 0), bool), ALPHA)
    asked = np.array([[0.1, 0.3], [0.1, -0.3], [0.3, 0.1], [-0.3, 0.1], [0.1, -0.15]])
    certified, changed = certify_planar_batch(rows, asked)
    np.testing.assert_allclose(
        certified,
        [[0.1, ALPHA], [0.1, -ALPHA], [ALPHA, 0.1], [-ALPHA, 0.1], [0.1, -0.15]],
        atol=1e-15,
    )
    np.testing.assert_array_equal(changed, [True, True, True, True, False])


def test_saturating_trim_falls_back_to_turning_in_place_or_stopping() -> None:
    """With trim, cutting v can saturate the other wheel; what is executed still passes."""
    wheels = WheelCalibration(gain=0.8, trim=0.3, limit=0.3)
    positions = np.array([[0.0, 0.0], [DS, 0.0]])  # exactly at Ds: no closing allowed
    rows = LocalFilter(FilterParams(DS, 1.0, ALPHA)).certificate_rows_batch(positions)
    motion = certify_motion_batch(
        rows,
        np.array([0.0, np.pi]),
        np.array([0.3, 0.3]),
        np.array([8.0, -8.0]),
        0.05,
        turn=False,
        omega_max_radps=8.0,
        execute=lambda v, w: executed_by_wheels_batch(v, w, wheels),
    )
    after, _ = exact_arc(positions, np.array([0.0, np.pi]), motion.v_mps, motion.omega_radps, 0.05)
    assert barriers(after)[0] >= -ROUNDING


# ---------------------------------------------------------------------------- per robot = batch


@pytest.mark.parametrize("mapper", ["algorithm1", "near_identity"])
def test_a_robots_own_step_equals_the_batched_one(mapper: str) -> None:
    """The agent's per-robot certificate (its own rows, a batch of one) gives what the
    in-process batch gives for it."""
    rng = np.random.default_rng(3)
    count = 7
    positions = tight_swarm(rng, count)
    headings = rng.uniform(-np.pi, np.pi, count)
    goals = rng.uniform(-1.0, 1.0, (count, 2))
    # Half rows: the per-robot step without an exchange (adaptive unicycles' per-robot
    # twin, step_shared, is checked against the batch by the lockstep launch tests).
    config = SimConfig(
        filter="local",
        dynamics="unicycle",
        mapper=mapper,  # type: ignore[arg-type]
        deadlock="none",
        responsibility="half",
    )
    desired = make_commander(config).command_batch(positions, goals, config.dt_s)
    outcome = make_step_filter(config)(positions, desired, headings)
    v, omega = map_to_unicycle(config, outcome.velocities, headings)
    batch = certify_unicycles(config, outcome.rows, headings, v, omega)
    for i in range(count):
        controller = RobotController(config, f"r{i}")
        others = np.delete(np.arange(count), i)
        command = controller.step(
            positions[i],
            float(headings[i]),
            goals[i],
            positions[others],
            neighbor_headings_rad=headings[others],
        )
        np.testing.assert_allclose(command.v_mps, batch.v_mps[i], atol=1e-12)
        np.testing.assert_allclose(command.omega_radps, batch.omega_radps[i], atol=1e-12)
