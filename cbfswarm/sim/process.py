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
    Wall-clock steps of ``dt_s``: at each tick integrate the wall-clock time since the
    previous one, in which each robot's command acted from the moment it arrived (as on
    real wheels; the previous command until then), then publish the new poses (the
    trajectory records the wall-clock times). Measures pose-to-command
    latency, ticks whose command was computed from a stale pose, and late ticks.

Startup handshake (both clocks): until every robot of the scenario has a liveliness token
on its ``alive`` key and has published an :class:`~cbfswarm.wire.AgentStatus` with a
goal, the initial poses are published every 0.1 s (``tick`` nil), so agents can see their
own pose and report their goal. The handshake also proves that Zenoh delivers in both
directions, so tick 0 is not lost. Then the simulator declares the liveliness token
``cbfswarm/<swarm>/sim/ready`` (the swarm is running: goals sent now reach every agent)
and keeps it until the run ends.

Goals are the agents' own: each status carries the robot's current goal, and a goal
changed live (``cbfswarm goto``, any issuer) replaces the scenario's for the rest of the
run. The run ends when every robot is at its *current* goal (as its agent reported it
after reaching it), is recorded with every goal change, and runs on without end with
``hold``. Wheel commands beyond the robots' limits are cut to them, as a motor driver
saturates, and counted.

What the agents send is stored by :class:`cbfswarm.sim.inbox.Inbox` (the Zenoh
callbacks' state) and applied to the world by :mod:`cbfswarm.sim.wheels`; what the run
integrates is kept by :class:`cbfswarm.sim.recorder.Recorder`; what it publishes goes out
through :class:`cbfswarm.sim.publisher.StatePublisher`. This module runs the ticks.
"""

from __future__ import annotations

import itertools
import json
import logging
import threading
import time
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm.sim.inbox import NAN_VELOCITIES, Inbox, status_velocities
from cbfswarm.sim.options import SimulatorOptions, SimulatorReport
from cbfswarm.sim.publisher import StatePublisher
from cbfswarm.sim.recorder import Recorder
from cbfswarm.sim.runner import SimConfig
from cbfswarm.sim.saturation import WheelLimits
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.sim.wheels import deadlines, integrate_commands, integrate_held
from cbfswarm.wire import (
    WheelCommand,
    alive_key,
    sim_ready_key,
    status_key,
    wheels_key,
)

__all__ = ["SimulatorOptions", "SimulatorProcess", "SimulatorReport"]

FloatArray = NDArray[np.float64]

log = logging.getLogger(__name__)

STARTUP_POSE_PERIOD_S = 0.1
"""Period of the initial-pose publication while waiting for the agents (s)."""

STATUS_GRACE_S = 0.3
"""After the last tick, how long to wait for AgentStatus messages still in flight (s)."""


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
        self._publisher = StatePublisher(
            session,
            swarm,
            scenario.robot_ids,
            config.dt_s,
            options.cell_size_m,
            options.faults,
            lockstep=options.clock == "lockstep",
        )
        # Key builders validate the ids (raise InvalidParameterError for a bad one).
        for robot in scenario.robot_ids:
            wheels_key(swarm, robot)
        self._watchdog_stops = 0
        self._expired_stops = 0
        self._limits = WheelLimits.from_config(config)
        self._goal_changes = 0

    # ----------------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> SimulatorReport:
        """Wait for the agents, run the ticks, write the outputs; blocks until done.

        Returns early (outputs still written) when ``stop`` is set.
        """
        stop = stop if stop is not None else threading.Event()
        started_at = time.monotonic()
        swarm = self.options.swarm
        inbox = Inbox(
            self.scenario.robot_ids, planar=self.config.dynamics == "single", limits=self._limits
        )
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
            self._publisher.declare(publishers)
            return self._run(inbox, stop, started_at)
        finally:
            self._publisher.close()
            for entity in (*subscribers, *publishers):
                try:
                    entity.undeclare()
                except Exception as error:  # closing must not hide the real outcome
                    log.warning("undeclare failed: %s", error)

    def _run(self, inbox: Inbox, stop: threading.Event, started_at: float) -> SimulatorReport:
        positions = self.scenario.start_positions.astype(np.float64).copy()
        headings = self.scenario.start_headings.astype(np.float64).copy()
        end = self._await_agents(inbox, positions, headings, stop)
        if end is not None:
            report = self._report(inbox, 0, 0, 0, 0, 0.0, None, started_at, False, end)
            self._write(None, report)
            return report
        # Every agent is alive, subscribed and has a goal: the swarm is running.
        ready = self.session.liveliness().declare_token(sim_ready_key(self.options.swarm))
        try:
            if self.options.clock == "lockstep":
                return self._run_lockstep(inbox, positions, headings, stop, started_at)
            return self._run_realtime(inbox, positions, headings, stop, started_at)
        finally:
            try:
                ready.undeclare()
            except Exception as error:  # closing must not hide the real outcome
                log.warning("undeclare failed: %s", error)

    def _follow_goals(self, inbox: Inbox, record: Recorder) -> None:
        """Take the goal changes the agents reported into the record."""
        dt = self.config.dt_s
        for index, goal, tick in inbox.take_goal_updates():
            if record.set_goal(index, goal, max(0, min(tick, record.steps)) * dt):
                self._goal_changes += 1
                log.info(
                    "%s follows a new goal (%.3f, %.3f) from tick %d",
                    self.scenario.robot_ids[index],
                    goal[0],
                    goal[1],
                    tick,
                )

    def _done(self, inbox: Inbox, record: Recorder, stop: threading.Event) -> bool:
        """Every robot is at its current goal, as its agent reported after the state in
        which they all were there (so a goal changed meanwhile is not missed); never
        with ``hold``."""
        self._follow_goals(inbox, record)
        if self.options.hold or not record.finished():
            return False
        assert record.reach_step is not None
        if self.options.clock == "lockstep":
            # The statuses of the last tick follow its commands by a moment.
            inbox.await_reports(record.steps - 1, STATUS_GRACE_S, stop)
        elif not inbox.reported_since(record.reach_step):
            return False
        self._follow_goals(inbox, record)
        return record.finished()

    # ----------------------------------------------------------------------------------

    def _await_agents(
        self, inbox: Inbox, positions: FloatArray, headings: FloatArray, stop: threading.Event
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
            self._publisher.publish_poses(positions, headings, None, time.time())
            if stop.wait(STARTUP_POSE_PERIOD_S):
                return "stopped"

    def _publish_tick(
        self,
        inbox: Inbox,
        tick: int,
        positions: FloatArray,
        headings: FloatArray,
        measured_s: float | None = None,
    ) -> float:
        """Open tick ``tick`` for commands, publish SimTick and poses stamped
        ``measured_s`` (wall clock; default now: the instant the state is of); returns
        the stamp."""
        inbox.open_tick(tick)
        stamp_s = time.time() if measured_s is None else measured_s
        self._publisher.publish_tick(tick, positions, headings, stamp_s)
        return stamp_s

    # ----------------------------------------------------------------------------------

    def _run_lockstep(
        self,
        inbox: Inbox,
        positions: FloatArray,
        headings: FloatArray,
        stop: threading.Event,
        started_at: float,
    ) -> SimulatorReport:
        record = Recorder(self.scenario, self.config, positions, headings)
        answered: list[set[int]] = []  # per tick: robots whose command arrived
        timeouts = 0
        end = "max_steps"
        loop_start = time.monotonic()
        steps_allowed = itertools.count() if self.options.hold else range(self.config.max_steps)
        for step in steps_allowed:
            if self._done(inbox, record, stop):
                end = "reached"
                break
            waited = inbox.await_anyone_alive(self.options.lost_timeout_s, stop)
            if waited is None:
                end = "stopped"
                break
            if not waited:
                end = "agents_lost"
                break
            self._publish_tick(inbox, step, positions, headings)
            commands = inbox.collect(self.options.tick_timeout_s, stop)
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
            # One step with the given commands (None = brake), as simulate() does.
            positions, headings = integrate_commands(
                positions, headings, commands, self.config.dt_s, self.config.dynamics, self._limits
            )
            record.add_step(positions, headings)
        steps = record.steps
        loop_time = time.monotonic() - loop_start
        # Final state for outside tools (poses only: a SimTick would ask for commands).
        self._publisher.publish_poses(positions, headings, steps, time.time())
        statuses = inbox.await_statuses(answered, STATUS_GRACE_S, stop)
        for step in range(steps):
            record.add_velocities(
                [statuses.get((i, step), NAN_VELOCITIES) for i in range(self.scenario.count)]
            )
        rate_hz = steps / loop_time if steps and loop_time > 0 else 0.0
        return self._finish(inbox, record, started_at, end, rate_hz, timeouts=timeouts)

    # ----------------------------------------------------------------------------------

    def _run_realtime(
        self,
        inbox: Inbox,
        positions: FloatArray,
        headings: FloatArray,
        stop: threading.Event,
        started_at: float,
    ) -> SimulatorReport:
        dt = self.config.dt_s
        record = Recorder(self.scenario, self.config, positions, headings)
        missed = 0
        overruns = 0
        end = "max_steps"
        loop_start = anchor = time.monotonic()
        last_step_at = loop_start
        nobody_since: float | None = None  # since when no agent is alive
        in_force: list[WheelCommand | None] = [None] * self.scenario.count
        stamp_s = self._publish_tick(inbox, 0, positions, headings)
        while True:
            if self._done(inbox, record, stop):
                end = "reached"
                break
            if record.steps >= self.config.max_steps and not self.options.hold:
                end = "max_steps"
                break
            target = anchor + (record.steps + 1) * dt  # drift-free schedule
            if stop.wait(max(0.0, target - time.monotonic())):
                end = "stopped"
                break
            now = time.monotonic()
            # The state integrated to `now` is of this wall-clock instant: its stamp (a
            # stamp taken after integrating would make agents under-predict their motion).
            now_wall = time.time()
            late = now - target
            if late > 0.5 * dt:
                overruns += 1
            if late > dt:
                # A whole period lost (stall): shift the schedule instead of firing a
                # burst of back-to-back ticks no agent could follow.
                anchor += late
            commands, statuses, watchdog_stops, anyone = inbox.held_commands(
                fresh_after=now - self.options.wheel_timeout_s
            )
            if anyone:
                nobody_since = None
            elif nobody_since is None:
                nobody_since = now
                log.warning("no agent is alive: every robot brakes")
            elif now - nobody_since > self.options.lost_timeout_s:
                end = "agents_lost"
                break
            self._watchdog_stops += watchdog_stops
            for command in commands:
                if (
                    command is None
                    or command.pose_stamp_s is None
                    or command.pose_stamp_s < stamp_s
                ):
                    missed += 1
            # Deadlines are on the pose stamps' clock (this process's wall clock).
            expires_at = deadlines(now_wall - now) if self.options.enforce_expiry else None
            positions, headings = integrate_held(
                positions,
                headings,
                in_force,
                commands,
                inbox.take_arrivals(),
                last_step_at,
                now,
                self.config.dynamics,
                self._limits,
                expires_at,
            )
            if expires_at is not None:
                self._expired_stops += sum(c is not None and expires_at(c) < now for c in commands)
            in_force = commands
            record.add_step(positions, headings, now - loop_start)
            last_step_at = now
            record.add_velocities(
                [NAN_VELOCITIES if s is None else status_velocities(s) for s in statuses]
            )
            stamp_s = self._publish_tick(inbox, record.steps, positions, headings, now_wall)
        elapsed = last_step_at - loop_start
        steps = record.steps
        rate_hz = steps / elapsed if steps and elapsed > 0 else 0.0
        return self._finish(
            inbox, record, started_at, end, rate_hz, missed=missed, overruns=overruns
        )

    # ----------------------------------------------------------------------------------

    def _finish(
        self,
        inbox: Inbox,
        record: Recorder,
        started_at: float,
        end: str,
        rate_hz: float,
        *,
        timeouts: int = 0,
        missed: int = 0,
        overruns: int = 0,
    ) -> SimulatorReport:
        """The report of a run that started; writes it and the trajectory."""
        report = self._report(
            inbox,
            record.steps,
            timeouts,
            missed,
            overruns,
            rate_hz,
            record.reach_time_s,
            started_at,
            True,
            end,
        )
        self._write(record.trajectory(clock=self.options.clock, swarm=self.options.swarm), report)
        return report

    def _report(
        self,
        inbox: Inbox,
        ticks: int,
        timeouts: int,
        missed: int,
        overruns: int,
        rate_hz: float,
        reach_time_s: float | None,
        started_at: float,
        started: bool,
        end: str,
    ) -> SimulatorReport:
        measured, decode_errors = inbox.latency_and_errors()
        latencies = np.array(measured, dtype=np.float64)
        return SimulatorReport(
            ticks=ticks,
            timeouts=timeouts,
            missed_ticks=missed,
            tick_rate_hz=float(rate_hz),
            overruns=overruns,
            latency_median_s=float(np.median(latencies)) if latencies.size else None,
            latency_p99_s=float(np.percentile(latencies, 99)) if latencies.size else None,
            reached_all=started and reach_time_s is not None,
            reach_time_s=reach_time_s if started else None,
            wall_time_s=time.monotonic() - started_at,
            decode_errors=decode_errors,
            started=started,
            end_reason=end,
            watchdog_stops=self._watchdog_stops,
            expired_stops=self._expired_stops,
            faults=self._publisher.fault_stats(),
            saturated_commands=inbox.saturated,
            goal_changes=self._goal_changes,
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
