"""A per-robot control step reproduces the in-process simulator's batched local step."""

from __future__ import annotations

import numpy as np
import pytest

from cbfswarm.agent.pipeline import RobotController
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
