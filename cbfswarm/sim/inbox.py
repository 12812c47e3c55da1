"""What the agents send the simulator process, as its Zenoh callbacks store it.

:class:`Inbox` is the state shared by the callbacks (wheel commands, agent statuses,
liveliness tokens) and the simulation loop of :class:`~cbfswarm.sim.process.SimulatorProcess`,
guarded by one condition variable. Callbacks only decode, check and store; the loop
reads through the methods here, which take the lock themselves.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import zenoh

from cbfswarm.sim.saturation import WheelLimits
from cbfswarm.wire import ALIVE_TOPIC, AgentStatus, WheelCommand
from cbfswarm.wire.receive import Problem, Receiver

__all__ = [
    "NAN_VELOCITIES",
    "STOP_POLL_S",
    "Inbox",
    "Segment",
    "VelocityRow",
    "held_segments",
    "status_velocities",
]

log = logging.getLogger(__name__)

STOP_POLL_S = 0.05
"""How often a blocking wait looks at the stop event (s)."""

VelocityRow = tuple[float, float, float, float]
"""One robot's (desired vx, desired vy, safe vx, safe vy) of one step (m/s)."""

NAN_VELOCITIES: VelocityRow = (math.nan,) * 4
"""The velocities of a robot whose status did not arrive."""

_Message = TypeVar("_Message", WheelCommand, AgentStatus)

Segment = tuple[float, WheelCommand | None]
"""A stretch of one step: (its duration in simulated seconds, the command in force;
``None``: braking)."""


def status_velocities(status: AgentStatus) -> VelocityRow:
    """The desired and safe velocities an agent reported."""
    return (status.desired_vx_mps, status.desired_vy_mps, status.safe_vx_mps, status.safe_vy_mps)


class Inbox:
    """State shared by the Zenoh callbacks and the simulation loop (under ``cond``).

    Callbacks only decode and store; the loop does all the work.

    Args:
        robot_ids: The scenario's robots, in index order; samples of other robots are
            dropped (after their key and payload were checked).
        planar: Single-integrator robots: a wheel command must carry ``vx``/``vy``.
        limits: The robots' motor limits: commands beyond are counted (``saturated``)
            and logged here, cut to the limits where they are applied.
    """

    def __init__(
        self, robot_ids: tuple[str, ...], *, planar: bool, limits: WheelLimits | None = None
    ) -> None:
        self.cond = threading.Condition()
        self.count = len(robot_ids)
        self.index = {robot: i for i, robot in enumerate(robot_ids)}
        self.planar = planar
        self.alive: set[int] = set()
        self.has_goal: set[int] = set()
        self.receiver = Receiver("simulator", log)
        self.running = False  # tick 0 published: measure latencies, keep statuses
        self.current_tick = -1  # last tick published (lockstep collects its commands)
        self.tick_commands: dict[int, WheelCommand] = {}
        self.latest_command: dict[int, WheelCommand] = {}
        self.latest_received_s: dict[int, float] = {}  # time.monotonic() of arrival
        self.latest_status: dict[int, AgentStatus] = {}
        self.statuses: dict[tuple[int, int], VelocityRow] = {}
        self.latencies: list[float] = []
        self.limits = limits
        self.saturated = 0
        """Wheel commands beyond the robots' limits (cut to them when applied)."""
        self._saturation_logged_s = -math.inf
        self.goals: dict[int, tuple[float, float]] = {}
        """Each robot's current goal, as its agent last reported it."""
        self.goal_updates: list[tuple[int, tuple[float, float], int]] = []
        """(robot index, new goal, status tick) not yet taken by the loop."""
        self.status_ticks: dict[int, int] = {}
        """Each robot's latest status tick (the tick of the pose its agent stepped on)."""
        self.arrivals: dict[int, list[tuple[float, WheelCommand]]] = {}
        """Realtime: commands by arrival (``time.monotonic()``) since the last step."""

    # ------------------------------------------------------------------ callbacks

    def _decode(
        self,
        sample: zenoh.Sample,
        kind: type[_Message],
        check: Callable[[_Message], str | Problem | None] | None = None,
    ) -> tuple[int, _Message] | None:
        """(robot index, message) of a sample; None when it was dropped (a payload that
        does not decode, names another robot than its key, or fails ``check``: counted)
        or is of a robot outside the scenario (checked the same way, then ignored)."""
        message = self.receiver.decode(sample, kind, check, robot_key=True)
        if message is None:
            return None
        index = self.index.get(message.robot)
        return None if index is None else (index, message)

    def _check_planar(self, command: WheelCommand) -> str | Problem | None:
        if self.planar and (command.vx_mps is None or command.vy_mps is None):
            return "single-integrator robot: vx/vy must be set"
        return None

    def on_wheels(self, sample: zenoh.Sample) -> None:
        """Callback of the ``wheels`` subscriber."""
        received_s = time.time()
        decoded = self._decode(sample, WheelCommand, self._check_planar)
        if decoded is None:
            return
        index, command = decoded
        if self.limits is not None:
            beyond = self.limits.beyond(command, self.planar)
            if beyond is not None:
                self._note_saturated(command.robot, beyond)
        with self.cond:
            if self.running and command.pose_stamp_s is not None:
                self.latencies.append(received_s - command.pose_stamp_s)
            self.latest_command[index] = command
            self.latest_received_s[index] = time.monotonic()
            if self.running:
                self.arrivals.setdefault(index, []).append((self.latest_received_s[index], command))
            if command.tick is not None and command.tick == self.current_tick:
                self.tick_commands[index] = command
                self.cond.notify_all()

    def _note_saturated(self, robot: str, beyond: str) -> None:
        with self.cond:
            self.saturated += 1
            now = time.monotonic()
            if now - self._saturation_logged_s < 1.0:
                return
            self._saturation_logged_s = now
            count = self.saturated
        log.warning(
            "%s's wheel command: %s: saturated to the limit (%d such commands so far)",
            robot,
            beyond,
            count,
        )

    def on_status(self, sample: zenoh.Sample) -> None:
        """Callback of the ``status`` subscriber."""
        decoded = self._decode(sample, AgentStatus)
        if decoded is None:
            return
        index, status = decoded
        with self.cond:
            # The latest, not the largest: before tick 0 (or without a simulator's
            # ticks) an agent's tick counts its own steps.
            self.status_ticks[index] = status.tick
            self.cond.notify_all()
            if status.goal_x_m is not None and status.goal_y_m is not None:
                goal = (status.goal_x_m, status.goal_y_m)
                if self.goals.get(index) != goal:
                    self.goals[index] = goal
                    self.goal_updates.append((index, goal, status.tick))
            if status.goal_x_m is not None and index not in self.has_goal:
                self.has_goal.add(index)
                self.cond.notify_all()
            if self.running:
                self.latest_status[index] = status
            # A status of tick k counts only once SimTick k is out (not a startup one).
            if status.tick <= self.current_tick:
                self.statuses[(index, status.tick)] = status_velocities(status)
                self.cond.notify_all()

    def on_alive(self, sample: zenoh.Sample) -> None:
        """Callback of the liveliness subscriber on the ``alive`` keys."""
        robot = self.receiver.key_robot(sample, ALIVE_TOPIC)
        index = None if robot is None else self.index.get(robot)
        if index is None:
            return
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(index)
            else:
                self.alive.discard(index)
            self.cond.notify_all()

    # ------------------------------------------------------------------ the loop's side

    def _wait(self, done: Callable[[], bool], deadline: float, stop: threading.Event) -> bool:
        """With ``cond`` held: wait until ``done()`` or the deadline (monotonic clock).

        Returns False when ``stop`` was set first, else True.
        """
        while True:
            if stop.is_set():
                return False
            if done():
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return True
            self.cond.wait(min(remaining, STOP_POLL_S))

    def open_tick(self, tick: int) -> None:
        """From now on, collect the wheel commands of ``tick`` (and keep statuses)."""
        with self.cond:
            self.current_tick = tick
            self.tick_commands = {}
            self.running = True

    def await_anyone_alive(self, timeout_s: float, stop: threading.Event) -> bool | None:
        """Wait up to ``timeout_s`` for an agent to hold its token: whether one does,
        None when ``stop`` was set first."""
        with self.cond:
            if not self._wait(lambda: bool(self.alive), time.monotonic() + timeout_s, stop):
                return None
            return bool(self.alive)

    def collect(self, timeout_s: float, stop: threading.Event) -> list[WheelCommand | None] | None:
        """Commands of the current tick once every live agent answered or time is up.

        None when ``stop`` was set meanwhile.
        """
        deadline = time.monotonic() + timeout_s
        with self.cond:
            if not self._wait(lambda: self.alive <= self.tick_commands.keys(), deadline, stop):
                return None
            commands = dict(self.tick_commands)
        return [commands.get(i) for i in range(self.count)]

    def await_statuses(
        self, answered: list[set[int]], grace_s: float, stop: threading.Event
    ) -> dict[tuple[int, int], VelocityRow]:
        """Give in-flight AgentStatus messages of answered ticks ``grace_s`` to arrive.

        Args:
            answered: Per tick, the robots whose command arrived.

        Returns:
            The velocities of every status received, by (robot index, tick).
        """
        wanted = {(i, step) for step, robots in enumerate(answered) for i in robots}
        deadline = time.monotonic() + grace_s
        with self.cond:
            self._wait(lambda: wanted <= self.statuses.keys(), deadline, stop)
            return dict(self.statuses)

    def held_commands(
        self, fresh_after: float
    ) -> tuple[list[WheelCommand | None], list[AgentStatus | None], int, bool]:
        """Realtime: each robot's latest command and status.

        A robot whose agent went away brakes (command None); so does one whose latest
        command arrived before ``fresh_after`` (monotonic clock: the driver-side
        watchdog). Returns (commands, statuses, robots braked by the watchdog, whether
        any agent is alive).
        """
        with self.cond:
            anyone = bool(self.alive)
            commands = [
                self.latest_command.get(i) if i in self.alive else None for i in range(self.count)
            ]
            watchdog_stops = 0
            for i in range(self.count):
                if (
                    commands[i] is not None
                    and self.latest_received_s.get(i, -math.inf) < fresh_after
                ):
                    commands[i] = None
                    watchdog_stops += 1
            statuses = [self.latest_status.get(i) for i in range(self.count)]
        return commands, statuses, watchdog_stops, anyone

    def take_goal_updates(self) -> list[tuple[int, tuple[float, float], int]]:
        """The goal changes reported since the last call: (robot index, goal, tick)."""
        with self.cond:
            updates, self.goal_updates = self.goal_updates, []
        return updates

    def reported_since(self, tick: int) -> bool:
        """Whether every live agent has reported a status of ``tick`` or later (so the
        goals it reported are the ones it followed then)."""
        with self.cond:
            return all(self.status_ticks.get(i, -1) >= tick for i in self.alive)

    def await_reports(self, tick: int, timeout_s: float, stop: threading.Event) -> bool:
        """Lockstep: wait up to ``timeout_s`` until :meth:`reported_since` ``tick``."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            self._wait(
                lambda: all(self.status_ticks.get(i, -1) >= tick for i in self.alive),
                deadline,
                stop,
            )
        return self.reported_since(tick)

    def take_arrivals(self) -> dict[int, list[tuple[float, WheelCommand]]]:
        """Realtime: the commands that arrived since the last call, by robot, each with
        its arrival time (``time.monotonic()``), oldest first."""
        with self.cond:
            arrivals, self.arrivals = self.arrivals, {}
        return arrivals

    def latency_and_errors(self) -> tuple[list[float], int]:
        """(every pose-to-command latency measured, payloads rejected so far)."""
        with self.cond:
            return list(self.latencies), self.receiver.dropped


def held_segments(
    in_force: WheelCommand | None,
    arrivals: list[tuple[float, WheelCommand]],
    begin_s: float,
    end_s: float,
    dt_s: float,
    expires_at: Callable[[WheelCommand], float] | None = None,
) -> list[Segment]:
    """One robot's step from ``begin_s`` to ``end_s`` (monotonic clock) as stretches of
    the command in force: ``in_force`` until the first arrival, each arrival from its
    arrival time on, as a real robot's wheels act on a command as soon as it comes. With
    ``expires_at`` (a command's deadline on the same clock, ``inf`` for none), a command
    acts only until then and the robot brakes after (``None`` stretches). The wall-clock
    stretches are scaled to the step's simulated ``dt_s``."""
    span = end_s - begin_s
    if span <= 0:
        current: WheelCommand | None = in_force if not arrivals else arrivals[-1][1]
        return [(dt_s, current)]
    moments: list[tuple[float, WheelCommand | None]] = [(begin_s, in_force)]
    for arrived_s, arrived in arrivals:
        moments.append((min(max(arrived_s, moments[-1][0]), end_s), arrived))
    segments: list[Segment] = []
    for k, (start, held) in enumerate(moments):
        stop = moments[k + 1][0] if k + 1 < len(moments) else end_s
        if stop <= start:
            continue
        cut = stop
        if held is not None and expires_at is not None:
            cut = min(max(expires_at(held), start), stop)
        if cut > start:
            segments.append((dt_s * (cut - start) / span, held))
        if stop > cut:
            segments.append((dt_s * (stop - cut) / span, None))
    return segments
