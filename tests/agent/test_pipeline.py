"""A per-robot control step reproduces the in-process simulator's batched local step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbfswarm.agent.certificate import chord_direction
from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.agent.pipeline import RobotController, make_point_filter
from cbfswarm.agent.rows import RowTerms
from cbfswarm.agent.staleness import StalenessPolicy
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap
from cbfswarm.sim.world import integrate_single_integrator, integrate_unicycle


def run_per_robot(scenario, config: SimConfig, lockstep: bool = True) -> np.ndarray:
    """The lockstep protocol without the network: each robot steps on its own (with
    adaptive responsibility, each tick's share messages reach every neighbour)."""
    ids = scenario.robot_ids
    controllers = [RobotController(config, robot) for robot in ids]
    positions = scenario.start_positions.copy()
    headings = scenario.start_headings.copy()
    log = [positions.copy()]
    inbox: list[dict[str, tuple[int, float]]] = [{} for _ in ids]
    for tick in range(config.max_steps):
        if np.all(np.linalg.norm(positions - scenario.goals, axis=1) <= config.goal_tolerance_m):
            break
        commands = []
        outgoing = []
        for i, controller in enumerate(controllers):
            others = np.delete(positions, i, axis=0)
            if controller.shares is None:
                commands.append(
                    controller.step(positions[i], headings[i], scenario.goals[i], others)
                )
                continue
            command, shared = controller.step_shared(
                tick,
                positions[i],
                headings[i],
                scenario.goals[i],
                tuple(r for r in ids if r != ids[i]),
                others,
                inbox[i],
                lockstep=lockstep,
            )
            commands.append(command)
            outgoing.append((ids[i], shared.claims))
        inbox = [{} for _ in ids]
        for sender, claims in outgoing:
            for neighbour, q in claims:
                inbox[ids.index(neighbour)][sender] = (tick, q)
        if config.dynamics == "single":
            positions = integrate_single_integrator(
                positions, np.array([c.safe for c in commands]), config.dt_s
            )
        else:
            positions, headings = integrate_unicycle(
                positions,
                headings,
                np.array([c.v_mps for c in commands]),
                np.array([c.omega_radps for c in commands]),
                config.dt_s,
            )
        log.append(positions.copy())
    return np.array(log)


@pytest.mark.parametrize("responsibility", ["adaptive", "half"])
@pytest.mark.parametrize("dynamics", ["single", "unicycle"])
def test_per_robot_steps_equal_the_batched_simulation(dynamics: str, responsibility: str) -> None:
    scenario = circle_swap(6, noise_m=0.001, seed=2)
    config = SimConfig(
        filter="local",
        dynamics=dynamics,  # type: ignore[arg-type]
        gamma_per_s=1.0,
        max_steps=800,
        responsibility=responsibility,  # type: ignore[arg-type]
    )
    batched = simulate(scenario, config, lone_baseline=False).trajectory.positions
    per_robot = run_per_robot(scenario, config)
    assert per_robot.shape == batched.shape
    np.testing.assert_allclose(per_robot, batched, atol=1e-9, rtol=0)


def test_realtime_shares_are_responsibilities_that_hold_the_smaller_of_two_ticks() -> None:
    """Realtime (zero range): each share becomes y / b in [0, 1], the smaller of this and
    the previous tick's, through the stale-data rule's rows; the run stays safe."""
    scenario = circle_swap(6, noise_m=0.001, seed=2)
    config = SimConfig(share_range="zero", gamma_per_s=1.0, max_steps=900)
    trajectory = run_per_robot(scenario, config, lockstep=False)
    first, second = np.triu_indices(6, 1)
    distances = np.linalg.norm(trajectory[:, first] - trajectory[:, second], axis=2)
    assert distances.min() >= 0.17 - 1e-9
    assert np.all(np.linalg.norm(trajectory[-1] - scenario.goals, axis=1) <= 0.05)


def test_a_realtime_step_on_a_tick_already_stepped_on_sends_nothing_new() -> None:
    config = SimConfig(share_range="zero", gamma_per_s=1.0)
    controller = RobotController(config, "r0")
    args = (np.zeros(2), 0.0, np.array([1.0, 0.0]), ("r1",), np.array([[0.3, 0.0]]), {})
    _, first = controller.step_shared(5, *args, lockstep=False)
    again, second = controller.step_shared(5, *args, lockstep=False)
    assert first.claims and not second.claims  # no second message for tick 5
    # It keeps the share it took (a new pair: b/2, i.e. responsibility 1/2).
    assert -0.6 * again.safe[0] <= 0.5 * (0.3**2 - 0.17**2) + 1e-12


# --------------------------------------------------------------------------- one set of rows


def _stale_scene(rng: np.random.Generator) -> tuple[np.ndarray, float, np.ndarray, RowTerms]:
    """A robot at the origin and 1-3 neighbours whose poses are stale: each distance to
    keep inflated well above Ds (but below the current distance)."""
    count = int(rng.integers(1, 4))
    angles = rng.uniform(-np.pi, np.pi, count)
    gaps = rng.uniform(0.22, 0.5, count)
    neighbors = np.column_stack([gaps * np.cos(angles), gaps * np.sin(angles)])
    kept = 0.17 + rng.uniform(0.3, 0.95, count) * (gaps - 0.17)
    terms = RowTerms(np.full(count, 0.5), kept, np.zeros(count))
    return neighbors, float(rng.uniform(-np.pi, np.pi)), rng.uniform(-1.0, 1.0, 2), terms


@pytest.mark.parametrize("mapper", ["algorithm1", "near_identity"])
def test_a_unicycle_is_certified_against_the_stale_rows_the_filter_used(mapper: str) -> None:
    """The certificate sees the very rows the step built from the trust: the command
    carries them, and the executed chord keeps every inflated row (built here
    independently). Certifying against plain-Ds rows instead lets chords through that
    break the inflated ones."""
    config = SimConfig(dynamics="unicycle", mapper=mapper, gamma_per_s=2.0)  # type: ignore[arg-type]
    reference = LocalFilter(config.filter_params(), config.effective_sensing_radius_m())
    rng = np.random.default_rng(7)
    for _ in range(300):
        neighbors, heading, goal, terms = _stale_scene(rng)
        controller = RobotController(config)
        headings = rng.uniform(-np.pi, np.pi, terms.count)
        command = controller.step(np.zeros(2), heading, goal, neighbors, terms, headings)
        expected = reference.build(np.zeros(2), neighbors, terms)
        assert command.rows is not None
        np.testing.assert_array_equal(command.rows.bounds, expected.bounds)
        np.testing.assert_array_equal(command.rows.normals, expected.normals)
        chord = (
            command.v_mps
            * chord_direction(np.array([heading]), np.array([command.omega_radps]), config.dt_s)[0]
        )
        assert np.all(expected.normals @ chord <= expected.bounds + 1e-12)


def test_the_look_ahead_filter_keeps_the_configured_speed_limit() -> None:
    """Near-identity unicycles filter their look-ahead points with the configured limit:
    under ``--speed-limit disc`` the points' velocities stay in the disc (the box would
    let them reach sqrt(2) alpha), and the certificate holds the centres' chords to the
    disc's polygon too."""
    config = SimConfig(dynamics="unicycle", mapper="near_identity", speed_limit="disc")
    points = make_point_filter(config)
    assert points.params.speed_limit == "disc"
    assert points.params.safety_distance_m == config.filter_safety_distance_m()
    alpha = config.max_speed_mps
    result = points.filter(np.zeros(2), np.array([alpha, alpha]), np.array([[3.0, 3.0]]))
    assert np.linalg.norm(result.velocity) <= alpha * (1.0 + 1e-12)
    controller = RobotController(config)
    command = controller.step(
        np.zeros(2), math.pi / 4, np.array([5.0, 5.0]), np.array([[3.0, 3.0]]), None, np.zeros(1)
    )
    assert command.rows is not None
    certified = command.rows.certificate()
    assert certified.A.shape[1] == command.rows.count + 32  # the disc's polygon joined
    chord = (
        command.v_mps
        * chord_direction(np.array([math.pi / 4]), np.array([command.omega_radps]), config.dt_s)[0]
    )
    assert np.linalg.norm(chord) <= alpha * (1.0 + 1e-12)


def test_the_rows_of_an_adaptive_step_name_their_neighbours_in_the_callers_order() -> None:
    """Each row of an adaptive step points at its neighbour in the order the caller gave
    them (shared rows and rows of neighbours taken alone alike): the normal of a pair
    row is -2 (x_i - x_j)."""
    config = SimConfig(gamma_per_s=1.0)
    controller = RobotController(config, "r1")
    ids = ("r9", "r0", "r5")
    neighbors = np.array([[0.25, 0.0], [0.0, 0.24], [-0.26, 0.02]])
    trust = StalenessPolicy(config.safety_distance_m, config.max_speed_mps).assess(
        np.zeros(3), cooperative=np.array([True, False, True])
    )
    command, shared = controller.step_shared(
        0, np.zeros(2), 0.0, np.array([1.0, 1.0]), ids, neighbors, {}, trust
    )
    assert command.rows is shared.rows and command.rows is not None
    assert command.rows.count == 3
    for normal, k in zip(command.rows.normals, command.rows.neighbor, strict=True):
        np.testing.assert_array_equal(normal, -2.0 * (np.zeros(2) - neighbors[k]))
