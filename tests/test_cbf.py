"""Radii and class-K functions of cbfswarm.cbf."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm import InvalidParameterError
from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.cbf import (
    ClassK,
    FilterParams,
    class_k_value,
    no_bind_radius_m,
    safe_sensing_radius_m,
)


def test_class_k_values() -> None:
    h = np.array([-0.5, 0.0, 2.0])
    np.testing.assert_array_equal(class_k_value(h, ClassK.LINEAR), h)
    np.testing.assert_array_equal(class_k_value(h, ClassK.CUBIC), h**3)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    gamma=st.floats(0.1, 50.0),
    speed=st.floats(0.05, 1.0),
    ds=st.floats(0.05, 0.5),
    class_k=st.sampled_from(["linear", "cubic"]),
    angle=st.floats(0.0, 2 * math.pi),
)
def test_rows_beyond_the_no_bind_radius_are_pruned(gamma, speed, ds, class_k, angle) -> None:
    params = FilterParams(ds, gamma, speed, ClassK(class_k))
    radius = no_bind_radius_m(params)
    local = LocalFilter(FilterParams(ds, gamma, speed, class_k=class_k))
    direction = np.array([math.cos(angle), math.sin(angle)])
    beyond = local.build(np.zeros(2), (radius * 1.0001 + 1e-9) * direction[None, :])
    assert beyond.count == 0
    if class_k == "linear":
        # Along a diagonal the bound is tight: just inside the radius the row can bind.
        diagonal = np.array([[1.0, 1.0]]) / math.sqrt(2) * radius * 0.999
        assert local.build(np.zeros(2), diagonal).count == 1


def test_safe_sensing_radius() -> None:
    params = FilterParams(0.17, 1.0, 0.2)
    assert safe_sensing_radius_m(params, 0.033) == pytest.approx(
        0.17 + 2 * math.sqrt(2) * 0.2 * 0.033
    )
    assert safe_sensing_radius_m(params, 0.033, latency_s=0.1) > safe_sensing_radius_m(
        params, 0.033
    )
    with pytest.raises(InvalidParameterError):
        safe_sensing_radius_m(params, -1.0)


def test_rounding_level_overlap_reads_as_contact() -> None:
    params = FilterParams(0.17, 1.0, 0.2)
    _, rhs = params.pair_terms(np.array([0.17 - 1e-12, 0.0]))
    assert rhs == 0.0
    _, rhs = params.pair_terms(np.array([0.16, 0.0]))
    assert rhs < 0.0


@pytest.mark.parametrize("kind", ["box", "disc"])
def test_speed_limit_polygon_rows_vertices_and_reach_agree(kind: str) -> None:
    from cbfswarm.cbf import SpeedLimit

    limit = SpeedLimit(kind, 0.2)  # type: ignore[arg-type]
    normals, bounds = limit.rows()
    vertices = limit.vertices()
    # Every vertex meets every row, and lies on two of them.
    slack = bounds[None, :] - vertices @ normals.T
    assert slack.min() >= -1e-15
    assert np.all(np.sum(np.abs(slack) <= 1e-15, axis=1) == 2)
    # Counter-clockwise: each vertex turns left around the origin.
    following = np.roll(vertices, -1, axis=0)
    assert np.all(vertices[:, 0] * following[:, 1] - vertices[:, 1] * following[:, 0] > 0)
    speeds = np.linalg.norm(vertices, axis=1)
    if kind == "disc":
        np.testing.assert_allclose(speeds, 0.2)  # inscribed: never faster than alpha
        assert limit.corner_factor() == 1.0
        np.testing.assert_allclose(bounds, 0.2 * np.cos(np.pi / 32))
    else:
        np.testing.assert_allclose(speeds, 0.2 * np.sqrt(2))
    # reach bounds n.u over the polygon (exact for the box).
    rng = np.random.default_rng(0)
    n = rng.normal(size=(200, 2))
    best = (n @ vertices.T).max(axis=1)
    assert np.all(limit.reach(n) >= best - 1e-15)
    if kind == "box":
        np.testing.assert_allclose(limit.reach(n), best)


def test_disc_limit_shrinks_the_radii() -> None:
    box = FilterParams(0.17, 1.0, 0.2)
    disc = FilterParams(0.17, 1.0, 0.2, speed_limit="disc")
    assert no_bind_radius_m(disc) < no_bind_radius_m(box)
    assert safe_sensing_radius_m(disc, 0.033) < safe_sensing_radius_m(box, 0.033)
    with pytest.raises(InvalidParameterError):
        FilterParams(0.17, 1.0, 0.2, speed_limit="square")  # type: ignore[arg-type]
