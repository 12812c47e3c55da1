"""The stale-data rule: inflated distances, full responsibility, and safety under delay."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.agent.rows import RowTerms
from cbfswarm.agent.staleness import StalenessPolicy
from cbfswarm.cbf import FilterParams
from cbfswarm.errors import InvalidParameterError
from cbfswarm.sim.scenarios import circle_swap

DS = 0.17
ALPHA = 0.2
DT = 0.033
POLICY = StalenessPolicy(DS, ALPHA, stale_after_s=0.1, static_after_s=1.0, motion_horizon_s=1.0)


def test_fresh_neighbours_keep_the_half_row_and_the_distance_grows_with_age() -> None:
    trust = POLICY.assess([0.0, 0.05], own_age_s=0.04)
    v_max = math.sqrt(2) * ALPHA
    np.testing.assert_allclose(trust.safety_distance_m, [DS + v_max * 0.04, DS + v_max * 0.09])
    np.testing.assert_array_equal(trust.responsibility, [0.5, 0.5])
    np.testing.assert_array_equal(trust.neighbor_speed_mps, [0.0, 0.0])
    assert not trust.stale.any() and not trust.uncooperative.any()
    # Lockstep: everything of the same tick, age 0: exactly the plain formulation.
    assert POLICY.assess([0.0]).safety_distance_m[0] == DS


def test_stale_neighbours_inflate_by_the_distance_both_robots_may_have_moved() -> None:
    trust = POLICY.assess([0.3], own_age_s=0.1)
    assert trust.stale[0] and not trust.uncooperative[0]
    assert trust.safety_distance_m[0] == pytest.approx(DS + math.sqrt(2) * ALPHA * 0.4)
    assert trust.responsibility[0] == 0.5 and trust.neighbor_speed_mps[0] == 0.0


def test_lost_or_unheard_neighbours_are_taken_alone_moving_until_they_must_have_stopped() -> None:
    v_max = math.sqrt(2) * ALPHA
    trust = POLICY.assess(
        [5.0, 0.0, 0.0, 3.0, 0.0],
        cooperative=[True, False, False, False, False],
        lost_for_s=[np.nan, 0.5, 3.0, 3.0, np.nan],
    )
    np.testing.assert_array_equal(trust.uncooperative, [True] * 5)
    np.testing.assert_array_equal(trust.responsibility, [1.0] * 5)
    # Alive but unheard for 5 s: its disc keeps growing, never forgotten.
    assert trust.safety_distance_m[0] == pytest.approx(DS + v_max * 5.0)
    # Lost 0.5 s ago, pose fresh: may still coast on its last command.
    assert trust.neighbor_speed_mps[1] == pytest.approx(v_max)
    # Lost 3 s ago (> the 1 s motion horizon), pose fresh: stopped, a static obstacle.
    assert trust.neighbor_speed_mps[2] == 0.0 and trust.safety_distance_m[2] == DS
    # Lost 3 s ago with a 3 s old pose: it moved for at most 1 s after that pose.
    assert trust.safety_distance_m[3] == pytest.approx(DS + v_max * 1.0)
    # Never announced an agent: may move any time.
    assert trust.neighbor_speed_mps[4] == pytest.approx(v_max)


def test_the_default_thresholds_are_the_documented_ones() -> None:
    """0.1 s to stale, 1 s to take the whole row, 1 s of coasting (docs/faults.md)."""
    assert StalenessPolicy(DS, ALPHA) == POLICY


def test_a_predicted_own_pose_counts_as_new_up_to_its_error() -> None:
    trust = POLICY.assess([0.05, 0.95], own_age_s=0.5, own_error_m=0.01)
    np.testing.assert_allclose(
        trust.safety_distance_m, DS + 0.01 + math.sqrt(2) * ALPHA * np.array([0.05, 0.95])
    )
    # Only the neighbours' ages count toward stale and static (the own pose is new).
    np.testing.assert_array_equal(trust.stale, [False, True])
    np.testing.assert_array_equal(trust.uncooperative, [False, False])
    assert POLICY.assess([0.05], own_age_s=0.06).stale[0]  # without a prediction it does


def test_a_lost_neighbour_within_its_horizon_moves_for_its_poses_age_only() -> None:
    v_max = math.sqrt(2) * ALPHA
    trust = POLICY.assess([0.2, 0.0], cooperative=[False, False], lost_for_s=[0.5, 0.5])
    np.testing.assert_allclose(trust.safety_distance_m, [DS + v_max * 0.2, DS])
    np.testing.assert_allclose(trust.neighbor_speed_mps, [v_max, v_max])


def test_the_thresholds_are_strict_and_the_policy_is_frozen() -> None:
    """Exactly stale_after_s old is not stale yet; lost exactly motion_horizon_s ago is
    stopped; equal stale and static thresholds are allowed."""
    assert not POLICY.assess([0.1]).stale[0] and POLICY.assess([0.1001]).stale[0]
    assert not POLICY.assess([1.0]).uncooperative[0] and POLICY.assess([1.001]).uncooperative[0]
    lost = POLICY.assess([0.0, 0.0], cooperative=[False, False], lost_for_s=[1.0, 0.999])
    np.testing.assert_allclose(lost.neighbor_speed_mps, [0.0, math.sqrt(2) * ALPHA])
    StalenessPolicy(DS, ALPHA, stale_after_s=0.5, static_after_s=0.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        POLICY.stale_after_s = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        lost.stale = lost.stale  # type: ignore[misc]


def test_a_negative_age_counts_as_zero_and_an_alive_agent_is_never_lost() -> None:
    """Clock skew can make a pose look newer than now: age 0. A lost_for given for an
    agent whose token is declared again does not make it stopped."""
    v_max = math.sqrt(2) * ALPHA
    assert POLICY.assess([-0.5]).safety_distance_m[0] == DS
    assert POLICY.assess([-0.5], own_age_s=0.15).stale[0]  # 0 + 0.15, not -0.35
    trust = POLICY.assess([2.0], cooperative=[True], lost_for_s=[3.0])
    assert trust.safety_distance_m[0] == pytest.approx(DS + v_max * 2.0)
    assert trust.uncooperative[0] and trust.neighbor_speed_mps[0] == pytest.approx(v_max)


def test_bad_thresholds_are_rejected() -> None:
    with pytest.raises(InvalidParameterError):
        StalenessPolicy(DS, ALPHA, stale_after_s=1.0, static_after_s=0.5)
    with pytest.raises(InvalidParameterError):
        StalenessPolicy(DS, ALPHA, stale_after_s=-1.0)


@settings(max_examples=200, deadline=None)
@given(
    gap=st.floats(0.0, 2.0),
    angle=st.floats(0.0, 2 * math.pi),
    age_i=st.floats(0.0, 1.5),
    age_j=st.floats(0.0, 1.5),
    move_i=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    move_j=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
)
# Both poses as old as the test allows, robots driving straight at each other.
@example(gap=0.0, angle=0.0, age_i=1.5, age_j=1.5, move_i=(1.0, 0.0), move_j=(-1.0, 0.0))
def test_keeping_the_inflated_distance_keeps_the_true_robots_ds_apart(
    gap: float,
    angle: float,
    age_i: float,
    age_j: float,
    move_i: tuple[float, float],
    move_j: tuple[float, float],
) -> None:
    """Whatever each robot did since its pose was taken (at most top speed x age), the
    measured poses being D_ij apart puts the true ones at least Ds apart."""
    trust = POLICY.assess([age_j], own_age_s=age_i)
    measured = trust.safety_distance_m[0] + gap
    seen_i = np.zeros(2)
    seen_j = measured * np.array([math.cos(angle), math.sin(angle)])

    def displaced(seen: np.ndarray, move: tuple[float, float], age: float) -> np.ndarray:
        step = np.array(move)
        norm = float(np.linalg.norm(step))
        if norm > 1.0:
            step = step / norm
        return seen + POLICY.top_speed_mps * age * step

    true_gap = np.linalg.norm(displaced(seen_i, move_i, age_i) - displaced(seen_j, move_j, age_j))
    assert true_gap >= DS - 1e-12


def run_with_delayed_poses(
    count: int, gamma: float, max_delay_steps: int, policy: StalenessPolicy | None, seed: int
) -> float:
    """Circle swap where every robot, every step, sees a snapshot of the world taken a
    random 0..max_delay_steps steps ago (its own pose included); returns the smallest
    true pair distance (m)."""
    scenario = circle_swap(count, 0.5)
    positions = scenario.start_positions.astype(np.float64).copy()
    goals = scenario.goals.astype(np.float64)
    local = LocalFilter(FilterParams(DS, gamma, ALPHA))
    rng = np.random.default_rng(seed)
    history = [positions.copy()]
    smallest = math.inf
    first, second = np.triu_indices(count, 1)
    for _ in range(250):
        moved = positions.copy()
        for i in range(count):
            delay = int(rng.integers(0, max_delay_steps + 1))
            snapshot = history[max(0, len(history) - 1 - delay)]
            own = snapshot[i]
            others = np.delete(snapshot, i, axis=0)
            desired = np.clip(goals[i] - own, -ALPHA, ALPHA)
            if policy is None:
                result = local.filter(own, desired, others)
            else:
                trust = policy.assess(np.full(count - 1, delay * DT), delay * DT)
                result = local.filter(
                    own, desired, others, RowTerms(trust.responsibility, trust.safety_distance_m)
                )
            moved[i] = positions[i] + DT * result.velocity
        positions = moved
        history.append(positions.copy())
        smallest = min(
            smallest, float(np.linalg.norm(positions[first] - positions[second], axis=1).min())
        )
    return smallest


def test_delayed_poses_break_the_plain_filter() -> None:
    """The fault the rule exists for: with 0.5 s old poses and gamma 10, the plain
    half-shared filter lets pairs come well inside Ds."""
    assert run_with_delayed_poses(6, 10.0, 15, None, seed=0) < DS - 0.02


@settings(max_examples=12, deadline=None)
@given(
    count=st.integers(2, 6),
    gamma=st.floats(1.0, 10.0),
    max_delay_steps=st.integers(1, 15),
    seed=st.integers(0, 2**16),
)
def test_the_rule_keeps_robots_apart_under_random_delays(
    count: int, gamma: float, max_delay_steps: int, seed: int
) -> None:
    assert run_with_delayed_poses(count, gamma, max_delay_steps, POLICY, seed) >= DS - 1e-9
