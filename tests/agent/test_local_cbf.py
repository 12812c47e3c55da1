"""Properties of the decentralized half-shared filter, checked against quadprog."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm import CbfSwarmError
from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.agent.rows import RowTerms
from cbfswarm.agent.shares import AgentShares, ShareConfig
from cbfswarm.cbf import FilterParams, FilterStatus, no_bind_radius_m
from tests.support.builders import (
    MAX_SPEED_MPS,
    QUADPROG_AGREEMENT_MPS,
    SAFETY_DISTANCE_M,
    central_violation,
    local_reference,
    random_desired,
    random_swarm,
)

TOLERANCE = 1e-9
seeds = st.integers(min_value=0, max_value=2**32 - 1)
gammas = st.sampled_from([0.45, 1.0, 5.0, 30.0])
counts = st.integers(min_value=2, max_value=12)
class_ks = st.sampled_from(["linear", "cubic"])


def _filter(
    gamma: float, class_k: str = "linear", radius: float = np.inf, solver: str = "exact"
) -> LocalFilter:
    return LocalFilter(
        FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS, class_k=class_k),
        radius,
        solver=solver,
    )  # type: ignore[arg-type]


def _own_rows_violation(local: LocalFilter, position, velocity, neighbors) -> float:
    normal, rhs = local.params.pair_terms(position[None, :] - neighbors)
    lhs = -(normal @ velocity)
    return float(np.max(lhs - 0.5 * rhs)) if len(neighbors) else -np.inf


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=seeds, count=counts, gamma=gammas, class_k=class_ks)
def test_result_satisfies_own_rows_and_box(
    seed: int, count: int, gamma: float, class_k: str
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count)
    desired = random_desired(rng, count)
    local = _filter(gamma, class_k)
    for i in range(count):
        others = np.delete(positions, i, axis=0)
        result = local.filter(positions[i], desired[i], others)
        assert result.status is FilterStatus.OPTIMAL  # h >= 0 everywhere: u = 0 is feasible
        assert np.max(np.abs(result.velocity)) <= MAX_SPEED_MPS + TOLERANCE
        assert _own_rows_violation(local, positions[i], result.velocity, others) <= TOLERANCE


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=seeds, count=counts, gamma=gammas, class_k=class_ks)
def test_half_shared_results_satisfy_every_central_row(
    seed: int, count: int, gamma: float, class_k: str
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count)
    desired = random_desired(rng, count)
    local = _filter(gamma, class_k, radius=no_bind_radius_m(_filter(gamma, class_k).params))
    batch = local.filter_batch(positions, desired)
    assert central_violation(local.params, positions, batch.velocities) <= 2 * TOLERANCE


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    seed=seeds,
    count=counts,
    gamma=gammas,
    class_k=class_ks,
    limit=st.sampled_from(["box", "disc"]),
)
def test_matches_exact_reference(
    seed: int, count: int, gamma: float, class_k: str, limit: str
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count)
    desired = random_desired(rng, count)
    local = LocalFilter(
        FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS, class_k=class_k, speed_limit=limit)
    )
    batch = local.filter_batch(positions, desired)
    for i in range(count):
        others = np.delete(positions, i, axis=0)
        expected = local_reference(local.params, positions[i], desired[i], others)
        assert expected is not None
        single = local.filter(positions[i], desired[i], others)
        np.testing.assert_allclose(single.velocity, expected, atol=QUADPROG_AGREEMENT_MPS)
        np.testing.assert_allclose(batch.velocities[i], expected, atol=QUADPROG_AGREEMENT_MPS)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=seeds, count=counts, gamma=gammas)
def test_proxsuite_path_matches_reference(seed: int, count: int, gamma: float) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count)
    desired = random_desired(rng, count)
    local = _filter(gamma, solver="proxsuite")
    for i in range(count):
        others = np.delete(positions, i, axis=0)
        expected = local_reference(local.params, positions[i], desired[i], others)
        result = local.filter(positions[i], desired[i], others)
        np.testing.assert_allclose(result.velocity, expected, atol=1e-6)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=seeds, count=counts, gamma=gammas, class_k=class_ks)
def test_safe_command_passes_unchanged(seed: int, count: int, gamma: float, class_k: str) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count)
    local = _filter(gamma, class_k)
    # A filter output satisfies every row, so it is a safe command: filtering it again
    # must return it bit for bit and report no change.
    safe = local.filter_batch(positions, random_desired(rng, count)).velocities
    again = local.filter_batch(positions, safe)
    np.testing.assert_array_equal(again.velocities, safe)
    assert not again.modified.any()
    for i in range(count):
        result = local.filter(positions[i], safe[i], np.delete(positions, i, axis=0))
        np.testing.assert_array_equal(result.velocity, safe[i])
        assert not result.modified


@settings(max_examples=80, deadline=None, derandomize=True)
@given(seed=seeds, count=st.integers(3, 12), gamma=gammas)
def test_sensing_radius_selects_neighbours(seed: int, count: int, gamma: float) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count, density=0.2)
    desired = random_desired(rng, count)
    radius = 0.5
    local = _filter(gamma, radius=radius)
    batch = local.filter_batch(positions, desired)
    for i in range(count):
        distance = np.linalg.norm(positions - positions[i], axis=1)
        near = (distance <= radius) & (distance > 0)
        expected = local_reference(local.params, positions[i], desired[i], positions[near])
        np.testing.assert_allclose(batch.velocities[i], expected, atol=QUADPROG_AGREEMENT_MPS)
        np.testing.assert_allclose(
            local.filter(positions[i], desired[i], np.delete(positions, i, 0)).velocity,
            expected,
            atol=QUADPROG_AGREEMENT_MPS,
        )


def test_beyond_no_bind_radius_rows_change_nothing() -> None:
    rng = np.random.default_rng(7)
    positions = random_swarm(rng, 30, density=0.3)
    desired = random_desired(rng, 30)
    local_all = _filter(1.0)
    radius = no_bind_radius_m(local_all.params)
    local_near = _filter(1.0, radius=radius)
    np.testing.assert_allclose(
        local_near.filter_batch(positions, desired).velocities,
        local_all.filter_batch(positions, desired).velocities,
        atol=1e-12,
    )


def test_responsibility_one_takes_the_whole_row() -> None:
    local = _filter(1.0)
    position, neighbor = np.array([0.0, 0.0]), np.array([[0.3, 0.0]])
    desired = np.array([0.2, 0.0])
    half = local.filter(position, desired, neighbor)
    full = local.filter(position, desired, neighbor, RowTerms.uniform(1, 1.0))
    h = 0.3**2 - SAFETY_DISTANCE_M**2
    # Row: -2 d^T u <= share * gamma * h with d = (-0.3, 0): 0.6 u_x <= share * h.
    assert half.velocity[0] == pytest.approx(0.5 * h / 0.6, abs=1e-12)
    assert full.velocity[0] == pytest.approx(h / 0.6, abs=1e-12)
    assert half.active_neighbors == (0,) and full.active_neighbors == (0,)
    batch = local.filter_batch(
        np.vstack([position, neighbor]), np.array([desired, [0.0, 0.0]]), cooperative=[True, False]
    )
    assert batch.velocities[0, 0] == pytest.approx(h / 0.6, abs=1e-12)


def test_contradictory_rows_brake_and_say_infeasible() -> None:
    # A robot squeezed between two neighbours closer than Ds on both sides must move
    # away from both at once: impossible.
    local = _filter(5.0)
    result = local.filter([0.0, 0.0], [0.1, 0.0], [[0.1, 0.0], [-0.1, 0.0]])
    assert result.status is FilterStatus.INFEASIBLE
    np.testing.assert_array_equal(result.velocity, [0.0, 0.0])
    batch = local.filter_batch([[0.0, 0.0], [0.1, 0.0], [-0.1, 0.0]], np.zeros((3, 2)))
    assert batch.status[0] == FilterStatus.INFEASIBLE.value
    assert batch.infeasible_count >= 1
    np.testing.assert_array_equal(batch.velocities[0], [0.0, 0.0])


def test_no_neighbours_returns_desired() -> None:
    result = _filter(1.0).filter([0.0, 0.0], [0.1, -0.2], np.zeros((0, 2)))
    np.testing.assert_array_equal(result.velocity, [0.1, -0.2])
    assert result.rows.count == 0 and not result.modified


@pytest.mark.parametrize(
    ("kwargs", "call"),
    [
        ({"safety_distance_m": -0.1}, None),
        ({"gamma_per_s": float("nan")}, None),
        ({"max_speed_mps": 0.0}, None),
        ({"sensing_radius_m": -1.0}, None),
        ({"class_k": "quartic"}, None),
        ({}, {"position": [np.nan, 0.0]}),
        ({}, {"desired": [0.1, 0.2, 0.3]}),
        ({}, {"neighbor_positions": [[0.0, 1.0, 2.0]]}),
        ({}, {"neighbor_positions": [[np.inf, 1.0]]}),
        ({}, {"terms": RowTerms(np.array([1.5]))}),
    ],
)
def test_bad_arguments_raise_project_errors(kwargs: dict, call: dict | None) -> None:
    params = {"safety_distance_m": 0.17, "gamma_per_s": 1.0, "max_speed_mps": 0.2, **kwargs}
    sensing = params.pop("sensing_radius_m", float("inf"))
    with pytest.raises(CbfSwarmError) as info:
        local = LocalFilter(FilterParams(**params), sensing)
        args = {"position": [0.0, 0.0], "desired": [0.1, 0.0], "neighbor_positions": [[0.5, 0.0]]}
        args.update(call or {})
        local.filter(**args)
    assert isinstance(info.value, ValueError)


def test_batch_shape_mismatch_raises() -> None:
    with pytest.raises(ValueError, match="desired"):
        _filter(1.0).filter_batch(np.zeros((3, 2)), np.zeros((2, 2)))


def test_a_neighbour_at_the_very_same_point_makes_the_robot_brake() -> None:
    """Two robots at one point: the pair row has a zero normal and a negative bound, so
    no velocity meets it. The 2-D projection skips zero rows; the filter must not
    return the desired velocity as optimal (it did), but brake."""
    local = _filter(1.0)
    result = local.filter(np.zeros(2), np.array([0.1, 0.05]), np.zeros((1, 2)))
    assert result.rows.impossible
    assert result.status is FilterStatus.INFEASIBLE
    np.testing.assert_array_equal(result.velocity, [0.0, 0.0])
    shares = AgentShares("r0", local.params, ShareConfig("zero"), 0.033)
    step = shares.step(0, np.zeros(2), np.array([0.1, 0.05]), {"r1": np.zeros(2)}, {})
    assert step.status is FilterStatus.INFEASIBLE
    np.testing.assert_array_equal(step.velocity, [0.0, 0.0])
