"""A recorded run: every robot's pose, desired and safe command at every step."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["GoalChange", "Trajectory"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GoalChange:
    """A robot's goal changed during the run (a live goal, e.g. ``cbfswarm goto``).

    Attributes:
        time_s: From this time on (s, the run's clock), the robot had the new goal.
        robot_index: Which robot (index into ``robot_ids``).
        x_m, y_m: The new goal (m).
    """

    time_s: float
    robot_index: int
    x_m: float
    y_m: float


@dataclass(frozen=True)
class Trajectory:
    """Full record of a run with T steps and N robots.

    Attributes:
        times_s: (T + 1,) time of each recorded state (s).
        positions: (T + 1, N, 2) positions in the world frame (m).
        headings_rad: (T + 1, N) headings (rad); constant for single-integrator robots.
        desired: (T, N, 2) desired velocities from the commander (m/s).
        safe: (T, N, 2) velocities after the filter (m/s).
        goals: (N, 2) each robot's goal at the end of the run (m).
        robot_ids: N robot names.
        safety_distance_m: Ds of the run (m).
        config: The run's settings (JSON-serializable).
        goal_changes: Goals that changed during the run, in time order; empty when
            every robot kept its first goal.
        start_goals: (N, 2) goals at the start (m); ``None``: the same as ``goals``.
    """

    times_s: FloatArray
    positions: FloatArray
    headings_rad: FloatArray
    desired: FloatArray
    safe: FloatArray
    goals: FloatArray
    robot_ids: tuple[str, ...]
    safety_distance_m: float
    config: dict[str, Any]
    goal_changes: tuple[GoalChange, ...] = field(default=())
    start_goals: FloatArray | None = None

    @property
    def steps(self) -> int:
        """Number of control steps T."""
        return len(self.desired)

    def goals_per_state(self) -> FloatArray:
        """(T + 1, N, 2) the goal each robot had at each recorded state (m)."""
        start = self.goals if self.start_goals is None else self.start_goals
        goals = np.repeat(start[None].astype(np.float64), len(self.times_s), axis=0)
        for change in self.goal_changes:
            later = self.times_s >= change.time_s - 1e-9
            goals[later, change.robot_index] = (change.x_m, change.y_m)
        return goals

    def min_pair_distance_per_step(self) -> FloatArray:
        """(T + 1,) smallest centre-to-centre distance at each recorded state (m)."""
        count = self.positions.shape[1]
        if count < 2:
            return np.full(len(self.times_s), np.inf)
        first, second = np.triu_indices(count, k=1)
        gaps = self.positions[:, first] - self.positions[:, second]
        return np.sqrt(np.einsum("tpk,tpk->tp", gaps, gaps)).min(axis=1)

    def save(self, path: str | Path) -> None:
        """Write the trajectory as a compressed ``.npz``."""
        np.savez_compressed(
            path,
            times_s=self.times_s,
            positions=self.positions,
            headings_rad=self.headings_rad,
            desired=self.desired,
            safe=self.safe,
            goals=self.goals,
            robot_ids=np.array(self.robot_ids),
            safety_distance_m=np.float64(self.safety_distance_m),
            config=np.array(json.dumps(self.config)),
            start_goals=self.goals if self.start_goals is None else self.start_goals,
            goal_change_times_s=np.array([c.time_s for c in self.goal_changes], np.float64),
            goal_change_robots=np.array([c.robot_index for c in self.goal_changes], np.int64),
            goal_change_goals=np.array(
                [(c.x_m, c.y_m) for c in self.goal_changes], np.float64
            ).reshape(-1, 2),
        )

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a trajectory written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            changes: tuple[GoalChange, ...] = ()
            if "goal_change_times_s" in data.files:
                changes = tuple(
                    GoalChange(float(t), int(i), float(g[0]), float(g[1]))
                    for t, i, g in zip(
                        data["goal_change_times_s"],
                        data["goal_change_robots"],
                        data["goal_change_goals"],
                        strict=True,
                    )
                )
            return cls(
                times_s=data["times_s"],
                positions=data["positions"],
                headings_rad=data["headings_rad"],
                desired=data["desired"],
                safe=data["safe"],
                goals=data["goals"],
                robot_ids=tuple(str(r) for r in data["robot_ids"]),
                safety_distance_m=float(data["safety_distance_m"]),
                config=json.loads(str(data["config"])),
                goal_changes=changes,
                start_goals=data["start_goals"] if "start_goals" in data.files else None,
            )
