"""The exact 2-D projection solver agrees with quadprog on random problems.

The path is the default one: compiled when numba is installed, numpy under
``CBFSWARM_KERNELS=numpy`` (scripts/test runs this module both ways). The kernels' own
projection (``cbfswarm.agent._kernels``), which an agent's adaptive filter runs as
plain Python, is checked the same way through :class:`AgentShares` (its executed QP
with the rows of neighbours it takes alone, and nothing else).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent import _kernels
from cbfswarm.agent.qp2d import FEASIBILITY_TOLERANCE, project_onto_polygons
from cbfswarm.agent.rows import RobotRows
from cbfswarm.agent.shares import AgentShares, ShareConfig
from cbfswarm.cbf import FilterParams, FilterStatus
from tests.support.builders import QUADPROG_AGREEMENT_MPS, quadprog_projection


@settings(max_examples=200, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 16), batch=st.integers(1, 40))
def test_random_polygons_match_quadprog(seed: int, rows: int, batch: int) -> None:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(batch, rows, 2))
    b = rng.normal(size=(batch, rows)) + 0.5
    target = rng.normal(scale=2.0, size=(batch, 2))
    result = project_onto_polygons(target, A, b)
    for k in range(batch):
        expected = quadprog_projection(target[k], A[k], b[k], box=1e6)
        assert result.feasible[k] == (expected is not None)
        if expected is not None:
            np.testing.assert_allclose(result.solution[k], expected, atol=QUADPROG_AGREEMENT_MPS)
            residual = A[k] @ result.solution[k] - b[k]
            assert np.all(residual <= 1e-9)
            # Active rows are exactly the ones that hold with equality.
            np.testing.assert_array_equal(
                result.active[k],
                np.abs(residual)
                <= FEASIBILITY_TOLERANCE
                * (1 + np.abs(b[k]) + np.linalg.norm(A[k], axis=1) * np.linalg.norm(target[k])),
            )
        else:
            np.testing.assert_array_equal(result.solution[k], [0.0, 0.0])


def test_a_projection_is_frozen() -> None:
    result = project_onto_polygons(np.zeros((1, 2)), np.zeros((1, 0, 2)), np.zeros((1, 0)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.feasible = result.feasible  # type: ignore[misc]


def test_padding_rows_are_ignored() -> None:
    A = np.array([[[1.0, 0.0], [5.0, 5.0]], [[0.0, 1.0], [5.0, 5.0]]])
    b = np.array([[0.5, -100.0], [-2.0, -100.0]])
    used = np.array([[True, False], [True, False]])
    result = project_onto_polygons(np.array([[2.0, 1.0], [0.0, 0.0]]), A, b, used)
    np.testing.assert_allclose(result.solution, [[0.5, 1.0], [0.0, -2.0]])
    np.testing.assert_array_equal(result.active, [[True, False], [True, False]])


def test_parallel_and_duplicate_rows() -> None:
    A = np.array([[[1.0, 0.0], [2.0, 0.0], [-1.0, 0.0]]])
    b = np.array([[1.0, 2.0, 1.0]])
    result = project_onto_polygons(np.array([[3.0, 0.5]]), A, b)
    np.testing.assert_allclose(result.solution, [[1.0, 0.5]])
    empty = project_onto_polygons(np.array([[0.0, 0.0]]), A, np.array([[-1.0, 2.0, -1.0]]))
    assert not empty.feasible[0]


def test_a_zero_row_is_never_active_and_never_a_line() -> None:
    """0ᵀu <= 0 (two robots at one point) holds everywhere: it bounds nothing."""
    A = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    result = project_onto_polygons(np.array([[2.0, 1.0]]), A, np.array([[0.0, 0.5]]))
    np.testing.assert_allclose(result.solution, [[0.5, 1.0]])
    np.testing.assert_array_equal(result.active, [[False, True]])


def test_vertex_optimum() -> None:
    # x <= 0 and y <= 0; the target (1, 1) projects to the corner.
    A = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    result = project_onto_polygons(np.array([[1.0, 1.0]]), A, np.zeros((1, 2)))
    np.testing.assert_allclose(result.solution, [[0.0, 0.0]], atol=1e-15)
    np.testing.assert_array_equal(result.active, [[True, True]])


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(0, 12), batch=st.integers(1, 8))
def test_an_agents_executed_qp_is_the_exact_projection(seed: int, rows: int, batch: int) -> None:
    """The projection an agent's adaptive filter executes (the desired velocity onto the
    rows it takes alone and its box), against quadprog: solution, feasibility, and which
    rows hold or are violated by the desired velocity (the deadlock rule's input)."""
    rng = np.random.default_rng(seed)
    alpha = float(rng.choice([0.5, 3.0]))
    agent = AgentShares(
        "r0", FilterParams(0.17, 1.0, alpha), ShareConfig("zero", execute="desired"), 0.033
    )
    for k in range(batch):
        scale = float(rng.choice([1e-3, 1.0, 1e3]))  # the same polygon, rows scaled
        A = scale * rng.normal(size=(rows, 2))
        b = scale * (rng.normal(size=rows) + 0.5)
        if rows and rng.uniform() < 0.2:  # a row twice, or reversed: parallel lines
            A[-1], b[-1] = -A[0] if rng.uniform() < 0.5 else 2.0 * A[0], b[0]
        if rows > 1 and rng.uniform() < 0.2:  # a zero row (two robots at one point)
            A[-2], b[-2] = 0.0, 0.0
        target = rng.normal(scale=2.0, size=2)
        step = agent.step(
            k,
            np.zeros(2),
            target,
            {},
            {},
            alone=RobotRows.of_pairs(A, b, agent.params.limit(), 0.17),
        )
        real = np.linalg.norm(A, axis=1) > 0.0
        expected = quadprog_projection(target, A[real], b[real], box=alpha)
        assert step.rows.count == rows
        if expected is None:
            assert step.status is FilterStatus.INFEASIBLE
            np.testing.assert_array_equal(step.velocity, [0.0, 0.0])
            continue
        assert step.status is FilterStatus.OPTIMAL
        np.testing.assert_allclose(step.velocity, expected, atol=QUADPROG_AGREEMENT_MPS)
        residual = A @ step.velocity - b
        assert np.all(residual <= 1e-9)
        tolerance = FEASIBILITY_TOLERANCE * (
            1.0 + np.abs(b) + np.linalg.norm(A, axis=1) * np.linalg.norm(target)
        )
        holds = real & (np.abs(residual) <= tolerance)  # a zero row never holds as active
        assert step.blocked == int(np.sum(holds | (A @ target > b)))


@settings(max_examples=120, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    rows=st.integers(2, 8),
    scale=st.sampled_from([0.05, 0.2, 0.5, 1.0]),
)
def test_the_kernels_projection_matches_quadprog_at_every_scale(
    seed: int, rows: int, scale: float
) -> None:
    """The kernels' single projection (``project_rows``: the agent's local filter) on its
    own, with row normals as small as a pair row's near Ds (|n| ~ 2 Ds): the one-vertex
    shortcut's sign test ``det > 0`` once survived as ``det > -1`` (wrong, suboptimal
    vertices for 9 % of such polygons), because only the unit-scale batch was compared."""
    rng = np.random.default_rng(seed)
    for _ in range(20):
        A = scale * rng.normal(size=(rows, 2))
        b = scale * (rng.normal(size=rows) + 0.3)
        target = rng.normal(scale=2.0, size=2)
        ux, uy, feasible, _ = _kernels.project_rows(float(target[0]), float(target[1]), A, b)
        expected = quadprog_projection(target, A, b, box=1e6)
        assert feasible == (expected is not None)
        if expected is not None:
            np.testing.assert_allclose([ux, uy], expected, atol=QUADPROG_AGREEMENT_MPS)


def test_the_default_path_follows_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """Under CBFSWARM_KERNELS=numpy the default (compiled=None) never reaches the
    compiled kernels; told compiled=True it does."""
    calls: list[str] = []

    def compiled(*args: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        calls.append("compiled")
        return np.zeros((1, 2)), np.ones(1, dtype=bool), np.zeros((1, 1), dtype=bool)

    monkeypatch.setattr(_kernels, "project_batch", compiled)
    monkeypatch.setenv(_kernels.ENV_VAR, "numpy")
    A, b = np.array([[[1.0, 0.0]]]), np.array([[0.5]])
    result = project_onto_polygons(np.array([[2.0, 1.0]]), A, b)
    np.testing.assert_allclose(result.solution, [[0.5, 1.0]])
    assert calls == []
    project_onto_polygons(np.array([[2.0, 1.0]]), A, b, compiled=True)
    assert calls == ["compiled"]


# Seeds of badly scaled polygons (rows 1e-6..1e6 with bounds 1e-6..1e6 around a target
# near 0) on which the kernels' one-vertex shortcut finds no vertex that passes (rounding
# at the tolerance) and the full search over every pair of rows runs: 7 in 90,000.
FULL_SEARCH_SEEDS = (2842, 11342, 21051, 54375, 61980, 80749, 84922)


@pytest.mark.parametrize("seed", FULL_SEARCH_SEEDS)
def test_badly_scaled_polygons_are_projected_as_the_numpy_solver_does(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows = int(rng.integers(1, 14))
    A = rng.normal(size=(rows, 2)) * 10.0 ** rng.integers(-6, 7)
    b = (rng.normal(size=rows) + 0.5) * 10.0 ** rng.integers(-6, 7)
    target = rng.normal(scale=0.1, size=2)
    params = FilterParams(0.17, 1.0, 0.2)
    agent = AgentShares("r0", params, ShareConfig("zero", execute="desired"), 0.033)
    step = agent.step(
        0, np.zeros(2), target, {}, {}, alone=RobotRows.of_pairs(A, b, agent.params.limit(), 0.17)
    )
    normals, bounds = params.limit().rows()
    reference = project_onto_polygons(
        target[None],
        np.concatenate([A, normals])[None],
        np.concatenate([b, bounds])[None],
        compiled=False,
    )
    assert step.status is FilterStatus.OPTIMAL and reference.feasible[0]
    np.testing.assert_allclose(step.velocity, reference.solution[0], rtol=0, atol=1e-12)
