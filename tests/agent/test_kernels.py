"""The compiled kernels give the numpy paths' results; the grid finds every close pair.

Each parity test builds its reference with the numpy path for real (``compiled=False``),
and :func:`test_the_numpy_path_never_calls_the_kernels` checks that such a filter does
not reach the compiled code; CI also runs the filter tests with
``CBFSWARM_KERNELS=numpy`` (scripts/test). Both paths share their tolerances
(:mod:`cbfswarm.agent._kernels`), and so do these tests.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent import _kernels
from cbfswarm.agent._kernels import AGREEMENT_MPS
from cbfswarm.agent.local_cbf import LocalFilter, all_pairs_within, candidate_pairs
from cbfswarm.agent.qp2d import project_onto_polygons
from cbfswarm.cbf import FilterParams, no_bind_radius_m
from cbfswarm.errors import ConfigError
from tests.support.builders import (
    MAX_SPEED_MPS,
    QUADPROG_AGREEMENT_MPS,
    SAFETY_DISTANCE_M,
    local_reference,
    quadprog_projection,
    random_desired,
    random_swarm,
)

seeds = st.integers(min_value=0, max_value=2**32 - 1)
needs_numba = pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba is not installed")


def random_polygons(
    seed: int, rows: int, batch: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(target, A, b, used) of ``batch`` random projection problems."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(batch, rows, 2))
    b = rng.normal(size=(batch, rows)) + 0.5
    used = rng.random((batch, rows)) < 0.85
    target = rng.normal(scale=2.0, size=(batch, 2))
    return target, A, b, used


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=needs_numba)])
@settings(max_examples=120, deadline=None, derandomize=True)
@given(seed=seeds, rows=st.integers(1, 14), batch=st.integers(1, 30))
def test_both_projection_paths_match_quadprog(
    compiled: bool, seed: int, rows: int, batch: int
) -> None:
    target, A, b, used = random_polygons(seed, rows, batch)
    result = project_onto_polygons(target, A, b, used, compiled=compiled)
    for k in range(batch):
        expected = quadprog_projection(target[k], A[k][used[k]], b[k][used[k]], box=1e6)
        assert result.feasible[k] == (expected is not None)
        if expected is not None:
            np.testing.assert_allclose(result.solution[k], expected, atol=QUADPROG_AGREEMENT_MPS)


@needs_numba
@settings(max_examples=120, deadline=None, derandomize=True)
@given(seed=seeds, rows=st.integers(1, 14), batch=st.integers(1, 30))
def test_compiled_projection_equals_numpy_projection(seed: int, rows: int, batch: int) -> None:
    target, A, b, used = random_polygons(seed, rows, batch)
    compiled = project_onto_polygons(target, A, b, used, compiled=True)
    reference = project_onto_polygons(target, A, b, used, compiled=False)
    np.testing.assert_array_equal(compiled.feasible, reference.feasible)
    np.testing.assert_allclose(compiled.solution, reference.solution, rtol=0, atol=AGREEMENT_MPS)
    np.testing.assert_array_equal(compiled.active, reference.active)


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
    np.testing.assert_allclose(solution, batch.solution[0], rtol=0, atol=AGREEMENT_MPS)
    np.testing.assert_array_equal(active, batch.active[0])


@pytest.fixture
def kernels_forbidden(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every compiled entry point raises: code that still runs took the numpy path."""

    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("the numpy path called a compiled kernel")

    for name in ("project_batch", "project_single", "local_step"):
        monkeypatch.setattr(_kernels, name, forbidden)
    yield


def _some_swarm(seed: int = 3, count: int = 12) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return random_swarm(rng, count, density=0.4), random_desired(rng, count)


def test_the_numpy_path_never_calls_the_kernels(kernels_forbidden: None) -> None:
    positions, desired = _some_swarm()
    local = LocalFilter(FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS), compiled=False)
    assert local.compiled is False
    batch = local.filter_batch(positions, desired)
    single = local.filter(positions[0], desired[0], positions[1:])
    np.testing.assert_array_equal(single.velocity, batch.velocities[0])
    target, A, b, used = random_polygons(0, 6, 5)
    project_onto_polygons(target, A, b, used, compiled=False)


@pytest.mark.parametrize("value", ["numpy", " NumPy "])
def test_the_environment_selects_the_numpy_path(
    monkeypatch: pytest.MonkeyPatch, kernels_forbidden: None, value: str
) -> None:
    monkeypatch.setenv(_kernels.ENV_VAR, value)
    assert _kernels.use_by_default() is False
    local = LocalFilter(FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS))
    assert local.compiled is False
    positions, desired = _some_swarm()
    local.filter_batch(positions, desired)  # would raise on a compiled call
    target, A, b, used = random_polygons(0, 6, 5)
    project_onto_polygons(target, A, b, used)
    # An explicit choice still wins over the environment.
    if _kernels.AVAILABLE:
        assert LocalFilter(
            FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS), compiled=True
        ).compiled


@pytest.mark.parametrize("value", ["", "auto", "compiled"])
def test_the_environment_default_and_compiled(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv(_kernels.ENV_VAR, value)
    if value == "compiled" and not _kernels.AVAILABLE:
        with pytest.raises(ConfigError, match="numba is not installed"):
            LocalFilter(FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS))
        return
    expected = True if value == "compiled" else _kernels.AVAILABLE
    assert LocalFilter(FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS)).compiled is expected


def test_an_unknown_kernel_choice_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(_kernels.ENV_VAR, "fortran")
    with pytest.raises(ConfigError, match="CBFSWARM_KERNELS must be"):
        LocalFilter(FilterParams(SAFETY_DISTANCE_M, 1.0, MAX_SPEED_MPS))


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
    first, second = candidate_pairs(positions, radius)
    expected_first, expected_second = all_pairs_within(positions, radius)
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
    fast = LocalFilter(
        FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS, class_k=class_k, speed_limit=limit),
        radius,
        compiled=True,
    )
    numpy = LocalFilter(
        FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS, class_k=class_k, speed_limit=limit),
        radius,
        compiled=False,
    )
    compiled = fast.filter_batch(positions, desired, cooperative)
    reference = numpy.filter_batch(positions, desired, cooperative)
    np.testing.assert_allclose(
        compiled.velocities, reference.velocities, rtol=0, atol=AGREEMENT_MPS
    )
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
    local = LocalFilter(FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS))
    assert np.isfinite(no_bind_radius_m(local.params))
    batch = local.filter_batch(positions, desired)
    for i in range(count):
        expected = local_reference(
            local.params, positions[i], desired[i], np.delete(positions, i, axis=0)
        )
        np.testing.assert_allclose(batch.velocities[i], expected, atol=QUADPROG_AGREEMENT_MPS)


@needs_numba
@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=seeds, count=st.integers(2, 12), gamma=st.sampled_from([1.0, 5.0]))
def test_single_robot_filter_same_with_and_without_numba(
    seed: int, count: int, gamma: float
) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, count)
    desired = random_desired(rng, count)
    fast = LocalFilter(FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS), compiled=True)
    numpy = LocalFilter(FilterParams(SAFETY_DISTANCE_M, gamma, MAX_SPEED_MPS), compiled=False)
    for i in range(count):
        others = np.delete(positions, i, axis=0)
        compiled = fast.filter(positions[i], desired[i], others)
        reference = numpy.filter(positions[i], desired[i], others)
        np.testing.assert_allclose(
            compiled.velocity, reference.velocity, rtol=0, atol=AGREEMENT_MPS
        )
        assert compiled.status is reference.status
        assert compiled.active_neighbors == reference.active_neighbors
