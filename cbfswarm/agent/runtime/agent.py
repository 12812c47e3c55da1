"""The agent process: one robot's control loop over Zenoh.

Each step: the robot's own pose and its neighbours' poses -> commander -> deadlock rule
-> local CBF filter (or the coordinator's centralized one,
:mod:`cbfswarm.agent.runtime.central_client`) -> motion mapper -> wheel driver, then a
status report (:mod:`cbfswarm.agent.runtime.status`). Goals come in through
:mod:`~cbfswarm.agent.runtime.goals`, poses and liveliness through
:mod:`~cbfswarm.agent.runtime.intake`; the step itself is
:class:`cbfswarm.agent.pipeline.RobotController` (no transport).
Two clocks:

- ``lockstep``: the simulator publishes tick k with every pose; the agent answers with
  the command for tick k, computed from exactly those poses.
- ``realtime``: poses arrive from a pose source (:mod:`cbfswarm.agent.runtime.pose_sources`);
  the agent steps on each new one (or on its own timer) from the latest of each robot.

Zenoh callbacks only decode, validate and hand data over (under a lock or through the
event loop); every decision is taken on the asyncio loop.

Over 600 lines on purpose: this is the composition root of an agent process (its parts
live in the modules above); what is left here is the order of a step and the brakes
around it (stale pose, overrun, clock jump, a failing step), which read best together.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections.abc import Coroutine
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm import wire
from cbfswarm.agent.neighbors import NeighborPose, NeighborTable
from cbfswarm.agent.pipeline import RobotController, StepCommand
from cbfswarm.agent.prediction import MotionLog, PredictedPose, SentCommand
from cbfswarm.agent.rows import RobotRows
from cbfswarm.agent.runtime.central_client import CentralClient
from cbfswarm.agent.runtime.drivers.base import DriveCommand, WheelDriver
from cbfswarm.agent.runtime.drivers.sim import SimWheelDriver
from cbfswarm.agent.runtime.gate import StepGate
from cbfswarm.agent.runtime.goals import GoalIntake
from cbfswarm.agent.runtime.intake import PoseIntake
from cbfswarm.agent.runtime.options import (
    AgentOptions,
    AgentReport,
    cell_size_of,
    receiver_limits,
)
from cbfswarm.agent.runtime.pose_sources import PoseSource, SourceLink, make_pose_source
from cbfswarm.agent.runtime.share_link import ShareLink
from cbfswarm.agent.runtime.status import StatusInputs, agent_status
from cbfswarm.agent.splits import SplitBook
from cbfswarm.agent.staleness import NeighborTrust, StalenessPolicy
from cbfswarm.cbf import FilterStatus
from cbfswarm.config import SwarmConfig
from cbfswarm.errors import InvalidParameterError
from cbfswarm.wire.receive import Receiver

__all__ = ["Agent", "AgentOptions", "AgentReport"]

log = logging.getLogger("cbfswarm.agent")

FloatArray = NDArray[np.float64]

IDLE_STATUS_PERIOD_S = 0.2  # heartbeat status while no tick / no pose arrives

JUMP_SPEED_FACTOR = 2.0
"""The jump check allows a robot this many times the fastest it can drive: its speed
limit's corner speed (sqrt(2) alpha for the box), times Algorithm 1's forward gain when
that is larger than 1."""


class Agent:
    """One robot's agent. ``await agent.run(stop)`` until ``stop`` is set."""

    def __init__(
        self,
        options: AgentOptions,
        config: SwarmConfig,
        session: zenoh.Session,
        driver: WheelDriver | None = None,
    ) -> None:
        self.options = options
        agreed = config.agrees_splits(options.clock)
        config = config.for_clock(options.clock)
        self.config = config
        self.session = session
        self.robot = wire.validate_id("robot", options.robot)
        self.swarm = wire.validate_id("swarm", options.swarm)
        cell_size_m = cell_size_of(options, config)
        self.driver = driver or SimWheelDriver(
            session, self.swarm, self.robot, faults=options.faults
        )
        if config.hold_s > wire.MAX_HOLD_S:
            # Receivers drop deadlines farther ahead (a command that would act for ever).
            raise InvalidParameterError(
                "command_hold_s", config.hold_s, f"must be at most {wire.MAX_HOLD_S:g} s"
            )
        self.gate = StepGate(config.hold_s if options.clock == "realtime" else None)
        """Realtime: each command's deadline, and when to brake instead (issue 22)."""
        horizon = options.motion_horizon_s
        if horizon is None:
            horizon = self.driver.motion_horizon_s(config.hold_s)
        self.staleness = StalenessPolicy(
            config.safety_distance_m,
            config.max_speed_mps,
            options.stale_after_s,
            options.static_after_s,
            horizon,
            config.speed_limit,
        )
        # The anchored share range needs every command executed: lockstep, no faults.
        exact = options.clock == "lockstep" and not (options.faults and options.faults.active)
        # Certified against what this robot's own wheels execute (its driver's calibration).
        self.controller = RobotController(
            config,
            self.robot,
            compiled=options.compiled_kernels,
            execute=self.driver.executed,
            exact_shares=exact,
            window_s=config.window_s(options.clock),
        )
        self.motion = MotionLog()
        """The commands sent: the realtime step predicts its own pose with them."""
        top_speed = self.staleness.top_speed_mps * max(1.0, config.gain_v)
        self.neighbors = NeighborTable(JUMP_SPEED_FACTOR * top_speed, config.dt_s)
        self.report = AgentReport()
        self._lock = threading.Lock()
        self.receiver = Receiver(
            self.robot,
            log,
            options.known_robots,
            self._note_drop,
            receiver_limits(options, config),
        )
        self.report.drops = self.receiver.drops
        self.goals = GoalIntake(
            session, self.swarm, self.robot, self.receiver, self.report, self._lock
        )
        self.intake = PoseIntake(
            self.robot,
            self.neighbors,
            self.staleness,
            self.receiver,
            self.report,
            self._lock,
            options.liveliness_grace_s,
        )
        self.source: PoseSource | None = None
        # Lockstep steps on the simulator's ticks; per-robot poses still feed the table
        # there (what a mocap relay publishes beside the simulator).
        if options.clock == "realtime" or options.pose_source == "poses":
            link = SourceLink(
                session,
                self.swarm,
                self.robot,
                self.neighbors,
                self.receiver,
                self._wake,
                self.intake.counted,
            )
            self.source = make_pose_source(options.pose_source, link, cell_size_m)
        wakes = self.source is not None and self.source.wakes_on_arrival
        self._trigger = options.trigger or ("pose" if wakes else "timer")
        self.central = (
            CentralClient(
                session,
                self.swarm,
                self.robot,
                self.receiver,
                config.max_speed_mps,
                options.clock == "lockstep",
                options.central_timeout_s,
            )
            if config.filter == "central"
            else None
        )
        # Realtime adaptive responsibility: splits agreed with each neighbour (a book).
        book = SplitBook(self.robot, config.filter_params()) if agreed else None
        self.shares = (
            ShareLink(session, self.swarm, self.robot, self.receiver, options.share_faults, book)
            if self.controller.shares is not None or agreed
            else None
        )
        self._trust: NeighborTrust | None = None
        self._woken: asyncio.Event | None = None
        self._brake_logged_s = -math.inf
        self._next_status_s = -math.inf
        self._next_idle_s = -math.inf
        self._localized = False
        """Whether its own pose has arrived once (read on Zenoh threads: a plain bool)."""
        self._started = time.monotonic()
        self._last: StepCommand | None = None
        self._tick = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ticks: asyncio.Queue[wire.SimTick] | None = None
        self._declared: list[Any] = []
        self._status_publisher: Any = None

    # ----------------------------------------------------------------- callbacks
    def _note_drop(self, reason: str) -> None:
        with self._lock:
            self.report.last_error = reason[: wire.MAX_TEXT_LEN]

    def _on_tick(self, sample: zenoh.Sample) -> None:
        tick = self.receiver.decode(sample, wire.SimTick, self.intake.frame_problem)
        if tick is None or self._loop is None or self._ticks is None:
            return
        self._loop.call_soon_threadsafe(self._ticks.put_nowait, tick)

    def _wake(self) -> None:
        """A new pose or frame is in (Zenoh thread): wake a pose-triggered loop."""
        # A timer-triggered loop waits on it only until its first pose.
        wanted = self._trigger == "pose" or not self._localized
        if wanted and self._loop is not None and self._woken is not None:
            self._loop.call_soon_threadsafe(self._woken.set)

    # ---------------------------------------------------------------- main loop
    async def run(self, stop: asyncio.Event) -> AgentReport:
        """Run the control loop until ``stop`` is set; brakes before returning."""
        self._loop = asyncio.get_running_loop()
        self._ticks = asyncio.Queue()
        # One throw-away step before anyone can rely on this agent: compiled kernels
        # (numba, when installed) are built now, not on the first real step.
        self.controller.warm_up()
        swarm = self.swarm
        self._declared = [
            self.session.declare_subscriber(self.goals.key, self.goals.on_goal),
        ]
        if self.options.clock == "lockstep":
            self._declared.append(
                self.session.declare_subscriber(
                    wire.sim_tick_key(swarm), self.intake.counted(self._on_tick)
                )
            )
        if self.source is not None:
            self.source.declare()
        # Who is alive: a withdrawn token (crash, lease expiry) makes that robot a
        # static obstacle this agent avoids alone. history=True: tokens already there.
        self._declared.append(
            self.session.liveliness().declare_subscriber(
                wire.alive_key(swarm, "*"), self.intake.on_alive, history=True
            )
        )
        if self.central is not None:
            self.central.declare(self._loop)
        if self.shares is not None:
            self.shares.declare(self._loop)
        # Lockstep: a dropped status or command stalls a tick; block instead of dropping.
        self._status_publisher = self.session.declare_publisher(
            wire.status_key(swarm, self.robot),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        # The token last: whoever sees it may rely on every subscription above.
        self._declared.append(
            self.session.liveliness().declare_token(wire.alive_key(swarm, self.robot))
        )
        try:
            if self.options.clock == "lockstep":
                await self._run_lockstep(stop)
            else:
                await self._run_realtime(stop)
        finally:
            self._shutdown()
        return self.report

    async def _run_lockstep(self, stop: asyncio.Event) -> None:
        assert self._ticks is not None
        stopping = asyncio.ensure_future(stop.wait())
        try:
            while not stop.is_set():
                getter = asyncio.ensure_future(self._ticks.get())
                done, _ = await asyncio.wait(
                    {getter, stopping},
                    timeout=IDLE_STATUS_PERIOD_S,
                    return_when=asyncio.FIRST_COMPLETED,
                )
                if getter not in done:
                    getter.cancel()
                    self._publish_status(None)
                    continue
                tick = getter.result()
                await self._guarded(self._step_from_tick(tick))
        finally:
            stopping.cancel()

    async def _step_from_tick(self, tick: wire.SimTick) -> None:
        now = time.monotonic()
        view = self.intake.frame(tick, now)
        if view is None:
            if not any(pose.robot == self.robot for pose in tick.poses):
                self._note_error(f"tick {tick.tick} has no pose of {self.robot}")
            return
        # A tick's poses are all of that tick: age zero.
        trust = self.intake.trust_in(view.robots, np.zeros(len(view.robots)), 0.0, now)
        await self._step(
            view.own,
            view.positions,
            tick.tick,
            trust,
            view.headings_rad,
            neighbor_ids=view.robots,
        )

    async def _run_realtime(self, stop: asyncio.Event) -> None:
        period = 1.0 / (self.options.rate_hz or 1.0 / self.config.dt_s)
        start = time.monotonic()
        k = 0
        woken = self._woken = asyncio.Event()
        stopping = asyncio.ensure_future(stop.wait())
        try:
            while not stop.is_set():
                self._localized = self._localized or self.neighbors.get(self.robot) is not None
                if self._trigger == "pose" or not self._localized:
                    # Step on the next pose; without one for a period, step anyway so
                    # that the own-pose watchdog can brake. Never localized: nothing to
                    # brake for, the heartbeat is enough (its first pose wakes the loop,
                    # and a timer-triggered one starts its timer over from there).
                    waiter = asyncio.ensure_future(woken.wait())
                    await asyncio.wait(
                        {waiter, stopping},
                        timeout=period if self._localized else IDLE_STATUS_PERIOD_S,
                        return_when=asyncio.FIRST_COMPLETED,
                    )
                    waiter.cancel()
                    woken.clear()
                    start, k = time.monotonic(), 0
                else:
                    k += 1
                    await asyncio.wait(
                        {stopping}, timeout=max(0.0, start + k * period - time.monotonic())
                    )
                if stop.is_set():
                    break
                await self._guarded(self._realtime_step())
        finally:
            stopping.cancel()

    async def _realtime_step(self) -> None:
        """One realtime step from the latest poses (or a brake without a fresh own pose)."""
        assert self.source is not None
        own = self.neighbors.get(self.robot)
        now, now_wall = time.monotonic(), time.time()
        jumped = self.gate.clock_jump(now, now_wall)
        if jumped is not None:
            # Ages and deadlines computed across the jump are wrong: brake this step.
            self.report.clock_jumps += 1
            self._brake_for("clock_jump", jumped)
            return
        if own is not None and own.tick is not None and self.report.run_started_s is None:
            self.report.run_started_s = now
        own_age = None if own is None else own.age_s(now, now_wall)
        if own is None or own_age is None or own_age > self.options.own_pose_timeout_s:
            self._brake_without_pose(own_age)
            self.gate.forget()
            return
        # Nothing new since the last command (a stalled simulator, a slow link): answering
        # again would only repeat it, with the same deadline; on an overloaded machine the
        # repeats were most of what queued up in front of the simulator.
        if self.gate.repeats(own.stamp_s, self.neighbors.version):
            self.report.repeat_steps_skipped += 1
            return
        # Where its command will act from: the stamped pose carried forward by the
        # commands it sent since (its neighbours' poses stay stale, and inflated).
        self.motion.residual(own.position_in_world, own.heading_rad, own.stamp_s)
        self.report.prediction_error_max_m = self.motion.residual_max_m
        predicted = self.motion.predict(
            own.position_in_world, own.heading_rad, own.stamp_s, now_wall
        )
        view = self.source.narrow(
            predicted.position_in_world,
            self.neighbors.within(
                predicted.position_in_world,
                self.controller.filter.sensing_radius_m,
                now,
                exclude=self.robot,
                now_wall_s=now_wall,
            ),
        )
        if view is None:
            # Its neighbours are unknown (no cell frame yet): it must not move.
            self._stop()
            self._publish_status(None, filter_status="awaiting_cell")
            return
        # The command computed now reaches the wheels only after the uplink's delay; on a
        # symmetric link that is how long the own pose took to arrive. Meanwhile both
        # robots keep moving: neighbours count that much older, the own pose that much
        # less certain (measured: 100 ms each way put one pair 1.7 mm inside Ds).
        transit = max(0.0, own_age - max(0.0, now - own.received_s))
        own_error = max(self.options.own_error_m, self.motion.recent_residual_m(now_wall))
        own_error += self.staleness.top_speed_mps * transit
        trust = self.intake.trust_in(view.robots, view.ages_s + transit, own_age, now, own_error)
        await self._step(
            own,
            view.positions,
            own.tick,
            trust,
            view.headings_rad,
            predicted,
            neighbor_ids=view.robots,
        )

    def _stop(self) -> None:
        """Zero wheels, noted in the command log."""
        self.driver.stop()
        self.motion.record_stop(time.time())

    async def _guarded(self, step: Coroutine[Any, Any, None]) -> None:
        """Run one step; an unexpected exception brakes the robot and is reported, and
        the loop goes on: nothing escapes the control loop."""
        skipped = self.report.repeat_steps_skipped
        try:
            await step
            if self.report.repeat_steps_skipped == skipped:
                self.report.note_step_cpu()  # a wake-up that only skipped is no step
        except Exception as error:
            self.report.step_errors += 1
            self._last = None
            self.gate.forget()  # try the same data again next period
            with contextlib.suppress(Exception):
                self._stop()
            self._note_error(f"step failed, braking: {type(error).__name__}: {error}")
            log.exception("%s: step failed", self.robot)
            with contextlib.suppress(Exception):
                self._publish_status(None, filter_status="error")

    def _brake_without_pose(self, own_age_s: float | None) -> None:
        """Own pose missing or too old: stop the wheels and say so (rate-limited log)."""
        self._trust = None
        if own_age_s is None:
            # Never localized yet: idle, not a fault. Zero wheels and a status at the
            # heartbeat rate, not every period: an idle agent cost 2.5 % of a core.
            now = time.monotonic()
            if now < self._next_idle_s:
                return
            self._next_idle_s = now + IDLE_STATUS_PERIOD_S
            self._stop()
            self._last = None
            self._publish_status(None)
            return
        self.report.stale_pose_began(time.time())
        limit = self.options.own_pose_timeout_s
        self._brake_for(
            "stale_pose",
            f"own pose is {own_age_s:.2f} s old (limit {limit} s): braking",
            pose_age_s=own_age_s,
        )

    async def _step(
        self,
        own: NeighborPose,
        neighbor_positions: FloatArray,
        tick: int | None,
        trust: NeighborTrust | None = None,
        neighbor_headings: FloatArray | None = None,
        predicted: PredictedPose | None = None,
        neighbor_ids: tuple[str, ...] = (),
    ) -> None:
        """One step from ``own`` (or its ``predicted`` pose) and the neighbours."""
        position = own.position_in_world if predicted is None else predicted.position_in_world
        heading = own.heading_rad if predicted is None else predicted.heading_rad
        goal, fresh_goal = self.goals.take()
        if fresh_goal:
            self.controller.new_goal()
        if goal is None:
            goal = position  # no goal yet: hold position
        self._trust = trust
        self.report.stale_pose_ended(time.time())  # a fresh own pose again
        if trust is not None:
            self.report.stale_neighbor_steps += bool(trust.stale.any())
            self.report.uncooperative_steps += bool(trust.uncooperative.any())
        terms = None if trust is None else trust.terms
        if self.shares is not None and self.shares.book is not None and trust is not None:
            command = self.shares.step_agreed(
                self.controller,
                (position, heading, goal),
                (neighbor_ids, neighbor_positions, trust, neighbor_headings),
                self._tick + 1 if tick is None else tick,
            )
        elif self.shares is not None and tick is not None:
            command = await self.shares.step(
                self.controller,
                tick,
                (position, heading, goal),
                (neighbor_ids, neighbor_positions, trust),
                self.options.share_wait_s if self.options.clock == "lockstep" else None,
            )
        elif self.config.filter == "local":
            command = self.controller.step(
                position, heading, goal, neighbor_positions, terms, neighbor_headings
            )
        else:
            rows = self.controller.centre_rows(position, neighbor_positions, terms)
            command = await self._step_without_local_filter(position, heading, goal, tick, rows)
        self._last = command
        self.report.steps += 1
        self.report.solve_times_s.append(command.solve_time_s)
        if command.status is not FilterStatus.OPTIMAL:
            self.report.infeasible += 1
        single = self.config.dynamics == "single"
        planar = (float(command.safe[0]), float(command.safe[1])) if single else None
        valid_until = self.gate.deadline(
            own.stamp_s, None if self.central is None else self.central.valid_until_s
        )
        overrun = self.gate.overrun(valid_until, time.time())
        if overrun is not None:
            # Computed too late to act at all within its own pose's hold time.
            self.report.overrun_steps += 1
            self._brake_for("overrun", overrun)
            return
        self.driver.send(
            DriveCommand(command.v_mps, command.omega_radps, planar, tick, own.stamp_s, valid_until)
        )
        self.motion.record(
            SentCommand(time.time(), command.v_mps, command.omega_radps, planar, valid_until)
        )
        self._tick = tick if tick is not None else self._tick + 1
        if self.central is not None:
            self.central.last_tick = self._tick
        now = time.monotonic()
        period = self.options.status_period_s
        # Lockstep statuses are the simulator's record of each tick: never skipped.
        if self.options.clock == "lockstep" or period is None or now >= self._next_status_s:
            self._next_status_s = now + (period or 0.0)
            self._publish_status(own, neighbor_positions)

    def _brake_for(self, token: str, message: str, pose_age_s: float | None = None) -> None:
        """Stop the wheels, report ``token`` in the status and say why (rate-limited)."""
        self._stop()
        self._last = None
        with self._lock:
            self.report.last_error = message
        now = time.monotonic()
        if now - self._brake_logged_s >= 1.0:
            self._brake_logged_s = now
            log.warning("%s: %s", self.robot, message)
        self._publish_status(None, filter_status=token, pose_age_s=pose_age_s)

    async def _step_without_local_filter(
        self,
        position: FloatArray,
        heading_rad: float,
        goal: FloatArray,
        tick: int | None,
        own_rows: RobotRows,
    ) -> StepCommand:
        """Filter ``none`` (desired passes) or ``central`` (the coordinator's QP,
        :meth:`CentralClient.step`)."""
        desired, perturbed = self.controller.desired(position, goal)
        if self.central is None:
            return self.controller.finish(
                desired=desired,
                safe=desired,
                heading_rad=heading_rad,
                status=FilterStatus.OPTIMAL,
                active_rows=0,
                solve_time_s=0.0,
                perturbed=perturbed,
            )
        step_tick = self._tick + 1 if tick is None else tick
        command, answered = await self.central.step(
            self.controller, step_tick, desired, heading_rad, perturbed, own_rows
        )
        self.report.expired_answers = self.central.expired
        if not answered:
            self.report.central_timeouts += 1
            self._note_error(f"no safe velocity for tick {step_tick}: braking")
        return command

    def _publish_status(
        self,
        own: NeighborPose | None,
        neighbor_positions: FloatArray | None = None,
        *,
        filter_status: str | None = None,
        pose_age_s: float | None = None,
    ) -> None:
        goal = self.goals.goal
        with self._lock:
            last_error = self.report.last_error or self.driver.last_error
        own_entry = self.neighbors.get(self.robot)
        if pose_age_s is None and own_entry is not None:
            pose_age_s = own_entry.age_s(time.monotonic(), time.time())
        inputs = StatusInputs(
            robot=self.robot,
            tick=self._tick,
            filter_status=filter_status,
            command=self._last,
            trust=self._trust,
            own=own,
            neighbor_positions=neighbor_positions,
            goal_in_world=goal,
            duty=self.driver.last_duty,
            pose_age_s=pose_age_s,
        )
        status = agent_status(
            inputs,
            safety_distance_m=self.config.safety_distance_m,
            neighbors_seen=max(0, len(self.neighbors.robots()) - (own_entry is not None)),
            infeasible_count=self.report.infeasible,
            dropped_messages=self.neighbors.out_of_order_messages,
            decode_errors=self.report.decode_errors,
            last_error=last_error,
            uptime_s=time.monotonic() - self._started,
            deadlock_events=self.controller.deadlock_events,
            shares=None if self.shares is None else self.shares.counters(self.controller),
        )
        self._status_publisher.put(status.encode())

    def _note_error(self, message: str) -> None:
        with self._lock:
            self.report.last_error = message
        log.warning("%s: %s", self.robot, message)

    def _shutdown(self) -> None:
        """Brake, then withdraw from the swarm (undeclare everything this agent declared)."""
        try:
            self.driver.stop()
        finally:
            for declared in reversed(self._declared):
                with contextlib.suppress(Exception):
                    declared.undeclare()
            for part in (self.source, self.central, self.shares):
                if part is not None:
                    part.close()
            if self._status_publisher is not None:
                with contextlib.suppress(Exception):
                    self._status_publisher.undeclare()
            self.driver.close()
