"""A per-robot control step reproduces the in-process simulator's batched local step."""

from __future__ import annotations

import numpy as np
import pytest

from cbfswarm.agent.pipeline import RobotController
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap
from cbfswarm.sim.world import integrate_single_integrator, integrate_unicycle


def run_per_robot(scenario, config: SimConfig) -> np.ndarray:
    """The lockstep protocol without the network: each robot steps on its own."""
    controllers = [RobotController(config, robot) for robot in scenario.robot_ids]
    positions = scenario.start_positions.copy()
    headings = scenario.start_headings.copy()
    log = [positions.copy()]
    for _ in range(config.max_steps):
        if np.all(np.linalg.norm(positions - scenario.goals, axis=1) <= config.goal_tolerance_m):
            break
        commands = []
        for i, controller in enumerate(controllers):
            others = np.delete(positions, i, axis=0)
            commands.append(controller.step(positions[i], headings[i], scenario.goals[i], others))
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


@pytest.mark.parametrize("dynamics", ["single", "unicycle"])
def test_per_robot_steps_equal_the_batched_simulation(dynamics: str) -> None:
    scenario = circle_swap(6, noise_m=0.001, seed=2)
    config = SimConfig(filter="local", dynamics=dynamics, gamma_per_s=1.0, max_steps=800)  # type: ignore[arg-type]
    batched = simulate(scenario, config, lone_baseline=False).trajectory.positions
    per_robot = run_per_robot(scenario, config)
    assert per_robot.shape == batched.shape
    np.testing.assert_allclose(per_robot, batched, atol=1e-9, rtol=0)
