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
    local = LocalFilter(ds, gamma, speed, class_k=class_k)
    direction = np.array([math.cos(angle), math.sin(angle)])
    beyond = local.rows(np.zeros(2), (radius * 1.0001 + 1e-9) * direction[None, :], np.array([0.5]))
    assert len(beyond[1]) == 0
    if class_k == "linear":
        # Along a diagonal the bound is tight: just inside the radius the row can bind.
        diagonal = np.array([[1.0, 1.0]]) / math.sqrt(2) * radius * 0.999
        assert len(local.rows(np.zeros(2), diagonal, np.array([0.5]))[1]) == 1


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
