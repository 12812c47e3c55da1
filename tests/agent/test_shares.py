"""Adaptive responsibility: safety properties over random states, convergence on frozen
states, the per-robot filter against the batched one, and lost / late / bad messages."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from cbfswarm.agent import _share_kernels as sk
from cbfswarm.agent.adaptive_batch import AdaptiveLocalFilter
from cbfswarm.agent.controller import PController
from cbfswarm.agent.shares import (
    AgentShares,
    ShareConfig,
    anchor_kappa,
    exchange_radius_m,
    resolve_share_range,
)
from cbfswarm.cbf import FilterParams
from cbfswarm.config import SwarmConfig
from cbfswarm.coordinator.central_cbf import CentralFilter
from cbfswarm.errors import InvalidParameterError
from cbfswarm.sim.scenarios import circle_swap

DS = 0.17
SPEED = 0.2
PROPERTY = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _spread(rng: np.random.Generator, count: int, side_m: float, spacing_m: float) -> np.ndarray:
    points: list[np.ndarray] = []
    while len(points) < count:
        candidate = rng.uniform(-side_m / 2, side_m / 2, 2)
        if all(np.linalg.norm(candidate - p) >= spacing_m for p in points):
            points.append(candidate)
    return np.array(points)


def _min_distance(x: np.ndarray) -> float:
    first, second = np.triu_indices(len(x), 1)
    return float(np.linalg.norm(x[first] - x[second], axis=1).min())


# ----------------------------------------------------------------------- the anchor lemma


@PROPERTY
@given(
    gap=st.floats(DS, 0.6),
    angle=st.floats(0.0, 2 * math.pi),
    velocities=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
    gamma=st.floats(0.1, 10.0),
    dt=st.floats(0.005, 0.1),
    disc=st.booleans(),
)
def test_anchored_lower_ends_fit_in_the_next_bound(
    gap: float, angle: float, velocities: list[float], gamma: float, dt: float, disc: bool
) -> None:
    """lo_ij + lo_ji <= b^t whenever the velocities of t-1 obeyed the pair row (linear
    kappa, single integrators, gamma dt <= 1): every local QP keeps a certificate."""
    assume(gamma * dt <= 1.0)
    params = FilterParams(DS, gamma, SPEED, speed_limit="disc" if disc else "box")
    limit = params.limit()
    w = np.array(velocities).reshape(2, 2) * SPEED
    if disc:
        w = np.array([v * min(1.0, SPEED * 0.99 / max(np.linalg.norm(v), 1e-12)) for v in w])
    x_lo = np.zeros(2)
    x_hi = gap * np.array([math.cos(angle), math.sin(angle)])
    d = x_lo - x_hi
    bound_before = sk.pair_bound(d[0], d[1], DS, gamma, False)
    # The executed velocities obeyed the central row at t-1 (their shares summed to b).
    assume(-2 * d @ w[0] + 2 * d @ w[1] <= bound_before)
    assert np.all(np.abs(w) <= limit.alpha_mps + 1e-12)
    x_lo, x_hi = x_lo + dt * w[0], x_hi + dt * w[1]
    d = x_lo - x_hi
    bound = sk.pair_bound(d[0], d[1], DS, gamma, False)
    kappa = anchor_kappa(params, dt)
    # Raw lower ends (an infinite bound switches the guard off).
    lo_lo, lo_hi = sk.anchor_bounds(2 * d[0], 2 * d[1], *w[0], *w[1], math.inf, kappa)
    assert lo_lo + lo_hi <= bound + 1e-15 * (1.0 + abs(bound))
    # kappa w_i is a certificate: it meets its own row at the lower end exactly.
    assert math.isclose(-2 * d @ (kappa * w[0]), lo_lo, rel_tol=1e-12, abs_tol=1e-15)


# ----------------------------------------------------------------- closed loop, batched


@st.composite
def swarms(draw: st.DrawFn) -> dict:
    count = draw(st.integers(2, 9))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    side = max(0.6, math.sqrt(count) * 0.3)
    limit = draw(st.sampled_from(["box", "disc"]))
    cubic = draw(st.booleans())
    # A sensing radius below the no-bind radius voids the anchor lemma: zero range then.
    sensing = draw(st.sampled_from([math.inf, math.inf, 0.35, 0.6]))
    share_range = (
        "zero" if cubic or sensing < math.inf else draw(st.sampled_from(["zero", "anchor"]))
    )
    return {
        "starts": _spread(rng, count, side, 1.02 * DS),
        "goals": _spread(rng, count, side, 1.02 * DS),
        "gamma": draw(st.floats(0.2, 4.0)) if not cubic else draw(st.floats(5.0, 100.0)),
        "dt": draw(st.floats(0.01, 0.05)),
        "limit": limit,
        "class_k": "cubic" if cubic else "linear",
        "range": share_range,
        "drop": draw(st.sampled_from([0.0, 0.0, 0.3, 0.7])),
        "sensing": sensing,
        "seed": seed,
    }


@PROPERTY
@given(case=swarms())
def test_batched_shares_never_exceed_a_pair_bound_and_no_pair_gets_closer_than_ds(
    case: dict,
) -> None:
    params = FilterParams(DS, case["gamma"], SPEED, case["class_k"], case["limit"])
    adaptive = AdaptiveLocalFilter(
        params,
        case["dt"],
        ShareConfig(case["range"]),
        sensing_radius_m=case["sensing"],
        drop_probability=case["drop"],
        seed=case["seed"],
    )
    controller = PController(1.0, SPEED)
    x = case["starts"].copy()
    smallest = _min_distance(x)
    for _ in range(120):
        result = adaptive.filter_batch(x, controller.command_batch(x, case["goals"]))
        assert result.infeasible_count == 0
        assert np.all(np.linalg.norm(result.velocities, axis=1) <= SPEED * math.sqrt(2) + 1e-12)
        if case["limit"] == "disc":
            assert np.all(np.linalg.norm(result.velocities, axis=1) <= SPEED * (1 + 1e-12))
        x = x + case["dt"] * result.velocities
        smallest = min(smallest, _min_distance(x))
    assert adaptive.max_pair_excess <= 0.0
    assert adaptive.min_anchor_slack >= 0.0
    assert smallest >= DS - 1e-9
    if case["drop"] > 0.0 and adaptive.messages:
        assert adaptive.fallbacks > 0


# -------------------------------------------------------------- frozen-state convergence


@settings(
    max_examples=30,
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow],
)
@given(
    seed=st.integers(0, 2**31 - 1),
    count=st.integers(2, 5),
    limit=st.sampled_from(["box", "disc"]),
    gamma=st.floats(0.3, 3.0),
)
def test_iterated_on_a_frozen_state_the_split_reaches_the_central_optimum_in_range(
    seed: int, count: int, limit: str, gamma: float
) -> None:
    rng = np.random.default_rng(seed)
    x = _spread(rng, count, 0.2 + 0.12 * count, 1.05 * DS)
    heading = rng.uniform(0.0, 2 * math.pi, count)
    desired = 0.99 * SPEED * np.column_stack([np.cos(heading), np.sin(heading)])
    central = CentralFilter(FilterParams(DS, gamma, SPEED, speed_limit=limit)).filter(x, desired)
    optimum = central.velocities
    assume(central.active_constraints > 0)
    params = FilterParams(DS, gamma, SPEED, speed_limit=limit)
    # In range (zero range): some split with 0 <= y gives every robot its optimum's usage.
    first, second = np.triu_indices(count, 1)
    for i, j in zip(first, second, strict=True):
        d = x[i] - x[j]
        if d @ d > exchange_radius_m(params) ** 2:
            continue
        bound = sk.pair_bound(d[0], d[1], DS, gamma, False)
        used_i, used_j = -2 * d @ optimum[i], 2 * d @ optimum[j]
        assume(max(used_i, 0.0) + max(used_j, 0.0) <= bound + 1e-12 * (1.0 + abs(bound)))
    adaptive = AdaptiveLocalFilter(params, 0.033, ShareConfig("zero"))
    zero = np.zeros_like(x)
    for _ in range(3000):
        result = adaptive.filter_batch(x, desired, velocity_prev=zero)
    assert np.abs(result.velocities - optimum).max() <= 1e-4
    assert adaptive.max_pair_excess <= 0.0


# -------------------------------------------------- per robot == batched, lossy messages


def _agents_run(
    steps: int,
    share_range: str,
    drop: float = 0.0,
    late: float = 0.0,
    corrupt: float = 0.0,
    seed: int = 0,
    count: int = 12,
) -> tuple[np.ndarray, float, float, list[AgentShares]]:
    """Agents in lockstep with their own message passing; returns (trajectory, min
    distance, max pair excess (y_ij + y_ji - b) / (1 + |b|), agents)."""
    scenario = circle_swap(count, 1.0, noise_m=0.001, seed=seed)
    ids = scenario.robot_ids
    params = FilterParams(DS, 1.0, SPEED)
    agents = [AgentShares(robot, params, ShareConfig(share_range), 0.033) for robot in ids]
    controller = PController(1.0, SPEED)
    rng = np.random.default_rng(seed)
    x = scenario.start_positions.copy()
    inbox: list[dict[str, tuple[int, float]]] = [{} for _ in ids]
    in_flight: list[tuple[int, int, str, int, float]] = []
    trajectory = [x.copy()]
    worst = -math.inf
    for tick in range(steps):
        desired = controller.command_batch(x, scenario.goals)
        steps_out = [
            agent.step(
                tick, x[i], desired[i], {ids[j]: x[j] for j in range(count) if j != i}, inbox[i]
            )
            for i, agent in enumerate(agents)
        ]
        for i in range(count):
            for j in range(i + 1, count):
                mine, theirs = steps_out[i].pairs.get(ids[j]), steps_out[j].pairs.get(ids[i])
                if mine is not None and theirs is not None:
                    assert mine.bound == theirs.bound
                    excess = (mine.share + theirs.share - mine.bound) / (1 + abs(mine.bound))
                    worst = max(worst, excess)
        for message in [m for m in in_flight if m[0] == tick + 1]:
            _, to, sender, tagged, q = message
            inbox[to][sender] = (tagged, q)
        in_flight = [m for m in in_flight if m[0] > tick + 1]
        for i, step in enumerate(steps_out):
            for neighbour, q in step.claims:
                j = ids.index(neighbour)
                draw = rng.random()
                if draw < drop:
                    continue
                if draw < drop + late:
                    in_flight.append((tick + 2, j, ids[i], tick, q))  # one tick late
                elif draw < drop + late + corrupt:
                    inbox[j][ids[i]] = (tick - 3, q)  # a stale tag
                else:
                    inbox[j][ids[i]] = (tick, q)
        x = x + 0.033 * np.array([step.velocity for step in steps_out])
        trajectory.append(x.copy())
    return np.array(trajectory), _min_distance_over(trajectory), worst, agents


def _min_distance_over(trajectory: list[np.ndarray]) -> float:
    return min(_min_distance(x) for x in trajectory)


@pytest.mark.parametrize("share_range", ["anchor", "zero"])
def test_agents_in_lockstep_equal_the_batched_filter(share_range: str) -> None:
    steps = 250
    agents_trajectory, _, worst, _ = _agents_run(steps, share_range)
    scenario = circle_swap(12, 1.0, noise_m=0.001, seed=0)
    adaptive = AdaptiveLocalFilter(
        FilterParams(DS, 1.0, SPEED), 0.033, ShareConfig(share_range), robot_ids=scenario.robot_ids
    )
    controller = PController(1.0, SPEED)
    x = scenario.start_positions.copy()
    batched = [x.copy()]
    for _ in range(steps):
        desired = controller.command_batch(x, scenario.goals)
        x = x + 0.033 * adaptive.filter_batch(x, desired).velocities
        batched.append(x.copy())
    np.testing.assert_allclose(agents_trajectory, np.array(batched), atol=1e-12, rtol=0)
    assert worst <= 0.0


@settings(max_examples=12, deadline=None)
@given(
    drop=st.sampled_from([0.0, 0.2, 0.5]),
    late=st.sampled_from([0.0, 0.3]),
    corrupt=st.sampled_from([0.0, 0.1]),
    share_range=st.sampled_from(["anchor", "zero"]),
    seed=st.integers(0, 1000),
)
def test_lost_late_and_stale_messages_never_let_shares_exceed_the_bound(
    drop: float, late: float, corrupt: float, share_range: str, seed: int
) -> None:
    _, smallest, worst, agents = _agents_run(
        160, share_range, drop, late, corrupt, seed=seed, count=8
    )
    assert worst <= 0.0
    assert smallest >= DS - 1e-9
    fallbacks = sum(a.counters.fallbacks for a in agents)
    if drop + late + corrupt > 0:
        assert fallbacks > 0
    if late + corrupt > 0:
        assert sum(a.counters.stale for a in agents) > 0


def test_a_robot_that_missed_a_tick_takes_its_lower_end_everywhere() -> None:
    params = FilterParams(DS, 1.0, SPEED)
    agent = AgentShares("r0", params, ShareConfig("zero"), 0.033)
    neighbours = {"r1": np.array([0.25, 0.0])}
    first = agent.step(0, np.zeros(2), np.array([0.2, 0.0]), neighbours, {})
    assert first.pairs["r1"].rule == "new"
    # Tick 1 is missed; at tick 2 it holds no state of tick 1: the lower end (0).
    later = agent.step(2, np.zeros(2), np.array([0.2, 0.0]), neighbours, {"r1": (1, 0.1)})
    assert later.pairs["r1"].rule == "fallback" and later.pairs["r1"].share == 0.0
    assert agent.counters.gaps == 1
    assert later.velocity[0] <= 1e-12  # it may not approach r1 at all
    restarted = AgentShares("r0", params, ShareConfig("zero"), 0.033)
    again = restarted.step(5, np.zeros(2), np.array([0.2, 0.0]), neighbours, {"r1": (4, 0.1)})
    assert again.pairs["r1"].rule == "fallback" and again.pairs["r1"].share == 0.0


# ------------------------------------------------------------------------ configuration


def test_the_share_range_is_chosen_where_its_proof_holds() -> None:
    assert resolve_share_range(SwarmConfig(), exact=True) == "anchor"
    assert resolve_share_range(SwarmConfig(), exact=False) == "zero"
    assert resolve_share_range(SwarmConfig(dynamics="unicycle"), exact=True) == "zero"
    assert resolve_share_range(SwarmConfig(class_k="cubic"), exact=True) == "zero"
    assert resolve_share_range(SwarmConfig(share_range="zero"), exact=True) == "zero"
    assert resolve_share_range(SwarmConfig(sensing_radius_m=0.5), exact=True) == "zero"
    assert resolve_share_range(SwarmConfig(sensing_radius_m=5.0), exact=True) == "anchor"
    with pytest.raises(InvalidParameterError, match="exact shared data"):
        resolve_share_range(SwarmConfig(share_range="anchor"), exact=False)
    for bad in (
        {"dynamics": "unicycle"},
        {"class_k": "cubic"},
        {"gamma_per_s": 40.0},
        {"sensing_radius_m": 0.5},
    ):
        with pytest.raises(InvalidParameterError, match="anchored range"):
            SwarmConfig(share_range="anchor", **bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidParameterError):
        ShareConfig("anchor", rho=0.0)
    with pytest.raises(InvalidParameterError):
        ShareConfig("anchor", relaxation=2.0)
