"""The deadlock rule: detection, the right-hand rotation, wedged vs moving robots,
episodes and resolutions, batched vs per-robot, and the symmetric traps it undoes."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent.deadlock import (
    TURNING_RAD,
    DeadlockConfig,
    DeadlockResolver,
    turning_toward,
)
from cbfswarm.errors import InvalidParameterError
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import Scenario, circle_swap, head_on

DS = 0.17
DT = 0.033
ANGLE = math.radians(45.0)


def _rotated(vector: np.ndarray, clockwise_rad: float) -> np.ndarray:
    cos, sin = math.cos(clockwise_rad), math.sin(clockwise_rad)
    return np.array([cos * vector[0] + sin * vector[1], -sin * vector[0] + cos * vector[1]])


def _stand_still(
    resolver: DeadlockResolver,
    position: np.ndarray,
    goal: np.ndarray,
    steps: int,
    rows: int = 1,
) -> list[tuple[np.ndarray, bool]]:
    """A robot that never moves, with ``rows`` binding rows: what the rule tells it."""
    out = []
    desired = np.array([[0.2, 0.0]])
    for _ in range(steps):
        adjusted, perturbed = resolver.adjust(position[None], goal[None], desired)
        resolver.observe(np.array([rows]))
        out.append((adjusted[0].copy(), bool(perturbed[0])))
    return out


def test_a_stalled_robot_with_binding_rows_keeps_right() -> None:
    resolver = DeadlockResolver(1, DT)
    trace = _stand_still(resolver, np.zeros(2), np.array([1.0, 0.0]), 12)
    window_steps = math.ceil(0.2 / DT)
    # Not blocked before the window has passed; then rotated 45 degrees clockwise.
    assert not any(p for _, p in trace[: window_steps - 1])
    first = next(i for i, (_, p) in enumerate(trace) if p)
    assert window_steps - 1 <= first <= window_steps + 1
    np.testing.assert_allclose(trace[first][0], _rotated(np.array([0.2, 0.0]), ANGLE), atol=1e-12)
    assert trace[first][0][1] < 0.0  # clockwise: toward -y when heading +x
    assert resolver.events[0] == 1 and resolver.episodes[0] == 1


@pytest.mark.parametrize(
    ("rows", "goal"),
    [(0, np.array([1.0, 0.0])), (1, np.array([0.05, 0.0]))],
    ids=["no-binding-rows", "near-the-goal"],
)
def test_no_detection_without_binding_rows_or_near_the_goal(rows: int, goal: np.ndarray) -> None:
    resolver = DeadlockResolver(1, DT)
    trace = _stand_still(resolver, np.zeros(2), goal, 100, rows=rows)
    assert not any(p for _, p in trace)
    assert resolver.events[0] == 0 and resolver.episodes[0] == 0


def test_a_wedged_robot_switches_sides_and_then_widens() -> None:
    config = DeadlockConfig(hold_s=0.1, hold_spread=0.0, widen_after=3)
    resolver = DeadlockResolver(1, DT, config)
    trace = _stand_still(resolver, np.zeros(2), np.array([1.0, 0.0]), 200)
    turns = []
    for (velocity, perturbed), (_, before) in zip(trace[1:], trace[:-1], strict=True):
        if perturbed and not before:  # a new rotation started
            turns.append(-math.atan2(velocity[1], velocity[0]))
    assert len(turns) >= 6
    # Sides alternate while wedged: right, left, right, ...
    assert np.sign(turns[0]) > 0 and all(
        np.sign(a) == -np.sign(b) for a, b in itertools.pairwise(turns)
    )
    magnitudes = np.abs(turns)
    np.testing.assert_allclose(magnitudes[:2], ANGLE)
    assert magnitudes.max() == pytest.approx(3 * ANGLE)  # widened up to max_widening
    assert resolver.episodes[0] == 1  # one standoff, many attempts
    assert resolver.events[0] == len(turns)


def test_a_robot_that_moves_without_progress_keeps_its_side() -> None:
    # Going round a wall of parked robots: it moves, but no closer to the goal (it
    # circles it). It must keep turning the same way, not oscillate.
    config = DeadlockConfig(hold_s=0.2, hold_spread=0.0)
    resolver = DeadlockResolver(1, DT, config)
    goal = np.zeros(2)
    radius = 2.0
    angle = 0.0
    sides = []
    for _ in range(400):
        position = radius * np.array([math.cos(angle), math.sin(angle)])
        desired = -0.2 * position / radius
        adjusted, perturbed = resolver.adjust(position[None], goal[None], desired[None])
        resolver.observe(np.array([1]))
        if perturbed[0]:
            cross = desired[0] * adjusted[0, 1] - desired[1] * adjusted[0, 0]
            sides.append(float(np.sign(cross)))
        angle += 0.004  # 8 mm per step along the circle: same distance to the goal
    assert resolver.events[0] >= 5
    assert set(sides) == {-1.0}  # clockwise every time
    assert resolver.failures[0] == 0


def test_backing_out_does_not_run_away_from_the_goal() -> None:
    # After a widened rotation moved the robot, the next rotation is a plain one again.
    config = DeadlockConfig(hold_s=0.1, hold_spread=0.0, widen_after=2)
    resolver = DeadlockResolver(1, DT, config)
    goal = np.array([[1.0, 0.0]])
    _stand_still(resolver, np.zeros(2), goal[0], 60)
    assert resolver.failures[0] >= 2  # wedged long enough to widen
    position = np.array([[-0.3, 0.0]])  # it backed out 0.3 m
    events = int(resolver.events[0])
    while resolver.events[0] == events:  # until it is found blocked again
        adjusted, perturbed = resolver.adjust(position, goal, np.array([[0.2, 0.0]]))
        resolver.observe(np.array([1]))
    assert perturbed[0] and resolver.failures[0] == 0
    assert abs(math.atan2(adjusted[0, 1], adjusted[0, 0])) == pytest.approx(ANGLE)


def test_episodes_resolve_after_progress_and_count_blocked_time() -> None:
    resolver = DeadlockResolver(2, DT, DeadlockConfig(resolved_m=0.17))
    goals = np.array([[1.0, 0.0], [-1.0, 0.0]])
    positions = np.zeros((2, 2))
    desired = np.array([[0.2, 0.0], [-0.2, 0.0]])
    for _ in range(20):
        resolver.adjust(positions, goals, desired)
        resolver.observe(np.array([1, 1]))
    assert list(resolver.episodes) == [1, 1] and list(resolver.episode_open) == [True, True]
    blocked_before = resolver.blocked_s.copy()
    assert np.all(blocked_before > 0.0)
    # Robot 0 gets 0.2 m closer (resolved); robot 1 only 0.1 m (still open).
    positions = np.array([[0.2, 0.0], [-0.1, 0.0]])
    resolver.adjust(positions, goals, desired)
    assert list(resolver.resolved) == [1, 0]
    assert list(resolver.episode_open) == [False, True]
    assert resolver.blocked_s[0] == pytest.approx(blocked_before[0])
    assert resolver.blocked_s[1] == pytest.approx(blocked_before[1] + DT)


@settings(max_examples=20, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 6))
def test_batched_and_per_robot_resolvers_decide_the_same(seed: int, count: int) -> None:
    # The in-process simulator uses one resolver for N robots, agent processes one each:
    # lockstep runs are only bit-identical if both make the same decisions.
    rng = np.random.default_rng(seed)
    ids = [f"db{i}" for i in range(count)]
    batched = DeadlockResolver(count, DT, robot_ids=ids)
    single = [DeadlockResolver(1, DT, robot_ids=[robot]) for robot in ids]
    positions = rng.uniform(-1, 1, size=(count, 2))
    goals = rng.uniform(-1, 1, size=(count, 2))
    for _ in range(150):
        desired = rng.uniform(-0.2, 0.2, size=(count, 2))
        rows = rng.integers(0, 3, size=count)
        out, perturbed = batched.adjust(positions, goals, desired)
        batched.observe(rows)
        for i, resolver in enumerate(single):
            one, rotated = resolver.adjust(
                positions[i : i + 1], goals[i : i + 1], desired[i : i + 1]
            )
            resolver.observe(rows[i : i + 1])
            assert np.array_equal(one[0], out[i]) and rotated[0] == perturbed[i]
        # Mostly stuck, sometimes a small move, like a jammed crowd.
        positions = positions + rng.choice([0.0, 0.0, 0.0, 0.02], size=(count, 1)) * desired
    for name in ("events", "episodes", "resolved", "blocked_s", "failures", "turn"):
        merged = np.concatenate([getattr(r, name) for r in single])
        assert np.array_equal(getattr(batched, name), merged), name


def test_reset_closes_the_episode_and_keeps_right_again() -> None:
    resolver = DeadlockResolver(1, DT, DeadlockConfig(hold_s=0.1, hold_spread=0.0))
    _stand_still(resolver, np.zeros(2), np.array([1.0, 0.0]), 60)
    resolver.reset()
    assert not resolver.episode_open[0] and resolver.turn[0] == 1.0 and resolver.failures[0] == 0
    assert resolver.episodes[0] == 1 and resolver.resolved[0] == 0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"window_s": 0.0},
        {"angle_rad": -1.0},
        {"max_widening": 0},
        {"widen_after": 0},
        {"wedged_m": 0.0},
        {"resolved_m": float("nan")},
        {"hold_spread": -0.1},
    ],
)
def test_bad_config_is_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(InvalidParameterError):
        DeadlockConfig(**kwargs)  # type: ignore[arg-type]


def test_bad_resolver_arguments_are_rejected() -> None:
    with pytest.raises(InvalidParameterError):
        DeadlockResolver(0, DT)
    with pytest.raises(InvalidParameterError):
        DeadlockResolver(2, DT, robot_ids=["a"])
    with pytest.raises(InvalidParameterError):
        DeadlockResolver(1, 0.0)


# --- Whole runs: the seed's symmetric traps --------------------------------------


def test_exact_head_on_is_trapped_without_the_rule_and_finishes_with_it() -> None:
    scenario = head_on(distance_m=2.0, offset_m=0.0)
    plain = simulate(scenario, SimConfig(max_steps=1500, deadlock="none"), lone_baseline=False)
    assert not plain.metrics.reached_all and plain.metrics.agents_at_goal == 0
    assert plain.metrics.deadlock_episodes == 0  # no rule, nothing counted
    ruled = simulate(scenario, SimConfig(max_steps=1500), lone_baseline=False).metrics
    assert ruled.reached_all
    assert ruled.min_pair_distance_m >= DS - 1e-9 and ruled.collision_steps == 0
    # Both robots were found blocked, and both standoffs resolved.
    assert ruled.deadlock_robots == 2
    assert ruled.deadlock_episodes >= 2
    assert ruled.deadlock_resolved == ruled.deadlock_episodes
    assert ruled.deadlock_unresolved == 0
    assert ruled.deadlock_events >= ruled.deadlock_episodes
    assert 0.0 < ruled.deadlock_blocked_s < ruled.steps * DT * 2
    assert 0.0 < ruled.perturbed_fraction < 1.0
    exported = ruled.to_dict()
    for key in ("deadlock_episodes", "deadlock_resolved", "deadlock_unresolved"):
        assert exported[key] == getattr(ruled, key)


@pytest.mark.parametrize("angle_deg", [30.0, 90.0, 225.0])
def test_exact_head_on_in_any_direction_finishes(angle_deg: float) -> None:
    angle = math.radians(angle_deg)
    half = np.array([math.cos(angle), math.sin(angle)])
    starts = np.array([-half, half])
    from cbfswarm.sim.scenarios import Scenario

    scenario = Scenario("line", starts, np.array([angle, angle + math.pi]), -starts, ("a", "b"))
    assert np.array_equal(scenario.goals[0], -scenario.goals[1])  # exactly symmetric
    metrics = simulate(scenario, SimConfig(max_steps=1500), lone_baseline=False).metrics
    assert metrics.reached_all and metrics.min_pair_distance_m >= DS - 1e-9


@pytest.mark.parametrize("count", [8, 16])
def test_circle_swap_without_noise_finishes_with_the_local_filter(count: int) -> None:
    metrics = simulate(
        circle_swap(count, noise_m=0.0),
        SimConfig(filter="local", max_steps=4000),
        lone_baseline=False,
    ).metrics
    assert metrics.reached_all
    assert metrics.min_pair_distance_m >= DS - 1e-9
    assert metrics.deadlock_resolved >= 1 and metrics.deadlock_unresolved == 0


def test_dense_circle_of_64_finishes() -> None:
    # 64 robots on a 2 m circle, neighbours 0.196 m apart: the robots parked at their
    # goals form a wall that late robots have to go round. Before wedged-vs-moving,
    # two robots oscillated about the point farthest from their goal for 6000 steps.
    scenario = circle_swap(64, radius_m=2.0, noise_m=0.001, seed=0)
    metrics = simulate(
        scenario, SimConfig(filter="local", max_steps=6000), lone_baseline=False
    ).metrics
    assert metrics.reached_all, f"{metrics.agents_at_goal}/64 at goal"
    assert metrics.min_pair_distance_m >= DS - 1e-9
    assert metrics.deadlock_unresolved == 0


# ------------------------------------------------------------- unicycles (issue 24)


def test_turning_toward_tells_a_unicycle_that_still_turns() -> None:
    headings = np.array([0.0, 0.0, 0.0, math.pi / 2, 0.0])
    velocities = np.array([[0.2, 0.0], [0.0, 0.2], [-0.1, 0.0], [0.0, 0.1], [0.0, 0.0]])
    np.testing.assert_array_equal(
        turning_toward(headings, velocities), [False, True, True, False, False]
    )
    # Just inside and just outside the threshold.
    inside = TURNING_RAD * 0.99
    outside = TURNING_RAD * 1.01
    near = 0.1 * np.array(
        [[math.cos(inside), math.sin(inside)], [math.cos(outside), math.sin(outside)]]
    )
    np.testing.assert_array_equal(turning_toward(np.zeros(2), near), [False, True])


def test_a_unicycle_turning_toward_its_velocity_is_not_blocked() -> None:
    """Time spent turning toward the safe velocity (a unicycle cannot move sideways) is
    not time without progress: the rule waits until the robot could have moved."""
    position, goal = np.zeros(2), np.array([1.0, 0.0])
    for turning, blocked in ((True, False), (False, True)):
        resolver = DeadlockResolver(1, DT)
        perturbed = False
        for _ in range(round(1.0 / DT)):
            _, rotated = resolver.adjust(position[None], goal[None], np.array([[0.2, 0.0]]))
            resolver.observe(np.array([1]), np.array([turning]))
            perturbed = perturbed or bool(rotated[0])
        assert perturbed is blocked
        assert bool(resolver.events[0] > 0) is blocked


def _three_robot_orbit(dt: float = 0.036) -> tuple[Scenario, SimConfig]:
    """Issue 24's orbit: three Duckiebots on a grid of pitch 2.5 Ds, one parked on its
    goal, the other two swapping beside it; gamma 0.15 1/s, the central filter,
    Algorithm 1."""
    pitch = 2.5 * DS
    cells = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]) * pitch
    cells -= np.array([0.5, 0.5]) * pitch
    starts, goals = cells, cells[[0, 2, 1]]
    gap = goals - starts
    headings = np.arctan2(gap[:, 1], gap[:, 0])
    scenario = Scenario("orbit3", starts, headings, goals, ("r0", "r1", "r2"))
    config = SimConfig(
        filter="central",
        dynamics="unicycle",
        mapper="algorithm1",
        gamma_per_s=0.15,
        dt_s=dt,
        max_steps=round(60.0 / dt),
    )
    return scenario, config


def test_the_three_robot_orbit_finishes() -> None:
    scenario, config = _three_robot_orbit()
    metrics = simulate(scenario, config, lone_baseline=False).metrics
    assert metrics.reached_all, metrics.agents_at_goal
    assert metrics.min_pair_distance_m >= DS - 1e-9


def test_the_three_robot_orbit_did_not_finish_before_the_fix(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The same case with the rule before issue 24 (turning counted as time without
    progress, the window not stretched at a low gain): after 60 s no robot is at its
    goal; the three orbit one another."""
    from cbfswarm.sim import runner

    monkeypatch.setattr(
        runner, "turning_of", lambda config, headings, velocities: np.zeros(len(headings), bool)
    )
    monkeypatch.setattr(
        runner,
        "make_deadlock_resolver",
        lambda config, ids: DeadlockResolver(len(ids), config.dt_s, robot_ids=list(ids)),
    )
    scenario, config = _three_robot_orbit()
    metrics = simulate(scenario, config, lone_baseline=False).metrics
    assert not metrics.reached_all
    assert metrics.agents_at_goal == 0


def test_the_window_stretches_only_below_the_slow_gain() -> None:
    config = DeadlockConfig()
    for gamma in (1.0, 2.0, 3.0):
        assert config.for_gain(gamma) == config  # the rule as before from 1 1/s on
    assert config.for_gain(0.5).window_s == pytest.approx(config.window_s * 5.0)
    assert config.for_gain(0.15).window_s == pytest.approx(
        config.window_s * (1 + 4 * (1 / 0.15 - 1))
    )
    assert DeadlockConfig(slow_stretch=0.0).for_gain(0.1).window_s == config.window_s
    with pytest.raises(InvalidParameterError):
        config.for_gain(0.0)
    with pytest.raises(InvalidParameterError):
        DeadlockConfig(slow_stretch=-1.0)
