"""End-to-end in-process runs: safety invariants, the seed's experiments, the symmetry trap."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm import InvalidParameterError
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap, head_on, random_swaps
from cbfswarm.sim.trajectory import Trajectory

DS = 0.17
DT = 0.033


@settings(max_examples=12, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 10_000),
    count=st.integers(2, 10),
    gamma_dt=st.sampled_from([0.015, 0.1, 0.5, 1.0]),
    filter_name=st.sampled_from(["local", "central"]),
)
def test_barrier_never_drops_below_zero_with_single_integrators(
    seed: int, count: int, gamma_dt: float, filter_name: str
) -> None:
    # Discrete time: h_{k+1} = h_k + dt*hdot + dt^2 ||u_i - u_j||^2 >= (1 - gamma dt) h_k,
    # so h >= 0 holds exactly whenever gamma * dt <= 1.
    scenario = random_swaps(count, arena_m=1.2, min_spacing_m=0.2, seed=seed)
    config = SimConfig(filter=filter_name, gamma_per_s=gamma_dt / DT, dt_s=DT, max_steps=400)  # type: ignore[arg-type]
    result = simulate(scenario, config, lone_baseline=False)
    distances = result.trajectory.min_pair_distance_per_step()
    assert distances.min() >= DS - 1e-9
    assert result.metrics.collision_steps == 0
    assert result.metrics.infeasible_count == 0


@pytest.mark.parametrize("filter_name", ["local", "central"])
@pytest.mark.parametrize("count", [4, 32])
def test_circle_swap_is_safe_and_reaches_every_goal(count: int, filter_name: str) -> None:
    config = SimConfig(filter=filter_name, gamma_per_s=0.45, max_steps=8000)  # type: ignore[arg-type]
    result = simulate(circle_swap(count, radius_m=1.0, noise_m=0.001, seed=0), config)
    metrics = result.metrics
    assert metrics.min_pair_distance_m >= DS - 1e-9
    final_gap = np.linalg.norm(result.trajectory.positions[-1] - result.trajectory.goals, axis=1)
    assert np.all(final_gap <= 0.05)
    assert metrics.reached_all and metrics.agents_at_goal == count
    assert metrics.reach_time_ratio is not None and metrics.reach_time_ratio >= 1.0


@settings(max_examples=12, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 10_000),
    count=st.integers(2, 10),
    gamma=st.sampled_from([0.5, 1.0, 3.0]),
    dt=st.sampled_from([0.01, 0.033, 0.05]),
    filter_name=st.sampled_from(["local", "central"]),
    mapper=st.sampled_from(["algorithm1", "near_identity"]),
)
def test_certified_unicycles_never_come_closer_than_ds(
    seed: int, count: int, gamma: float, dt: float, filter_name: str, mapper: str
) -> None:
    """Whole runs (random swaps: crowded, every pair's rows binding at some point)."""
    scenario = random_swaps(count, arena_m=1.2, min_spacing_m=0.2, seed=seed)
    config = SimConfig(
        filter=filter_name,  # type: ignore[arg-type]
        dynamics="unicycle",
        mapper=mapper,  # type: ignore[arg-type]
        gamma_per_s=gamma,
        dt_s=dt,
        max_steps=400,
    )
    result = simulate(scenario, config, lone_baseline=False)
    assert result.trajectory.min_pair_distance_per_step().min() >= DS - 1e-9
    assert result.metrics.collision_steps == 0


@pytest.mark.parametrize(("responsibility", "below_m"), [("half", 1e-3), ("adaptive", 1e-4)])
def test_uncertified_unicycles_do_breach(responsibility: str, below_m: float) -> None:
    """Why the certificate exists (and a guard that the run above can fail): the same
    kind of run without it comes closer than Ds, with half rows on the look-ahead points
    (by 30 mm) and with adaptive shares on the centres (issue 24; by 0.8 mm)."""
    config = SimConfig(
        dynamics="unicycle",
        mapper="near_identity",
        certificate="none",
        responsibility=responsibility,  # type: ignore[arg-type]
    )
    result = simulate(circle_swap(16, radius_m=1.0), config, lone_baseline=False)
    assert result.metrics.collision_steps > 0
    assert result.metrics.min_pair_distance_m < DS - below_m


@pytest.mark.parametrize("filter_name", ["local", "central"])
def test_seed_symmetry_trap_head_on(filter_name: str) -> None:
    # Exactly symmetric head-on pair, plain formulation: every velocity with a component
    # toward the goal violates the row, so both stop about Ds apart forever (seed, 5.1).
    config = SimConfig(filter=filter_name, gamma_per_s=1.0, max_steps=1500, deadlock="none")  # type: ignore[arg-type]
    result = simulate(head_on(distance_m=2.0, offset_m=0.0), config, lone_baseline=False)
    final = result.trajectory.positions[-1]
    assert not result.metrics.reached_all and result.metrics.agents_at_goal == 0
    assert DS - 1e-9 <= np.linalg.norm(final[0] - final[1]) <= DS + 0.005
    np.testing.assert_allclose(final[:, 1], 0.0, atol=1e-12)  # never left the line
    np.testing.assert_allclose(result.trajectory.safe[-1], 0.0, atol=1e-3)


def test_head_on_finishes_with_the_right_hand_rule() -> None:
    result = simulate(head_on(distance_m=2.0, offset_m=0.0), SimConfig(max_steps=1500))
    assert result.metrics.reached_all
    assert result.metrics.deadlock_events >= 2
    assert result.metrics.min_pair_distance_m >= DS - 1e-9


@pytest.mark.parametrize(
    ("filter_name", "responsibility", "escapes"),
    [("local", "half", False), ("local", "adaptive", True), ("central", "adaptive", True)],
)
def test_circle_swap_without_noise_is_recorded(
    filter_name: str, responsibility: str, escapes: bool
) -> None:
    # With --noise 0 the circle is symmetric to the last bit, plain formulation. What
    # happens, pinned down here: the central QP's rounding breaks the symmetry and all
    # robots arrive (after ~54 s, 3x slower than with noise); so does adaptive
    # responsibility's ADMM (canonical pair order is id order, not symmetric); the
    # half-shared local filter keeps the symmetry exactly, and the ring jams for good.
    config = SimConfig(
        filter=filter_name,  # type: ignore[arg-type]
        max_steps=2000,
        deadlock="none",
        responsibility=responsibility,  # type: ignore[arg-type]
    )
    result = simulate(circle_swap(8, noise_m=0.0), config, lone_baseline=False)
    assert result.metrics.min_pair_distance_m >= DS - 1e-9
    assert result.metrics.reached_all is escapes


def test_unicycle_run_uses_the_mapper_and_stays_close_to_safe() -> None:
    result = simulate(
        circle_swap(8, noise_m=0.01),
        SimConfig(dynamics="unicycle", gamma_per_s=1.0, max_steps=3000),
    )
    assert result.metrics.reached_all
    headings = result.trajectory.headings_rad
    assert not np.allclose(headings[0], headings[-1])
    # Algorithm 1 drives along the heading, not the safe planar velocity; the executed
    # arcs are certified, so Ds holds anyway (without the certificate: 12 mm below).
    assert result.metrics.min_pair_distance_m >= DS - 1e-9
    assert result.metrics.collision_steps == 0


def test_metrics_and_trajectory_round_trip(tmp_path) -> None:
    result = simulate(circle_swap(4), SimConfig(max_steps=50, stop_when_reached=False))
    path = tmp_path / "run.npz"
    result.trajectory.save(path)
    loaded = Trajectory.load(path)
    np.testing.assert_array_equal(loaded.positions, result.trajectory.positions)
    assert loaded.robot_ids == result.trajectory.robot_ids
    assert loaded.config["filter"] == "local"
    data = json.loads(json.dumps(result.metrics.to_dict()))
    for key in (
        "min_pair_distance_m",
        "collision_steps",
        "reach_time_s",
        "lone_reach_time_s",
        "mean_deviation_mps",
        "max_deviation_mps",
        "intervention_fraction",
        "solve_time_median_s",
        "solve_time_p99_s",
        "infeasible_count",
    ):
        assert key in data
    assert result.trajectory.steps == 50


@pytest.mark.parametrize(
    "kwargs",
    [
        {"filter": "magic"},
        {"dt_s": 0.0},
        {"max_steps": 0},
        {"safety_distance_m": -1.0},
        {"gamma_per_s": float("nan")},
        {"dynamics": "boat"},
        {"sensing_radius_m": -2.0},
    ],
)
def test_bad_config_is_rejected(kwargs: dict) -> None:
    with pytest.raises(InvalidParameterError):
        SimConfig(**kwargs)
