"""A run rebuilt from a recording: what :mod:`cbfswarm.experiments.report` rebuilds and
:mod:`cbfswarm.experiments.report_plots` draws (the types both share, so that neither
imports the other's module for them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from cbfswarm.experiments.observe import status_class
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.wire import AgentStatus

__all__ = ["Mode", "RecordedRun", "RobotLog"]

Mode = Literal["lockstep", "realtime", "poses"]
"""Where a rebuilt run's states come from (see :mod:`cbfswarm.experiments.report`)."""


@dataclass
class RobotLog:
    """What one agent reported, status by status.

    Attributes:
        times_s: Receive time of each status (s since the recording's first message).
        sim_times_s: Its tick times dt (simulated time in lockstep; 0 for a status sent
            before the tick it names was out, i.e. before the run).
        desired: (K, 2) desired velocities (m/s).
        safe: (K, 2) safe velocities (m/s).
        active: (K,) binding rows.
        tokens: The filter status token of each status.
        classes: Its :func:`~cbfswarm.experiments.observe.status_class`.
        goals: Every goal the agent reported, as (time s, x m, y m), in order.
    """

    times_s: list[float] = field(default_factory=list)
    sim_times_s: list[float] = field(default_factory=list)
    desired: list[tuple[float, float]] = field(default_factory=list)
    safe: list[tuple[float, float]] = field(default_factory=list)
    active: list[int] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)
    classes: list[str] = field(default_factory=list)
    goals: list[tuple[float, float, float]] = field(default_factory=list)

    def add(self, time_s: float, sim_time_s: float, status: AgentStatus) -> None:
        self.times_s.append(time_s)
        self.sim_times_s.append(sim_time_s)
        self.desired.append((status.desired_vx_mps, status.desired_vy_mps))
        self.safe.append((status.safe_vx_mps, status.safe_vy_mps))
        self.active.append(status.active_constraints)
        self.tokens.append(status.filter_status)
        self.classes.append(status_class(status))
        if status.goal_x_m is not None and status.goal_y_m is not None:
            goal = (status.goal_x_m, status.goal_y_m)
            if not self.goals or self.goals[-1][1:] != goal:
                self.goals.append((time_s, *goal))


@dataclass(frozen=True)
class RecordedRun:
    """A run rebuilt from a recording (see :mod:`cbfswarm.experiments.report`).

    Attributes:
        trajectory: States, velocities and goals, as the simulator records them.
        metrics: The run's metrics (``RunMetrics.to_dict()`` plus what a recording
            tells: clock, tick rate, latencies, message counts, goal changes).
        robots: What each agent reported over time, by robot id.
        latencies_s: Every pose-to-command latency measured (s).
        latency_times_s: When each was measured (s since the recording's start).
        mode: ``lockstep``, ``realtime`` or ``poses`` (where the states come from).
    """

    trajectory: Trajectory
    metrics: dict[str, Any]
    robots: dict[str, RobotLog]
    latencies_s: list[float]
    latency_times_s: list[float]
    mode: Mode
