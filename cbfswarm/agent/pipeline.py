"""One robot's control step: commander -> deadlock rule -> local CBF -> motion mapper.

This is the per-robot twin of the in-process simulator's batched step
(:func:`cbfswarm.sim.runner.simulate` with ``filter="local"``): the same functions on a
batch of one, so that a lockstep multi-process run reproduces the in-process trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent.controller import PController, PDController
from cbfswarm.agent.deadlock import DeadlockResolver
from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.agent.mapper import (
    WheelCalibration,
    algorithm1_batch,
    near_identity_batch,
    unicycle_to_wheels,
)
from cbfswarm.cbf import FilterStatus
from cbfswarm.sim.runner import SimConfig

__all__ = ["RobotController", "StepCommand"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class StepCommand:
    """What one control step decided.

    Attributes:
        desired: (2,) desired velocity after the deadlock rule (m/s, world frame).
        safe: (2,) filtered velocity (m/s, world frame).
        v_mps, omega_radps: Unicycle command (zero v and omega for single integrators).
        left, right: Wheel duty cycles in [-1, 1] (Duckietown kinematics).
        status: The filter's outcome.
        solve_time_s: The filter's solve time (s).
        active_rows: Binding rows of this robot at the solution.
        perturbed: Whether the deadlock rule rotated the desired velocity.
    """

    desired: FloatArray
    safe: FloatArray
    v_mps: float
    omega_radps: float
    left: float
    right: float
    status: FilterStatus
    solve_time_s: float
    active_rows: int
    perturbed: bool


class RobotController:
    """Stateful control step of one robot (the commander's and deadlock rule's state).

    A step is :meth:`desired` (commander and deadlock rule), a filter (the local one in
    :meth:`step`, or the coordinator's centralized QP), then :meth:`finish` (the deadlock
    rule learns the binding rows; the mapper turns the safe velocity into wheels).
    """

    def __init__(
        self,
        config: SimConfig,
        robot: str = "r0",
        calibration: WheelCalibration | None = None,
        compiled: bool | None = None,
    ) -> None:
        self.config = config
        self.calibration = calibration or WheelCalibration()
        self.commander: PController | PDController
        if config.controller == "p":
            self.commander = PController(config.gain_p_per_s, config.max_speed_mps)
        else:
            self.commander = PDController(config.gain_p_per_s, config.gain_d, config.max_speed_mps)
        self.resolver = (
            DeadlockResolver(1, config.dt_s, robot_ids=[robot])
            if config.deadlock == "right_hand"
            else None
        )
        self.filter = LocalFilter(
            config.safety_distance_m,
            config.gamma_per_s,
            config.max_speed_mps,
            config.effective_sensing_radius_m(),
            config.class_k,
            compiled=compiled,
        )
        self._mapper = config.mapper_config()

    @property
    def deadlock_events(self) -> int:
        """Times the deadlock rule found this robot blocked."""
        return 0 if self.resolver is None else int(self.resolver.events[0])

    def new_goal(self) -> None:
        """Forget progress history (the deadlock rule restarts for the new goal)."""
        if self.resolver is not None:
            self.resolver.reset()
        if isinstance(self.commander, PDController):
            self.commander.reset()

    def desired(
        self, position_in_world: FloatArray, goal_in_world: FloatArray
    ) -> tuple[FloatArray, bool]:
        """Desired velocity (m/s) toward the goal, after the deadlock rule; and whether
        the rule rotated it."""
        position = position_in_world.reshape(1, 2)
        goal = goal_in_world.reshape(1, 2)
        if isinstance(self.commander, PDController):
            desired = self.commander.command_batch(position, goal, self.config.dt_s)
        else:
            desired = self.commander.command_batch(position, goal)
        if self.resolver is None:
            return desired[0], False
        adjusted, rotated = self.resolver.adjust(position, goal, desired)
        return adjusted[0], bool(rotated[0])

    def finish(
        self,
        desired: FloatArray,
        safe: FloatArray,
        heading_rad: float,
        status: FilterStatus,
        active_rows: int,
        solve_time_s: float,
        perturbed: bool,
    ) -> StepCommand:
        """Close the step: record binding rows, map the safe velocity to wheels."""
        if self.resolver is not None:
            self.resolver.observe(np.array([active_rows]))
        v = omega = 0.0
        if self.config.dynamics == "unicycle":
            headings = np.array([heading_rad])
            if self.config.mapper == "algorithm1":
                v_a, omega_a = algorithm1_batch(safe[None, :], headings, self._mapper)
            else:
                v_a, omega_a = near_identity_batch(
                    safe[None, :], headings, self.config.projection_distance_m
                )
            v = float(v_a[0])
            limit = self.config.omega_max_radps
            omega = float(np.clip(omega_a[0], -limit, limit))
        wheels = unicycle_to_wheels(v, omega, self.calibration)
        return StepCommand(
            desired,
            safe,
            v,
            omega,
            wheels.left,
            wheels.right,
            status,
            solve_time_s,
            active_rows,
            perturbed,
        )

    def step(
        self,
        position_in_world: FloatArray,
        heading_rad: float,
        goal_in_world: FloatArray,
        neighbor_positions: FloatArray,
        responsibility: FloatArray | None = None,
        safety_distance_m: FloatArray | None = None,
        neighbor_speed_mps: FloatArray | None = None,
    ) -> StepCommand:
        """A whole step with the local filter, from the robot's pose, goal and neighbours
        (optionally each neighbour's share and distance to keep, see
        :class:`cbfswarm.agent.staleness.StalenessPolicy`)."""
        desired, perturbed = self.desired(position_in_world, goal_in_world)
        result = self.filter.filter(
            position_in_world,
            desired,
            neighbor_positions,
            responsibility,
            safety_distance_m,
            neighbor_speed_mps,
        )
        return self.finish(
            desired,
            result.velocity,
            heading_rad,
            result.status,
            len(result.active_neighbors),
            result.solve_time_s,
            perturbed,
        )
