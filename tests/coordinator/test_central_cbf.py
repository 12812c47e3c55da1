"""Properties of the centralized filter, checked against quadprog (exact active set)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm import CbfSwarmError
from cbfswarm.cbf import FilterParams, FilterStatus
from cbfswarm.coordinator.central_cbf import CentralFilter, central_rows
from tests.support.builders import (
    MAX_SPEED_MPS,
    SAFETY_DISTANCE_M,
    central_reference,
    central_violation,
    random_desired,
    random_swarm,
)

seeds = st.integers(min_value=0, max_value=2**32 - 1)
gammas = st.sampled_from([0.45, 1.0, 5.0, 30.0])
class_ks = st.sampled_from(["linear", "cubic"])


def _filter(
    gamma: float, class_k: str = "linear", prune: bool = True, limit: str = "box"
) -> CentralFilter:
    return CentralFilter(
        FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS, class_k=class_k, speed_limit=limit),
        prune=prune,
    )


@settings(max_examples=100, deadline=None, derandomize=True)
@given(
    seed=seeds,
    count=st.integers(2, 16),
    gamma=gammas,
    class_k=class_ks,
    limit=st.sampled_from(["box", "disc"]),
)
def test_matches_exact_reference_and_satisfies_rows(
    seed: int, count: int, gamma: float, class_k: str, limit: str
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count, density=0.6)
    desired = random_desired(rng, count)
    central = _filter(gamma, class_k, limit=limit)
    result = central.filter(positions, desired)
    expected = central_reference(central.params, positions, desired)
    assert expected is not None
    assert result.status is FilterStatus.OPTIMAL
    np.testing.assert_allclose(result.velocities, expected, atol=1e-6)
    assert central_violation(central.params, positions, result.velocities) <= 1e-8
    assert np.max(np.abs(result.velocities)) <= MAX_SPEED_MPS + 1e-8
    if limit == "disc":  # never faster than alpha (the polygon lies inside the circle)
        assert np.max(np.linalg.norm(result.velocities, axis=1)) <= MAX_SPEED_MPS + 1e-8


@settings(max_examples=100, deadline=None, derandomize=True)
@given(seed=seeds, count=st.integers(2, 24), gamma=gammas, class_k=class_ks)
def test_pruning_leaves_the_optimum_unchanged(
    seed: int, count: int, gamma: float, class_k: str
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count, density=0.3)
    desired = random_desired(rng, count)
    pruned = _filter(gamma, class_k, prune=True).filter(positions, desired)
    full = _filter(gamma, class_k, prune=False).filter(positions, desired)
    assert full.rows == count * (count - 1) // 2
    assert pruned.rows <= full.rows
    np.testing.assert_allclose(pruned.velocities, full.velocities, atol=1e-6)


def test_pruning_drops_far_pairs() -> None:
    positions = np.array([[0.0, 0.0], [0.3, 0.0], [10.0, 0.0]])
    _, _, first, second = central_rows(_filter(1.0).params, positions, prune=True)
    assert list(zip(first.tolist(), second.tolist(), strict=True)) == [(0, 1)]


@settings(max_examples=100, deadline=None, derandomize=True)
@given(seed=seeds, count=st.integers(2, 16), gamma=gammas)
def test_safe_command_passes_unchanged(seed: int, count: int, gamma: float) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count, density=0.6)
    central = _filter(gamma)
    safe = central.filter(positions, random_desired(rng, count)).velocities
    # The solver's optimum may sit 1e-9 outside a row; shrinking it toward u = 0 (which
    # is feasible while every h >= 0) gives a command strictly inside every row.
    safe = 0.999 * safe
    again = central.filter(positions, safe)
    np.testing.assert_array_equal(again.velocities, safe)
    assert not again.modified.any()


def test_far_apart_robots_keep_their_commands_exactly() -> None:
    positions = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    desired = np.array([[0.1, 0.0], [-0.2, 0.05], [0.0, 0.0]])
    result = _filter(1.0).filter(positions, desired)
    np.testing.assert_array_equal(result.velocities, desired)
    assert result.rows == 0 and not result.modified.any()


def test_active_rows_are_counted_per_robot() -> None:
    positions = np.array([[0.0, 0.0], [0.2, 0.0]])
    desired = np.array([[0.2, 0.0], [-0.2, 0.0]])
    result = _filter(1.0).filter(positions, desired)
    assert result.active_constraints == 1
    np.testing.assert_array_equal(result.active_rows, [1, 1])
    # Symmetric head-on: each closes at the same rate, 2*0.2*(u0 - u1) = h.
    h = 0.2**2 - SAFETY_DISTANCE_M**2
    np.testing.assert_allclose(result.velocities[:, 0], [h / 0.8, -h / 0.8], atol=1e-8)


def test_infeasible_when_robots_overlap_and_cannot_separate_fast_enough() -> None:
    # 1 cm apart (h ~ -Ds^2) with a large gain: the required separation rate exceeds
    # what the box allows.
    positions = np.array([[0.0, 0.0], [0.01, 0.0]])
    result = _filter(30.0).filter(positions, np.zeros((2, 2)))
    assert result.status is FilterStatus.INFEASIBLE
    np.testing.assert_array_equal(result.velocities, np.zeros((2, 2)))


@pytest.mark.parametrize(
    ("kwargs", "positions", "desired"),
    [
        ({"safety_distance_m": -0.17}, np.zeros((2, 2)), np.zeros((2, 2))),
        ({"gamma_per_s": 0.0}, np.zeros((2, 2)), np.zeros((2, 2))),
        ({"max_speed_mps": float("inf")}, np.zeros((2, 2)), np.zeros((2, 2))),
        ({"class_k": "exp"}, np.zeros((2, 2)), np.zeros((2, 2))),
        ({}, [[0.0, np.nan], [1.0, 0.0]], np.zeros((2, 2))),
        ({}, np.zeros((3, 2)), np.zeros((2, 2))),
        ({}, np.zeros((3, 3)), np.zeros((3, 3))),
    ],
)
def test_bad_arguments_raise_project_errors(kwargs: dict, positions, desired) -> None:
    params = {"safety_distance_m": 0.17, "gamma_per_s": 1.0, "max_speed_mps": 0.2, **kwargs}
    with pytest.raises(CbfSwarmError) as info:
        CentralFilter(FilterParams(**params)).filter(positions, desired)
    assert isinstance(info.value, ValueError)
