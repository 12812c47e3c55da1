"""The per-step record of a multi-process simulator run, turned into a Trajectory.

:class:`Recorder` collects what :class:`~cbfswarm.sim.process.SimulatorProcess`
integrates, step by step, shaped like the logs of :func:`cbfswarm.sim.runner.simulate`,
notes the step at which every robot was at its goal, and follows live goal changes (a
goal accepted from any issuer replaces the scenario's for the rest of the run).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfswarm.sim.runner import SimConfig, all_reached
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import GoalChange, Trajectory

__all__ = ["Recorder"]

FloatArray = NDArray[np.float64]


class Recorder:
    """Positions and headings per step (the start included), desired and safe
    velocities per step, each robot's current goal with every change, and the first step
    at which every robot was at its current goal.

    Args:
        scenario: Goals, robot ids and name of the run.
        config: Step, goal tolerance, stopping rule, safety distance.
        positions: (N, 2) start positions (m).
        headings: (N,) start headings (rad).
    """

    def __init__(
        self,
        scenario: Scenario,
        config: SimConfig,
        positions: FloatArray,
        headings: FloatArray,
    ) -> None:
        self.scenario = scenario
        self.config = config
        self._goals = scenario.goals.astype(np.float64)
        self.times_s: list[float] = [0.0]
        self.positions: list[FloatArray] = [positions.copy()]
        self.headings: list[FloatArray] = [headings.copy()]
        self.desired: list[FloatArray] = []
        self.safe: list[FloatArray] = []
        self.goal_changes: list[GoalChange] = []
        self.reach_step: int | None = 0 if all_reached(positions, self._goals, config) else None

    @property
    def goals(self) -> FloatArray:
        """(N, 2) each robot's current goal (m)."""
        return self._goals.copy()

    def set_goal(self, index: int, goal: tuple[float, float], time_s: float) -> bool:
        """Robot ``index`` follows ``goal`` from ``time_s`` on (s); True if it changed.

        The reach step is then that of the new goals: None until all are reached again.
        """
        if (self._goals[index, 0], self._goals[index, 1]) == goal:
            return False
        self._goals[index] = goal
        self.goal_changes.append(GoalChange(time_s, index, goal[0], goal[1]))
        self.reach_step = (
            self.steps if all_reached(self.positions[-1], self._goals, self.config) else None
        )
        return True

    @property
    def steps(self) -> int:
        """Steps integrated so far."""
        return len(self.positions) - 1

    def finished(self) -> bool:
        """Every robot is at its goal and the run stops when they are."""
        return self.reach_step is not None and self.config.stop_when_reached

    def add_step(
        self, positions: FloatArray, headings: FloatArray, time_s: float | None = None
    ) -> None:
        """The state after one more step, at ``time_s`` from the start (default: one
        more ``dt``; the realtime world runs on the wall clock)."""
        self.times_s.append(self.config.dt_s * len(self.times_s) if time_s is None else time_s)
        self.positions.append(positions.copy())
        self.headings.append(headings.copy())
        if self.reach_step is None and all_reached(positions, self._goals, self.config):
            self.reach_step = self.steps

    @property
    def reach_time_s(self) -> float | None:
        """When every robot was at its goal (s from the start), or ``None``."""
        return None if self.reach_step is None else self.times_s[self.reach_step]

    def add_velocities(self, rows: Sequence[tuple[float, float, float, float]]) -> None:
        """One step's (desired vx, desired vy, safe vx, safe vy) per robot (NaN: unknown)."""
        array = np.array(rows, dtype=np.float64).reshape(len(rows), 4)
        self.desired.append(array[:, :2].copy())
        self.safe.append(array[:, 2:].copy())

    def trajectory(self, **config: Any) -> Trajectory:
        """The run as a :class:`~cbfswarm.sim.trajectory.Trajectory`; ``config`` is added
        to the scenario name and SimConfig in its ``config`` (e.g. clock and swarm)."""
        steps = len(self.desired)
        count = self.scenario.count
        return Trajectory(
            times_s=np.array(self.times_s[: steps + 1], dtype=np.float64),
            positions=np.array(self.positions),
            headings_rad=np.array(self.headings),
            desired=np.array(self.desired, dtype=np.float64).reshape(steps, count, 2),
            safe=np.array(self.safe, dtype=np.float64).reshape(steps, count, 2),
            goals=self._goals.copy(),
            robot_ids=self.scenario.robot_ids,
            safety_distance_m=self.config.safety_distance_m,
            config={"scenario": self.scenario.name, **asdict(self.config), **config},
            goal_changes=tuple(sorted(self.goal_changes, key=lambda c: c.time_s)),
            start_goals=self.scenario.goals.astype(np.float64).copy(),
        )
