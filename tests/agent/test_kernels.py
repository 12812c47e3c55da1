"""The compiled kernels give the numpy paths' results; the grid finds every close pair."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent import _kernels
from cbfswarm.agent.local_cbf import LocalFilter, _all_pairs_within, _candidate_pairs
from cbfswarm.agent.qp2d import project_onto_polygons
from cbfswarm.cbf import no_bind_radius_m
from tests.support.builders import (
    MAX_SPEED_MPS,
    SAFETY_DISTANCE_M,
    local_reference,
    quadprog_projection,
    random_desired,
    random_swarm,
)

seeds = st.integers(min_value=0, max_value=2**32 - 1)
needs_numba = pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba is not installed")


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=needs_numba)])
@settings(max_examples=120, deadline=None, derandomize=True)
@given(seed=seeds, rows=st.integers(1, 14), batch=st.integers(1, 30))
def test_both_projection_paths_match_quadprog(
    compiled: bool, seed: int, rows: int, batch: int
) -> None:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(batch, rows, 2))
    b = rng.normal(size=(batch, rows)) + 0.5
    used = rng.random((batch, rows)) < 0.85
    target = rng.normal(scale=2.0, size=(batch, 2))
    result = project_onto_polygons(target, A, b, used, compiled=compiled)
    other = project_onto_polygons(target, A, b, used, compiled=not compiled)
    np.testing.assert_array_equal(result.feasible, other.feasible)
    np.testing.assert_allclose(result.solution, other.solution, atol=1e-12)
    np.testing.assert_array_equal(result.active, other.active)
    for k in range(batch):
        expected = quadprog_projection(target[k], A[k][used[k]], b[k][used[k]], box=1e6)
        assert result.feasible[k] == (expected is not None)
        if expected is not None:
            np.testing.assert_allclose(result.solution[k], expected, atol=1e-8)


@needs_numba
@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=seeds, rows=st.integers(0, 12))
def test_single_projection_matches_batch(seed: int, rows: int) -> None:
    rng = np.random.default_rng(seed)
    A = np.concatenate([rng.normal(size=(rows, 2)), np.eye(2), -np.eye(2)])
    b = np.concatenate([rng.normal(size=rows) + 0.5, np.ones(4)])
    target = rng.normal(scale=2.0, size=2)
    solution, feasible, active = _kernels.project_single(target, A, b)
    batch = project_onto_polygons(target[None], A[None], b[None], compiled=False)
    assert feasible == batch.feasible[0]
    np.testing.assert_allclose(solution, batch.solution[0], atol=1e-12)
    np.testing.assert_array_equal(active, batch.active[0])


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    seed=seeds,
    count=st.integers(2, 400),
    spread=st.floats(0.1, 30.0),
    radius=st.floats(0.01, 5.0),
)
def test_grid_pairs_equal_brute_force(seed: int, count: int, spread: float, radius: float) -> None:
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-spread, spread, size=(count, 2))
    if count > 3:  # duplicates and robots on cell borders
        positions[1] = positions[0]
        positions[2] = positions[0] + [radius, 0.0]
    first, second = _candidate_pairs(positions, radius)
    expected_first, expected_second = _all_pairs_within(positions, radius)
    np.testing.assert_array_equal(first, expected_first)
    np.testing.assert_array_equal(second, expected_second)


@needs_numba
@pytest.mark.parametrize("radius", [np.inf, 0.4, 1.0])
@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    seed=seeds,
    count=st.integers(2, 90),
    gamma=st.sampled_from([0.45, 1.0, 5.0, 30.0]),
    class_k=st.sampled_from(["linear", "cubic"]),
    limit=st.sampled_from(["box", "disc"]),
)
def test_compiled_batch_equals_numpy_batch(
    radius: float, seed: int, count: int, gamma: float, class_k: str, limit: str
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count, density=0.4)
    desired = random_desired(rng, count)
    cooperative = rng.random(count) < 0.8
    local = LocalFilter(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS, radius, class_k, speed_limit=limit)
    compiled = local.filter_batch(positions, desired, cooperative)
    try:
        _kernels.AVAILABLE = False
        reference = local.filter_batch(positions, desired, cooperative)
    finally:
        _kernels.AVAILABLE = True
    np.testing.assert_allclose(compiled.velocities, reference.velocities, atol=1e-12)
    np.testing.assert_array_equal(compiled.status, reference.status)
    np.testing.assert_array_equal(compiled.rows, reference.rows)
    np.testing.assert_array_equal(compiled.active_rows, reference.active_rows)
    np.testing.assert_array_equal(compiled.modified, reference.modified)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=seeds, count=st.integers(2, 100), gamma=st.sampled_from([1.0, 5.0]))
def test_unlimited_sensing_searches_no_farther_than_rows_can_bind(
    seed: int, count: int, gamma: float
) -> None:
    """Infinite sensing uses the no-bind radius: same solutions as every robot's QP."""
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count, density=0.3)
    desired = random_desired(rng, count)
    local = LocalFilter(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS)
    assert np.isfinite(no_bind_radius_m(local.params))
    batch = local.filter_batch(positions, desired)
    for i in range(count):
        expected = local_reference(
            local.params, positions[i], desired[i], np.delete(positions, i, axis=0)
        )
        np.testing.assert_allclose(batch.velocities[i], expected, atol=1e-8)


@needs_numba
@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=seeds, count=st.integers(2, 12), gamma=st.sampled_from([1.0, 5.0]))
def test_single_robot_filter_same_with_and_without_numba(
    seed: int, count: int, gamma: float
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count)
    desired = random_desired(rng, count)
    local = LocalFilter(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS)
    for i in range(count):
        others = np.delete(positions, i, axis=0)
        compiled = local.filter(positions[i], desired[i], others)
        try:
            _kernels.AVAILABLE = False
            reference = local.filter(positions[i], desired[i], others)
        finally:
            _kernels.AVAILABLE = True
        np.testing.assert_allclose(compiled.velocity, reference.velocity, atol=1e-12)
        assert compiled.status is reference.status
        assert compiled.active_neighbors == reference.active_neighbors
