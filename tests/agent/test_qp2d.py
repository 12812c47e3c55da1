"""The exact 2-D projection solver agrees with quadprog on random problems.

The path is the default one: compiled when numba is installed, numpy under
``CBFSWARM_KERNELS=numpy`` (scripts/test runs this module both ways).
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent.qp2d import FEASIBILITY_TOLERANCE, project_onto_polygons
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


def test_padding_rows_are_ignored() -> None:
    A = np.array([[[1.0, 0.0], [5.0, 5.0]]])
    b = np.array([[0.5, -100.0]])
    used = np.array([[True, False]])
    result = project_onto_polygons(np.array([[2.0, 1.0]]), A, b, used)
    np.testing.assert_allclose(result.solution, [[0.5, 1.0]])
    np.testing.assert_array_equal(result.active, [[True, False]])


def test_parallel_and_duplicate_rows() -> None:
    A = np.array([[[1.0, 0.0], [2.0, 0.0], [-1.0, 0.0]]])
    b = np.array([[1.0, 2.0, 1.0]])
    result = project_onto_polygons(np.array([[3.0, 0.5]]), A, b)
    np.testing.assert_allclose(result.solution, [[1.0, 0.5]])
    empty = project_onto_polygons(np.array([[0.0, 0.0]]), A, np.array([[-1.0, 2.0, -1.0]]))
    assert not empty.feasible[0]


def test_vertex_optimum() -> None:
    # x <= 0 and y <= 0; the target (1, 1) projects to the corner.
    A = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    result = project_onto_polygons(np.array([[1.0, 1.0]]), A, np.zeros((1, 2)))
    np.testing.assert_allclose(result.solution, [[0.0, 0.0]], atol=1e-15)
    np.testing.assert_array_equal(result.active, [[True, True]])
