"""The simulator process of a multi-process swarm: owns the world, plays the mocap rig.

One :class:`SimulatorProcess` holds every robot's state, publishes the poses over Zenoh
and integrates the wheel commands the agents (one process per robot) send back. Two
clocks:

``lockstep``
    Tick k: publish one :class:`~cbfswarm.wire.SimTick` with all poses (and each
    :class:`~cbfswarm.wire.Pose` on its own key, for outside tools), wait until every
    live agent has answered with a :class:`~cbfswarm.wire.WheelCommand` of tick k (or
    ``tick_timeout_s`` passed: a missing command brakes the robot, zero velocity), then
    integrate one step exactly like :func:`cbfswarm.sim.runner.simulate`. With agents that
    compute the same commands, the trajectory is bitwise the in-process one.
``realtime``
    Wall-clock steps of ``dt_s``: at each tick integrate the latest command of each robot
    (held), then publish the new poses. Measures pose-to-command latency, ticks whose
    command was computed from a stale pose, and late ticks.

Startup handshake (both clocks): until every robot of the scenario has a liveliness token
on its ``alive`` key and has published an :class:`~cbfswarm.wire.AgentStatus` with a
goal, the initial poses are published every 0.1 s (``tick`` nil), so agents can see their
own pose and report their goal. The handshake also proves that Zenoh delivers in both
directions, so tick 0 is not lost.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm.errors import DecodeError, InvalidParameterError
from cbfswarm.sim.runner import SimConfig, all_reached
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.sim.world import integrate_single_integrator, integrate_unicycle
from cbfswarm.wire import (
    ALIVE_TOPIC,
    DEFAULT_SWARM,
    AgentStatus,
    Pose,
    SimTick,
    WheelCommand,
    alive_key,
    parse_robot_key,
    pose_key,
    sim_cell_key,
    sim_tick_key,
    status_key,
    validate_id,
    wheels_key,
)
from cbfswarm.wire.cells import cells_covering
from cbfswarm.wire.faults import FaultConfig, FaultInjector

__all__ = [
    "SimulatorOptions",
    "SimulatorProcess",
    "SimulatorReport",
]

FloatArray = NDArray[np.float64]
Clock = Literal["lockstep", "realtime"]

log = logging.getLogger(__name__)

STARTUP_POSE_PERIOD_S = 0.1
"""Period of the initial-pose publication while waiting for the agents (s)."""

STATUS_GRACE_S = 0.3
"""After the last tick, how long to wait for AgentStatus messages still in flight (s)."""

_STOP_POLL_S = 0.05  # how often a blocking wait looks at the stop event (s)

POSE_FRAME = "world"
POSE_SOURCE = "sim"


@dataclass(frozen=True)
class SimulatorOptions:
    """How the simulator process runs (the scenario and SimConfig are separate).

    Attributes:
        swarm: Swarm id (the ``<swarm>`` of every key).
        clock: ``realtime`` (wall-clock period ``dt_s``) or ``lockstep`` (wait for
            every agent at each tick).
        tick_timeout_s: Lockstep: how long to wait for the commands of one tick (s).
        start_timeout_s: How long to wait for all agents before tick 0 (s).
        out_dir: Where ``trajectory.npz`` and ``sim_report.json`` go; ``None`` writes
            nothing.
        wheel_timeout_s: Realtime: a robot whose latest wheel command arrived longer ago
            than this stops, like a Duckiebot's own safety stop about 1 s after its last
            command (s).
        faults: Faults injected into what the simulator publishes (poses, frames,
            ticks), for testing; ``None`` for none.
        cell_size_m: Also publish one frame per grid cell of this size at every tick
            (agents with ``--pose-source cells`` hear only their own cell's, see
            :mod:`cbfswarm.wire.cells`); ``None`` for none (m).
    """

    swarm: str = DEFAULT_SWARM
    clock: Clock = "realtime"
    tick_timeout_s: float = 2.0
    start_timeout_s: float = 60.0
    out_dir: Path | None = None
    wheel_timeout_s: float = 1.0
    faults: FaultConfig | None = None
    cell_size_m: float | None = None

    def __post_init__(self) -> None:
        validate_id("swarm", self.swarm)
        if self.clock not in ("lockstep", "realtime"):
            raise InvalidParameterError(
                "clock", self.clock, "must be one of ('lockstep', 'realtime')"
            )
        for name in ("tick_timeout_s", "start_timeout_s", "wheel_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InvalidParameterError(name, value, "must be a number")
            if not (math.isfinite(value) and value > 0):
                raise InvalidParameterError(name, value, "must be finite and > 0")


@dataclass(frozen=True)
class SimulatorReport:
    """What a simulator run achieved. Times in s.

    Attributes:
        ticks: Steps integrated (the trajectory's T).
        timeouts: Lockstep: robot-ticks whose command did not arrive in time (the robot
            braked); 0 in realtime.
        missed_ticks: Realtime: robot-ticks whose applied command was computed from a
            pose older than the previous tick's, or that had no command at all; 0 in
            lockstep.
        tick_rate_hz: Achieved ticks per wall-clock second (tick 0 to the last step).
        overruns: Realtime: ticks that started more than half a period late.
        latency_median_s, latency_p99_s: Pose publication to reception of the command
            computed from it (receive time - ``WheelCommand.pose_stamp_s``, wall clock),
            over every command that carried a ``pose_stamp_s``; ``None`` without any.
        reached_all: Whether every robot got within the goal tolerance.
        reach_time_s: Simulated time when they all were (``None`` if never).
        wall_time_s: Duration of :meth:`SimulatorProcess.run`, startup included.
        decode_errors: Incoming payloads rejected (malformed, robot id not matching the
            key, single-integrator command without ``vx``/``vy``).
        started: Whether every agent showed up and tick 0 ran.
        end_reason: ``reached``, ``max_steps``, ``stopped`` (stop event), ``agents_lost``
            (every liveliness token disappeared) or ``start_timeout``.
        watchdog_stops: Realtime: robot-ticks braked because the robot's latest command
            was older than ``wheel_timeout_s`` (the driver-side watchdog).
        faults: Fault-injection counters (offered, dropped, delayed, reordered, failed)
            when faults were injected, else ``None``.
    """

    ticks: int
    timeouts: int
    missed_ticks: int
    tick_rate_hz: float
    overruns: int
    latency_median_s: float | None
    latency_p99_s: float | None
    reached_all: bool
    reach_time_s: float | None
    wall_time_s: float
    decode_errors: int
    started: bool
    end_reason: str
    watchdog_stops: int = 0
    faults: dict[str, int] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (non-finite floats become None)."""
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in asdict(self).items()
        }


class _Inbox:
    """State shared by the Zenoh callbacks and the simulation loop (under ``cond``).

    Callbacks only decode and store; the loop does all the work.
    """

    def __init__(self, robot_ids: tuple[str, ...], *, planar: bool) -> None:
        self.cond = threading.Condition()
        self.index = {robot: i for i, robot in enumerate(robot_ids)}
        self.planar = planar
        self.alive: set[int] = set()
        self.has_goal: set[int] = set()
        self.decode_errors = 0
        self.running = False  # tick 0 published: measure latencies, keep statuses
        self.current_tick = -1  # last tick published (lockstep collects its commands)
        self.tick_commands: dict[int, WheelCommand] = {}
        self.latest_command: dict[int, WheelCommand] = {}
        self.latest_received_s: dict[int, float] = {}  # time.monotonic() of arrival
        self.latest_status: dict[int, AgentStatus] = {}
        self.statuses: dict[tuple[int, int], tuple[float, float, float, float]] = {}
        self.latencies: list[float] = []

    def _robot_index(self, sample: zenoh.Sample, topic: str) -> tuple[str, int | None]:
        """(robot, index or None for a robot outside the scenario); raises DecodeError."""
        key = parse_robot_key(str(sample.key_expr))
        if key.topic != topic:
            raise DecodeError("key", f"unexpected topic {key.topic!r}")
        return key.robot, self.index.get(key.robot)

    def _count_error(self, error: DecodeError, sample: zenoh.Sample) -> None:
        with self.cond:
            self.decode_errors += 1
        log.debug("dropping payload on %s: %s", sample.key_expr, error)

    def on_wheels(self, sample: zenoh.Sample) -> None:
        received_s = time.time()
        try:
            robot, index = self._robot_index(sample, "wheels")
            command = WheelCommand.decode(sample.payload.to_bytes())
            if command.robot != robot:
                raise DecodeError("wheels", f"robot {command.robot!r} does not match the key")
            if self.planar and (command.vx_mps is None or command.vy_mps is None):
                raise DecodeError("wheels", "single-integrator robot: vx/vy must be set")
        except DecodeError as error:
            self._count_error(error, sample)
            return
        if index is None:
            return
        with self.cond:
            if self.running and command.pose_stamp_s is not None:
                self.latencies.append(received_s - command.pose_stamp_s)
            self.latest_command[index] = command
            self.latest_received_s[index] = time.monotonic()
            if command.tick is not None and command.tick == self.current_tick:
                self.tick_commands[index] = command
                self.cond.notify_all()

    def on_status(self, sample: zenoh.Sample) -> None:
        try:
            robot, index = self._robot_index(sample, "status")
            status = AgentStatus.decode(sample.payload.to_bytes())
            if status.robot != robot:
                raise DecodeError("status", f"robot {status.robot!r} does not match the key")
        except DecodeError as error:
            self._count_error(error, sample)
            return
        if index is None:
            return
        with self.cond:
            if status.goal_x_m is not None and index not in self.has_goal:
                self.has_goal.add(index)
                self.cond.notify_all()
            if self.running:
                self.latest_status[index] = status
            # A status of tick k counts only once SimTick k is out (not a startup one).
            if status.tick <= self.current_tick:
                self.statuses[(index, status.tick)] = (
                    status.desired_vx_mps,
                    status.desired_vy_mps,
                    status.safe_vx_mps,
                    status.safe_vy_mps,
                )
                self.cond.notify_all()

    def on_alive(self, sample: zenoh.Sample) -> None:
        try:
            _, index = self._robot_index(sample, ALIVE_TOPIC)
        except DecodeError as error:
            self._count_error(error, sample)
            return
        if index is None:
            return
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(index)
            else:
                self.alive.discard(index)
            self.cond.notify_all()


@dataclass
class _Recorder:
    """Per-step logs, shaped like :func:`cbfswarm.sim.runner.simulate`'s."""

    positions: list[FloatArray]
    headings: list[FloatArray]
    desired: list[FloatArray]
    safe: list[FloatArray]


class SimulatorProcess:
    """The world of a multi-process swarm, stepped over Zenoh (see the module doc).

    Args:
        scenario: Starts and goals; its robot ids are the agents waited for.
        config: Dynamics, dt, stopping rule (``max_steps``, ``stop_when_reached``,
            ``goal_tolerance_m``); the filter settings are the agents' business.
        options: Swarm, clock, timeouts, output directory.
        session: An open Zenoh session; the caller owns it (it is not closed here).
    """

    def __init__(
        self,
        scenario: Scenario,
        config: SimConfig,
        options: SimulatorOptions,
        session: zenoh.Session,
    ) -> None:
        self.scenario = scenario
        self.config = config
        self.options = options
        self.session = session
        swarm = options.swarm
        # Key builders validate the ids (raise InvalidParameterError for a bad one).
        self._pose_keys = [pose_key(swarm, robot) for robot in scenario.robot_ids]
        for robot in scenario.robot_ids:
            wheels_key(swarm, robot)
        self._tick_key = sim_tick_key(swarm)
        self._faults = FaultInjector(options.faults) if options.faults is not None else None
        self._watchdog_stops = 0

    def _put(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        """Publish, through the fault injector when there is one."""
        if self._faults is None:
            publisher.put(payload)
        else:
            self._faults.put(lambda: publisher.put(payload))

    def _put_key(self, key: str, payload: bytes) -> None:
        """Put on a key without a declared publisher (cells come and go)."""

        def send() -> None:
            self.session.put(key, payload, express=True)

        if self._faults is None:
            send()
        else:
            self._faults.put(send)

    # ----------------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> SimulatorReport:
        """Wait for the agents, run the ticks, write the outputs; blocks until done.

        Returns early (outputs still written) when ``stop`` is set.
        """
        stop = stop if stop is not None else threading.Event()
        started_at = time.monotonic()
        swarm = self.options.swarm
        inbox = _Inbox(self.scenario.robot_ids, planar=self.config.dynamics == "single")
        subscribers: list[Any] = []
        publishers: list[zenoh.Publisher] = []
        try:
            subscribers.append(
                self.session.declare_subscriber(wheels_key(swarm, "*"), inbox.on_wheels)
            )
            subscribers.append(
                self.session.declare_subscriber(status_key(swarm, "*"), inbox.on_status)
            )
            subscribers.append(
                self.session.liveliness().declare_subscriber(
                    alive_key(swarm, "*"), inbox.on_alive, history=True
                )
            )
            # Lockstep cannot afford a lost tick: block rather than drop when the queue
            # is full (Zenoh's default for put is to drop).
            publishers.append(
                self.session.declare_publisher(
                    self._tick_key,
                    express=True,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            )
            publishers.extend(
                self.session.declare_publisher(key, express=True) for key in self._pose_keys
            )
            return self._run(inbox, publishers[0], publishers[1:], stop, started_at)
        finally:
            if self._faults is not None:
                self._faults.close()
            for entity in (*subscribers, *publishers):
                try:
                    entity.undeclare()
                except Exception as error:  # closing must not hide the real outcome
                    log.warning("undeclare failed: %s", error)

    def _run(
        self,
        inbox: _Inbox,
        tick_publisher: zenoh.Publisher,
        pose_publishers: list[zenoh.Publisher],
        stop: threading.Event,
        started_at: float,
    ) -> SimulatorReport:
        self._tick_publisher = tick_publisher
        self._pose_publishers = pose_publishers
        positions = self.scenario.start_positions.astype(np.float64).copy()
        headings = self.scenario.start_headings.astype(np.float64).copy()
        end = self._await_agents(inbox, positions, headings, stop)
        if end is not None:
            report = self._report(inbox, 0, 0, 0, 0, 0.0, None, started_at, False, end)
            self._write(None, report)
            return report
        if self.options.clock == "lockstep":
            return self._run_lockstep(inbox, positions, headings, stop, started_at)
        return self._run_realtime(inbox, positions, headings, stop, started_at)

    # ----------------------------------------------------------------------------------

    def _await_agents(
        self, inbox: _Inbox, positions: FloatArray, headings: FloatArray, stop: threading.Event
    ) -> str | None:
        """Publish the initial poses until every agent is alive with a goal.

        Returns None when all are there, else the end reason.
        """
        count = self.scenario.count
        deadline = time.monotonic() + self.options.start_timeout_s
        while True:
            with inbox.cond:
                missing = [
                    self.scenario.robot_ids[i]
                    for i in range(count)
                    if i not in inbox.alive or i not in inbox.has_goal
                ]
            if not missing:
                log.info("all %d agents ready", count)
                return None
            if time.monotonic() >= deadline:
                log.error(
                    "agents never showed up within %.1f s: %s",
                    self.options.start_timeout_s,
                    ", ".join(missing),
                )
                return "start_timeout"
            self._publish_poses(positions, headings, None, time.time())
            if stop.wait(STARTUP_POSE_PERIOD_S):
                return "stopped"

    def _poses(
        self, positions: FloatArray, headings: FloatArray, tick: int | None, stamp_s: float
    ) -> list[Pose]:
        return [
            Pose(
                robot,
                stamp_s,
                POSE_FRAME,
                float(positions[i, 0]),
                float(positions[i, 1]),
                float(headings[i]),
                POSE_SOURCE,
                tick,
            )
            for i, robot in enumerate(self.scenario.robot_ids)
        ]

    def _publish_poses(
        self, positions: FloatArray, headings: FloatArray, tick: int | None, stamp_s: float
    ) -> None:
        for publisher, pose in zip(
            self._pose_publishers, self._poses(positions, headings, tick, stamp_s), strict=True
        ):
            self._put(publisher, pose.encode())

    def _publish_tick(
        self, inbox: _Inbox, tick: int, positions: FloatArray, headings: FloatArray
    ) -> float:
        """Open tick ``tick`` for commands, publish SimTick and poses; returns the stamp."""
        with inbox.cond:
            inbox.current_tick = tick
            inbox.tick_commands = {}
            inbox.running = True
        stamp_s = time.time()
        poses = self._poses(positions, headings, tick, stamp_s)
        message = SimTick(tick, tick * self.config.dt_s, stamp_s, tuple(poses))
        self._put(self._tick_publisher, message.encode())
        if self.options.cell_size_m is not None:
            self._publish_cells(tick, poses, positions, stamp_s)
        for publisher, pose in zip(self._pose_publishers, poses, strict=True):
            self._put(publisher, pose.encode())
        return stamp_s

    def _publish_cells(
        self, tick: int, poses: list[Pose], positions: FloatArray, stamp_s: float
    ) -> None:
        assert self.options.cell_size_m is not None
        sim_time_s = tick * self.config.dt_s
        for (cell_x, cell_y), members in cells_covering(
            positions, self.options.cell_size_m
        ).items():
            frame = SimTick(tick, sim_time_s, stamp_s, tuple(poses[i] for i in members))
            key = sim_cell_key(self.options.swarm, self.options.cell_size_m, cell_x, cell_y)
            payload = frame.encode()
            # A cell nobody is in has no subscriber: Zenoh sends nothing for it.
            self._put_key(key, payload)

    def _integrate(
        self,
        positions: FloatArray,
        headings: FloatArray,
        commands: list[WheelCommand | None],
    ) -> tuple[FloatArray, FloatArray]:
        """One step with the given commands (None = brake), as ``simulate()`` does."""
        count = self.scenario.count
        dt = self.config.dt_s
        if self.config.dynamics == "single":
            velocities = np.zeros((count, 2), dtype=np.float64)
            for i, command in enumerate(commands):
                if command is not None and command.vx_mps is not None:
                    velocities[i, 0] = command.vx_mps
                    velocities[i, 1] = command.vy_mps
            return integrate_single_integrator(positions, velocities, dt), headings
        v = np.zeros(count, dtype=np.float64)
        omega = np.zeros(count, dtype=np.float64)
        for i, command in enumerate(commands):
            if command is not None:
                v[i] = command.v_mps
                omega[i] = command.omega_radps
        return integrate_unicycle(positions, headings, v, omega, dt)

    # ----------------------------------------------------------------------------------

    def _run_lockstep(
        self,
        inbox: _Inbox,
        positions: FloatArray,
        headings: FloatArray,
        stop: threading.Event,
        started_at: float,
    ) -> SimulatorReport:
        config = self.config
        count = self.scenario.count
        goals = self.scenario.goals.astype(np.float64)
        record = _Recorder([positions.copy()], [headings.copy()], [], [])
        answered: list[set[int]] = []  # per tick: robots whose command arrived
        timeouts = 0
        reach_step: int | None = 0 if all_reached(positions, goals, config) else None
        end = "max_steps"
        loop_start = time.monotonic()
        for step in range(config.max_steps):
            if reach_step is not None and config.stop_when_reached:
                end = "reached"
                break
            with inbox.cond:
                anyone_alive = bool(inbox.alive)
            if not anyone_alive:
                end = "agents_lost"
                break
            self._publish_tick(inbox, step, positions, headings)
            commands = self._collect(inbox, stop)
            if commands is None:
                end = "stopped"
                break
            silent = [self.scenario.robot_ids[i] for i, c in enumerate(commands) if c is None]
            if silent:
                timeouts += len(silent)
                with inbox.cond:
                    late = [r for r in silent if inbox.index[r] in inbox.alive]
                if late:  # gone agents are not worth a warning at every tick
                    log.warning("tick %d: no command from %s in time", step, ", ".join(late))
            answered.append({i for i, command in enumerate(commands) if command is not None})
            positions, headings = self._integrate(positions, headings, commands)
            record.positions.append(positions.copy())
            record.headings.append(headings.copy())
            if reach_step is None and all_reached(positions, goals, config):
                reach_step = step + 1
        steps = len(answered)
        loop_time = time.monotonic() - loop_start
        # Final state for outside tools (poses only: a SimTick would ask for commands).
        self._publish_poses(positions, headings, steps, time.time())
        self._await_statuses(inbox, answered, stop)
        with inbox.cond:
            statuses = dict(inbox.statuses)
        nan4 = (math.nan,) * 4
        for step in range(steps):
            rows = np.array([statuses.get((i, step), nan4) for i in range(count)])
            record.desired.append(rows[:, :2].copy())
            record.safe.append(rows[:, 2:].copy())
        report = self._report(
            inbox,
            steps,
            timeouts,
            0,
            0,
            steps / loop_time if steps and loop_time > 0 else 0.0,
            reach_step,
            started_at,
            True,
            end,
        )
        self._write(self._trajectory(record), report)
        return report

    def _collect(self, inbox: _Inbox, stop: threading.Event) -> list[WheelCommand | None] | None:
        """Commands of the current tick once every live agent answered or time is up.

        None when ``stop`` was set meanwhile.
        """
        deadline = time.monotonic() + self.options.tick_timeout_s
        with inbox.cond:
            while True:
                if stop.is_set():
                    return None
                if inbox.alive <= inbox.tick_commands.keys():
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                inbox.cond.wait(min(remaining, _STOP_POLL_S))
            commands = dict(inbox.tick_commands)
        return [commands.get(i) for i in range(self.scenario.count)]

    def _await_statuses(
        self, inbox: _Inbox, answered: list[set[int]], stop: threading.Event
    ) -> None:
        """Give in-flight AgentStatus messages of answered ticks a moment to arrive."""
        wanted = {(i, step) for step, robots in enumerate(answered) for i in robots}
        deadline = time.monotonic() + STATUS_GRACE_S
        with inbox.cond:
            while not wanted <= inbox.statuses.keys() and not stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                inbox.cond.wait(min(remaining, _STOP_POLL_S))

    # ----------------------------------------------------------------------------------

    def _run_realtime(
        self,
        inbox: _Inbox,
        positions: FloatArray,
        headings: FloatArray,
        stop: threading.Event,
        started_at: float,
    ) -> SimulatorReport:
        config = self.config
        dt = config.dt_s
        count = self.scenario.count
        goals = self.scenario.goals.astype(np.float64)
        record = _Recorder([positions.copy()], [headings.copy()], [], [])
        missed = 0
        overruns = 0
        reach_step: int | None = 0 if all_reached(positions, goals, config) else None
        end = "max_steps"
        loop_start = anchor = time.monotonic()
        last_step_at = loop_start
        stamp_s = self._publish_tick(inbox, 0, positions, headings)
        steps = 0
        while True:
            if reach_step is not None and config.stop_when_reached:
                end = "reached"
                break
            if steps >= config.max_steps:
                end = "max_steps"
                break
            target = anchor + (steps + 1) * dt  # drift-free schedule
            if stop.wait(max(0.0, target - time.monotonic())):
                end = "stopped"
                break
            now = time.monotonic()
            late = now - target
            if late > 0.5 * dt:
                overruns += 1
            if late > dt:
                # A whole period lost (stall): shift the schedule instead of firing a
                # burst of back-to-back ticks no agent could follow.
                anchor += late
            with inbox.cond:
                if not inbox.alive:
                    end = "agents_lost"
                    break
                # A robot whose agent went away brakes; so does one whose latest
                # command is too old (the driver-side watchdog).
                fresh_after = now - self.options.wheel_timeout_s
                commands = [
                    inbox.latest_command.get(i) if i in inbox.alive else None for i in range(count)
                ]
                for i in range(count):
                    if (
                        commands[i] is not None
                        and inbox.latest_received_s.get(i, -math.inf) < fresh_after
                    ):
                        commands[i] = None
                        self._watchdog_stops += 1
                statuses = [inbox.latest_status.get(i) for i in range(count)]
            for command in commands:
                if (
                    command is None
                    or command.pose_stamp_s is None
                    or command.pose_stamp_s < stamp_s
                ):
                    missed += 1
            positions, headings = self._integrate(positions, headings, commands)
            steps += 1
            last_step_at = now
            record.positions.append(positions.copy())
            record.headings.append(headings.copy())
            record.desired.append(
                np.array(
                    [
                        (math.nan, math.nan) if s is None else (s.desired_vx_mps, s.desired_vy_mps)
                        for s in statuses
                    ],
                    dtype=np.float64,
                )
            )
            record.safe.append(
                np.array(
                    [
                        (math.nan, math.nan) if s is None else (s.safe_vx_mps, s.safe_vy_mps)
                        for s in statuses
                    ],
                    dtype=np.float64,
                )
            )
            if reach_step is None and all_reached(positions, goals, config):
                reach_step = steps
            stamp_s = self._publish_tick(inbox, steps, positions, headings)
        elapsed = last_step_at - loop_start
        report = self._report(
            inbox,
            steps,
            0,
            missed,
            overruns,
            steps / elapsed if steps and elapsed > 0 else 0.0,
            reach_step,
            started_at,
            True,
            end,
        )
        self._write(self._trajectory(record), report)
        return report

    # ----------------------------------------------------------------------------------

    def _trajectory(self, record: _Recorder) -> Trajectory:
        steps = len(record.desired)
        count = self.scenario.count
        return Trajectory(
            times_s=self.config.dt_s * np.arange(steps + 1, dtype=np.float64),
            positions=np.array(record.positions),
            headings_rad=np.array(record.headings),
            desired=np.array(record.desired, dtype=np.float64).reshape(steps, count, 2),
            safe=np.array(record.safe, dtype=np.float64).reshape(steps, count, 2),
            goals=self.scenario.goals.astype(np.float64).copy(),
            robot_ids=self.scenario.robot_ids,
            safety_distance_m=self.config.safety_distance_m,
            config={
                "scenario": self.scenario.name,
                **asdict(self.config),
                "clock": self.options.clock,
                "swarm": self.options.swarm,
            },
        )

    def _report(
        self,
        inbox: _Inbox,
        ticks: int,
        timeouts: int,
        missed: int,
        overruns: int,
        rate_hz: float,
        reach_step: int | None,
        started_at: float,
        started: bool,
        end: str,
    ) -> SimulatorReport:
        with inbox.cond:
            latencies = np.array(inbox.latencies, dtype=np.float64)
            decode_errors = inbox.decode_errors
        return SimulatorReport(
            ticks=ticks,
            timeouts=timeouts,
            missed_ticks=missed,
            tick_rate_hz=float(rate_hz),
            overruns=overruns,
            latency_median_s=float(np.median(latencies)) if latencies.size else None,
            latency_p99_s=float(np.percentile(latencies, 99)) if latencies.size else None,
            reached_all=started and reach_step is not None,
            reach_time_s=reach_step * self.config.dt_s
            if started and reach_step is not None
            else None,
            wall_time_s=time.monotonic() - started_at,
            decode_errors=decode_errors,
            started=started,
            end_reason=end,
            watchdog_stops=self._watchdog_stops,
            faults=None if self._faults is None else asdict(self._faults.stats),
        )

    def _write(self, trajectory: Trajectory | None, report: SimulatorReport) -> None:
        out = self.options.out_dir
        if out is None:
            return
        out.mkdir(parents=True, exist_ok=True)
        if trajectory is not None:
            trajectory.save(out / "trajectory.npz")
        (out / "sim_report.json").write_text(
            json.dumps(report.to_dict(), indent=2) + "\n", encoding="utf-8"
        )
