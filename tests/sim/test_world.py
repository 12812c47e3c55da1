"""Exact integration of the robot models."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.sim.world import integrate_single_integrator, integrate_unicycle, pair_distances
from tests.support.arcs import exact_arc


@settings(max_examples=100, deadline=None, derandomize=True)
@given(
    v=st.floats(-1.0, 1.0),
    omega=st.floats(-8.0, 8.0),
    heading=st.floats(-math.pi, math.pi),
    steps=st.integers(1, 50),
)
def test_unicycle_follows_the_exact_arc(v: float, omega: float, heading: float, steps: int) -> None:
    dt = 0.033
    position, theta = np.zeros((1, 2)), np.array([heading])
    for _ in range(steps):
        position, theta = integrate_unicycle(position, theta, np.array([v]), np.array([omega]), dt)
    t = steps * dt
    expected, _ = exact_arc(np.zeros((1, 2)), [heading], [v], [omega], t)
    np.testing.assert_allclose(position[0], expected[0], rtol=0, atol=1e-12)
    wrapped = (heading + omega * t + math.pi) % (2 * math.pi) - math.pi
    assert math.isclose(math.cos(theta[0]), math.cos(wrapped), abs_tol=1e-9)
    assert -math.pi <= theta[0] < math.pi


def test_single_integrator_and_pair_distances() -> None:
    positions = integrate_single_integrator(
        np.zeros((3, 2)), np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]]), 0.5
    )
    np.testing.assert_allclose(positions, [[0.5, 0.0], [0.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(pair_distances(positions), [math.hypot(0.5, 1.0), 0.5, 1.0])
