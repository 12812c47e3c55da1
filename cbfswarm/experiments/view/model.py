"""What the view shows, as frames: the state of a swarm at an instant, from its messages.

:class:`SwarmModel` takes decoded messages in receive order (live from Zenoh, or from a
recording) and answers :meth:`SwarmModel.frame`: every robot's pose, goal, status class
(its colour) and filter token, the binding pairs, the minimum pair distance, the tick
rate and the pose-to-command latency. Frames are plain JSON-ready dicts: the page
(``static/view.js``) draws them, the tests read them.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cbfswarm.cbf import FilterParams
from cbfswarm.experiments.observe import STATUS_COLOURS, binding_pairs, status_class
from cbfswarm.sim.world import pair_distances
from cbfswarm.wire import AgentStatus, Goal, Message, Pose, SimTick, WheelCommand

__all__ = ["RATE_WINDOW_S", "SwarmModel", "ViewSettings"]

RATE_WINDOW_S = 2.0
"""Tick rate and latency are measured over the last this many seconds."""


@dataclass(frozen=True)
class ViewSettings:
    """What the view needs to know of the swarm's filter.

    Attributes:
        params: Ds, gamma, alpha and the class-K function (binding pairs, discs).
        central: The centralized filter runs (its rows are pair rows, not half rows).
    """

    params: FilterParams
    central: bool = False


@dataclass
class _Robot:
    x_m: float = math.nan
    y_m: float = math.nan
    theta_rad: float = 0.0
    goal: tuple[float, float] | None = None
    status: AgentStatus | None = None


class SwarmModel:
    """The swarm as its messages tell it (see the module doc). Thread-safe: Zenoh
    callbacks feed it while the server takes frames.

    Args:
        settings: The filter's parameters.
        roster: Robot ids to show in this order (others are added as they appear).
    """

    def __init__(self, settings: ViewSettings, roster: Iterable[str] = ()) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {robot: _Robot() for robot in roster}
        self._ticks: deque[float] = deque()
        self._poses: deque[float] = deque()
        self._latencies: deque[tuple[float, float]] = deque()
        self._last_tick: int | None = None
        self.messages = 0

    def _robot(self, robot: str) -> _Robot:
        state = self._robots.get(robot)
        if state is None:
            state = self._robots[robot] = _Robot()
        return state

    def add(self, time_s: float, message: Message) -> None:
        """One message received at ``time_s`` (wall clock, s)."""
        with self._lock:
            self.messages += 1
            if isinstance(message, SimTick):
                if self._last_tick is not None and message.tick <= self._last_tick:
                    return  # a cell frame of a tick already seen
                self._last_tick = message.tick
                self._ticks.append(time_s)
                for pose in message.poses:
                    self._pose(pose)
            elif isinstance(message, Pose):
                self._poses.append(time_s)
                self._pose(message)
            elif isinstance(message, AgentStatus):
                state = self._robot(message.robot)
                state.status = message
                if message.goal_x_m is not None and message.goal_y_m is not None:
                    state.goal = (message.goal_x_m, message.goal_y_m)
                if math.isnan(state.x_m) and message.x_m is not None and message.y_m is not None:
                    state.x_m, state.y_m = message.x_m, message.y_m
                    state.theta_rad = message.theta_rad or 0.0
            elif isinstance(message, Goal):
                state = self._robot(message.robot)
                if state.status is None or state.status.goal_x_m is None:
                    state.goal = (message.x_m, message.y_m)
            elif isinstance(message, WheelCommand) and message.pose_stamp_s is not None:
                self._latencies.append((time_s, time_s - message.pose_stamp_s))
            self._forget(time_s - RATE_WINDOW_S)

    def _pose(self, pose: Pose) -> None:
        state = self._robot(pose.robot)
        state.x_m, state.y_m, state.theta_rad = pose.x_m, pose.y_m, pose.theta_rad

    def _forget(self, before_s: float) -> None:
        for times in (self._ticks, self._poses):
            while times and times[0] < before_s:
                times.popleft()
        while self._latencies and self._latencies[0][0] < before_s:
            self._latencies.popleft()

    def frame(self, time_s: float) -> dict[str, Any]:
        """The state at ``time_s`` (the time of the last message given, for a replay)."""
        with self._lock:
            self._forget(time_s - RATE_WINDOW_S)
            ids = list(self._robots)
            robots = [self._robots[robot] for robot in ids]
            ticks = len(self._ticks)
            poses = len(self._poses)
            latencies = [latency for _, latency in self._latencies]
        positions = np.array([[r.x_m, r.y_m] for r in robots], dtype=np.float64).reshape(-1, 2)
        safe = np.array(
            [
                [r.status.safe_vx_mps, r.status.safe_vy_mps] if r.status else [0.0, 0.0]
                for r in robots
            ],
            dtype=np.float64,
        ).reshape(-1, 2)
        active = [r.status.active_constraints if r.status else 0 for r in robots]
        pairs = binding_pairs(
            positions, safe, active, self.settings.params, central=self.settings.central
        )
        seen = np.isfinite(positions).all(axis=1)
        count_seen = int(np.count_nonzero(seen))
        distances = pair_distances(positions[seen]) if count_seen >= 2 else None
        # Ticks per second, or (no simulator) pose messages per robot per second.
        rate_hz = (ticks if ticks else poses / max(1, count_seen)) / RATE_WINDOW_S
        entries = []
        for robot, state in zip(ids, robots, strict=True):
            cls = status_class(state.status)
            entries.append(
                {
                    "id": robot,
                    "x": _number(state.x_m),
                    "y": _number(state.y_m),
                    "th": state.theta_rad,
                    "goal": list(state.goal) if state.goal is not None else None,
                    "cls": cls,
                    "colour": STATUS_COLOURS[cls],
                    "token": state.status.filter_status if state.status else None,
                    "rows": state.status.active_constraints if state.status else 0,
                }
            )
        return {
            "t": time_s,
            "ds": self.settings.params.safety_distance_m,
            "robots": entries,
            "pairs": [list(pair) for pair in pairs],
            "dmin": float(distances.min()) if distances is not None and distances.size else None,
            "tick_hz": rate_hz,
            "latency_ms": 1e3 * float(np.median(latencies)) if latencies else None,
        }


def _number(value: float) -> float | None:
    return value if math.isfinite(value) else None
