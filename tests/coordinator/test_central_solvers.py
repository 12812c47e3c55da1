"""Every solver configuration of the centralized filter finds the exact optimum."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm import CbfSwarmError
from cbfswarm.cbf import FilterParams, FilterStatus
from cbfswarm.coordinator.central_cbf import CentralFilter
from tests.support.builders import (
    MAX_SPEED_MPS,
    SAFETY_DISTANCE_M,
    central_reference,
    central_violation,
    random_desired,
    random_swarm,
)

seeds = st.integers(min_value=0, max_value=2**32 - 1)
configurations = [
    ("daqp", True),
    ("daqp", False),
    ("proxsuite", True),
    ("proxsuite", False),
]


@pytest.mark.parametrize(("solver", "working_set"), configurations)
@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    seed=seeds,
    count=st.integers(2, 20),
    gamma=st.sampled_from([0.45, 1.0, 5.0, 100.0]),
    class_k=st.sampled_from(["linear", "cubic"]),
)
def test_each_configuration_matches_quadprog(
    solver: str, working_set: bool, seed: int, count: int, gamma: float, class_k: str
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count, density=0.6)
    desired = random_desired(rng, count)
    central = CentralFilter(
        FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS, class_k=class_k),
        solver=solver,
        working_set=working_set,
    )
    result = central.filter(positions, desired)
    expected = central_reference(central.params, positions, desired)
    assert expected is not None
    assert result.status is FilterStatus.OPTIMAL
    np.testing.assert_allclose(result.velocities, expected, atol=1e-6)
    assert central_violation(central.params, positions, result.velocities) <= 1e-8


@pytest.mark.parametrize("solver", ["daqp", "proxsuite"])
@settings(max_examples=15, deadline=None, derandomize=True)
@given(seed=seeds, count=st.integers(3, 16))
def test_warm_start_along_a_run_keeps_the_exact_optimum(solver: str, seed: int, count: int) -> None:
    """Consecutive states (the warm start carries the previous active set) stay exact."""
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count, density=0.5)
    goals = -positions
    central = CentralFilter(
        FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS), solver=solver, working_set=True
    )
    for _ in range(25):
        desired = np.clip(goals - positions, -MAX_SPEED_MPS, MAX_SPEED_MPS)
        result = central.filter(positions, desired)
        expected = central_reference(central.params, positions, desired)
        assert expected is not None and result.status is FilterStatus.OPTIMAL
        np.testing.assert_allclose(result.velocities, expected, atol=1e-6)
        positions = positions + 0.033 * result.velocities


def test_default_solver_is_daqp_when_installed() -> None:
    pytest.importorskip("daqp")
    central = CentralFilter(FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS))
    assert central.solver == "daqp" and central.working_set


def test_unknown_solver_is_refused() -> None:
    with pytest.raises(CbfSwarmError):
        CentralFilter(FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS), solver="cvxopt")
