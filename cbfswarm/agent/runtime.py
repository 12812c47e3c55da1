"""The agent process: one robot's control loop over Zenoh.

Each step: the robot's own pose and its neighbours' poses -> P commander -> deadlock
rule -> local CBF filter (half-shared rows) -> motion mapper -> wheel driver, then a
status report. Two clocks:

- ``lockstep``: the simulator publishes tick k with every pose; the agent answers with
  the command for tick k, computed from exactly those poses.
- ``realtime``: the agent runs its own timer and uses the latest pose of each robot.

Zenoh callbacks only decode, validate and hand data over (under a lock or through the
event loop); every decision is taken on the asyncio loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm import wire
from cbfswarm.agent import bad_input
from cbfswarm.agent.drivers.base import DriveCommand, WheelDriver
from cbfswarm.agent.drivers.sim import SimWheelDriver
from cbfswarm.agent.neighbors import NeighborTable, NeighborView
from cbfswarm.agent.pipeline import RobotController, StepCommand
from cbfswarm.agent.staleness import NeighborTrust, StalenessPolicy
from cbfswarm.cbf import FilterStatus
from cbfswarm.config import SwarmConfig
from cbfswarm.errors import DecodeError, InvalidParameterError
from cbfswarm.wire.cells import CELL_SWITCH_MARGIN_M, cell_distance_m, cell_of, default_cell_size_m
from cbfswarm.wire.faults import FaultConfig

__all__ = ["Agent", "AgentOptions", "AgentReport"]

log = logging.getLogger("cbfswarm.agent")

FloatArray = NDArray[np.float64]
Clock = Literal["lockstep", "realtime"]

IDLE_STATUS_PERIOD_S = 0.2  # heartbeat status while no tick / no pose arrives


@dataclass(frozen=True)
class AgentOptions:
    """Settings of one agent process.

    Attributes:
        robot: This robot's id.
        swarm: Swarm namespace.
        clock: ``realtime`` (step on new poses or an own timer) or ``lockstep`` (answer
            the simulator's ticks).
        rate_hz: Realtime control rate (Hz); default 1 / dt.
        arena_half_size_m: Goals farther than this from the origin on either axis are
            rejected (m).
        central_timeout_s: With ``filter = "central"`` in lockstep: how long to wait for
            the coordinator's safe velocity before braking (s).
        pose_source: ``poses`` (one message per robot on its pose key, as a mocap relay
            publishes them) or ``frames`` (the simulator's tick message with every
            pose at once: one message per tick instead of N, so N agents cost the
            publisher N deliveries per tick instead of N^2), or ``cells`` (realtime):
            the simulator's frame of the grid cell it is in, so what it receives does
            not grow with the swarm (:mod:`cbfswarm.wire.cells`).
        stale_after_s, static_after_s, motion_horizon_s: The stale-data rule's
            thresholds (s), see :mod:`cbfswarm.agent.staleness`.
        liveliness_grace_s: A robot seen without a liveliness token for longer than this
            after its first pose is taken with full responsibility (s).
        own_pose_timeout_s: Realtime: with no pose of its own for longer than this, the
            agent brakes and reports ``stale_pose`` (s).
        faults: Faults injected into the wheel commands this agent publishes (testing).
        cell_size_m: Grid cell size for ``pose_source="cells"`` (m); default the
            sensing radius + :data:`cbfswarm.wire.cells.CELL_SWITCH_MARGIN_M`.
        trigger: Realtime: ``timer`` (step every period) or ``pose`` (step as soon as
            a new pose of this robot or frame arrives: no timer phase in the latency;
            the period then only paces the own-pose watchdog). Default: ``pose``
            with frames or cells, ``timer`` with per-robot poses.
        status_period_s: Realtime: publish a status at most this often (s); ``None``
            after every step. Lockstep always reports every tick.
        known_robots: The swarm's roster: a pose, frame or tick naming any other robot
            is dropped and counted as bad input. ``None`` accepts every valid id.
        compiled_kernels: Solve with the numba kernels (a few µs instead of ~100 µs per
            step, but numba adds ~140 MB to the process); off by default: one agent per
            robot, often on a small on-board computer.
    """

    robot: str
    swarm: str
    clock: Clock = "realtime"
    rate_hz: float | None = None
    arena_half_size_m: float = 100.0
    central_timeout_s: float = 2.0
    pose_source: Literal["poses", "frames", "cells"] = "poses"
    stale_after_s: float = 0.1
    static_after_s: float = 1.0
    motion_horizon_s: float = 1.0
    liveliness_grace_s: float = 1.0
    own_pose_timeout_s: float = 0.5
    faults: FaultConfig | None = None
    cell_size_m: float | None = None
    trigger: Literal["timer", "pose"] | None = None
    status_period_s: float | None = None
    known_robots: frozenset[str] | None = None
    compiled_kernels: bool = False


@dataclass
class AgentReport:
    """Counters of a finished agent run."""

    steps: int = 0
    infeasible: int = 0
    decode_errors: int = 0
    """Messages dropped as bad input: rejected by the decoder or by the receiver's checks
    (:mod:`cbfswarm.agent.bad_input`); per kind and rate-limited in the log: ``drops``."""
    goals_accepted: int = 0
    goals_rejected: int = 0
    central_timeouts: int = 0
    """Steps braked because the centralized filter's answer did not come in time."""
    last_error: str | None = None
    solve_times_s: list[float] = field(default_factory=list)
    pose_messages: int = 0
    """Messages received carrying poses (pose keys, frames, ticks, cell frames): the
    fan-in this agent pays for."""
    pose_bytes: int = 0
    """Payload bytes of those messages."""
    run_started_s: float | None = None
    """``time.monotonic()`` of the first own pose with a tick (counting starts)."""
    last_pose_message_s: float | None = None
    """``time.monotonic()`` of the last message counted."""

    def pose_message_rate_per_s(self) -> tuple[float, float]:
        """(messages, bytes) per second over the counted window (NaN without one)."""
        if self.run_started_s is None or self.last_pose_message_s is None:
            return math.nan, math.nan
        window = max(self.last_pose_message_s - self.run_started_s, 1e-9)
        return self.pose_messages / window, self.pose_bytes / window

    step_errors: int = 0
    """Steps that raised unexpectedly: the robot braked, the loop went on."""
    stale_pose_steps: int = 0
    """Realtime steps braked because the robot's own pose was missing or too old."""
    agents_lost: dict[str, float] = field(default_factory=dict)
    """Robot -> when (``time.time()``) its liveliness token was withdrawn (last time)."""
    drops: bad_input.DropLog = field(
        default_factory=lambda: bad_input.DropLog(log), repr=False, compare=False
    )
    """Dropped bad messages per kind (``drops.counts``), logged at most once a second."""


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
        self.config = config
        self.session = session
        self.robot = wire.validate_id("robot", options.robot)
        self.swarm = wire.validate_id("swarm", options.swarm)
        self.driver = driver or SimWheelDriver(
            session, self.swarm, self.robot, faults=options.faults
        )
        self.staleness = StalenessPolicy(
            config.safety_distance_m,
            config.max_speed_mps,
            options.stale_after_s,
            options.static_after_s,
            options.motion_horizon_s,
        )
        self._trust: NeighborTrust | None = None
        self._trigger = options.trigger or ("timer" if options.pose_source == "poses" else "pose")
        self._woken: asyncio.Event | None = None
        sensing = config.effective_sensing_radius_m()
        self._cell_size_m = options.cell_size_m or (
            default_cell_size_m(sensing) if math.isfinite(sensing) else math.inf
        )
        if options.pose_source == "cells" and (
            options.clock != "realtime" or sensing + CELL_SWITCH_MARGIN_M > self._cell_size_m
        ):
            raise InvalidParameterError(
                "pose_source",
                "cells",
                f"needs the realtime clock and a finite sensing radius ({sensing} m) at most "
                f"the cell size ({self._cell_size_m} m) - {CELL_SWITCH_MARGIN_M} m",
            )
        self._cell_subscribers: dict[tuple[int, int], Any] = {}
        self._own_pose_subscriber: Any = None
        self._cell_frames: dict[tuple[int, int], wire.SimTick] = {}
        self._stale_pose_logged_s = -math.inf
        self._next_status_s = -math.inf
        self.controller = RobotController(config, self.robot, compiled=options.compiled_kernels)
        self.neighbors = NeighborTable()
        self.report = AgentReport()
        self._lock = threading.Lock()
        self._goal: FloatArray | None = None
        self._new_goal = False
        self._started = time.monotonic()
        self._last: StepCommand | None = None
        self._tick = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ticks: asyncio.Queue[wire.SimTick] | None = None
        self._safe: dict[int, wire.SafeVelocity] = {}
        self._safe_arrived: asyncio.Event | None = None
        self._desired_publisher: Any = None
        self._declared: list[Any] = []

    # ----------------------------------------------------------------- callbacks
    def _decode(
        self,
        kind: type[Any],
        sample: zenoh.Sample,
        check: bad_input.Check | None = None,
    ) -> Any | None:
        """The decoded message, or None: a payload the decoder rejects, or whose message
        ``check`` finds a problem with (it returns the reason), is dropped and counted
        (``report.decode_errors``, ``report.drops``) with a rate-limited warning."""
        try:
            message = kind.decode(sample.payload.to_bytes())
            problem = None if check is None else check(message)
            if problem is not None:
                raise DecodeError(kind.TYPE_TAG, problem)
            return message
        except DecodeError as error:
            with self._lock:
                self.report.decode_errors += 1
                self.report.last_error = str(error)[: wire.MAX_TEXT_LEN]
            self.report.drops.drop(self.robot, error.kind, f"{error.reason} (on {sample.key_expr})")
            return None

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            key_robot: str | None = wire.parse_robot_key(str(sample.key_expr)).robot
        except DecodeError:
            key_robot = None
        pose = self._decode(
            wire.Pose,
            sample,
            lambda p: (
                bad_input.pose_problem(p, key_robot, time.time()) or self._stranger((p.robot,))
            ),
        )
        if pose is None:
            return
        self.neighbors.update(pose, time.monotonic())
        if pose.robot == self.robot and self.options.pose_source == "poses":
            self._wake()

    def _on_goal(self, sample: zenoh.Sample) -> None:
        # A goal that fails strict validation is still answered (rejected, with the
        # decoder's reason) when its issuer can be read; otherwise it is only dropped.
        reply = self._decode(bad_input.GoalPayload, sample)
        if reply is None:
            return
        goal = reply.goal
        limit = self.options.arena_half_size_m
        if goal is None:
            accepted, reason = False, f"invalid goal: {reply.reason}"
            with self._lock:
                self.report.decode_errors += 1
            self.report.drops.drop(self.robot, "goal", reason)
        elif goal.robot != self.robot:
            accepted, reason = False, f"goal is for {goal.robot!r}, this is {self.robot!r}"
        elif abs(goal.x_m) > limit or abs(goal.y_m) > limit:
            accepted, reason = (
                False,
                f"goal ({goal.x_m}, {goal.y_m}) is outside the arena (+/-{limit} m)",
            )
        else:
            accepted, reason = True, ""
        reason = reason[: wire.MAX_TEXT_LEN]
        with self._lock:
            if accepted:
                assert goal is not None
                self._goal = np.array([goal.x_m, goal.y_m])
                self._new_goal = True
                self.report.goals_accepted += 1
            else:
                self.report.goals_rejected += 1
                self.report.last_error = reason
        ack = wire.GoalAck(
            robot=self.robot,
            accepted=accepted,
            reason=reason,
            stamp_s=time.time(),
            issuer=reply.issuer,
            goal_stamp_s=reply.goal_stamp_s,
        )
        self.session.put(wire.goal_ack_key(self.swarm, self.robot), ack.encode())

    def _on_safe(self, sample: zenoh.Sample) -> None:
        answer = self._decode(
            wire.SafeVelocity,
            sample,
            lambda a: bad_input.safe_velocity_problem(
                a, self.robot, self.config.max_speed_mps, self._tick
            ),
        )
        if answer is None or self._loop is None:
            return
        self._loop.call_soon_threadsafe(self._store_safe, answer)

    def _store_safe(self, answer: wire.SafeVelocity) -> None:
        self._safe[answer.tick] = answer
        for old in [k for k in self._safe if k < answer.tick - 2]:
            del self._safe[old]
        if self._safe_arrived is not None:
            self._safe_arrived.set()

    def _on_tick(self, sample: zenoh.Sample) -> None:
        tick = self._decode(wire.SimTick, sample, self._tick_problem)
        if tick is None or self._loop is None or self._ticks is None:
            return
        self._loop.call_soon_threadsafe(self._ticks.put_nowait, tick)

    def _stranger(self, robots: Any) -> str | None:
        """Why poses of ``robots`` are unacceptable (a robot outside the known roster),
        or None."""
        known = self.options.known_robots
        if known is None:
            return None
        unknown = sorted(set(robots) - known)
        return f"unknown robot id(s) {unknown[:5]}" if unknown else None

    def _tick_problem(self, tick: wire.SimTick) -> str | None:
        return bad_input.tick_problem(tick, time.time()) or self._stranger(
            p.robot for p in tick.poses
        )

    def _take_frame(self, sample: zenoh.Sample) -> wire.SimTick | None:
        """Decode and check a frame (whole-swarm or one cell's) and store its poses."""
        frame = self._decode(wire.SimTick, sample, self._tick_problem)
        if frame is None:
            return None
        now = time.monotonic()
        for pose in frame.poses:
            self.neighbors.update(pose, now)
        return frame

    def _on_frame(self, sample: zenoh.Sample) -> None:
        if self._take_frame(sample) is not None:
            self._wake()

    def _wake(self) -> None:
        """A new pose or frame is in (Zenoh thread): wake a pose-triggered loop."""
        if self._trigger == "pose" and self._loop is not None and self._woken is not None:
            self._loop.call_soon_threadsafe(self._woken.set)

    def _counted(self, callback: Any) -> Any:
        """``callback`` counting every sample it gets in ``report.pose_messages`` once the
        run is on (from the first pose carrying a simulator tick: the simulator's startup
        chatter is not the steady state)."""

        def counting(sample: zenoh.Sample) -> None:
            report = self.report
            if report.run_started_s is not None:
                size = len(sample.payload)
                with self._lock:
                    report.pose_messages += 1
                    report.pose_bytes += size
                    report.last_pose_message_s = time.monotonic()
            callback(sample)

        return counting

    # ---------------------------------------------------------------- grid cells
    def _on_cell(self, cell: tuple[int, int], sample: zenoh.Sample) -> None:
        frame = self._take_frame(sample)
        if frame is None:
            return
        with self._lock:
            # A late delivery for a cell already left must not come back as a member list.
            if cell not in self._cell_subscribers:
                return
            latest = self._cell_frames.get(cell)
            if latest is None or frame.tick > latest.tick:
                self._cell_frames[cell] = frame
        self._wake()

    def _cell_members(self, position_in_world: FloatArray) -> frozenset[str] | None:
        """Robots in the frame of the cell this robot is in, subscribing to it when the
        robot has just moved in. Until that frame arrives: the newest frame of a cell it
        came from, if it is still within :data:`~cbfswarm.wire.cells.CELL_SWITCH_MARGIN_M` of
        that cell (the frame then still covers the sensing radius, see
        :mod:`cbfswarm.wire.cells`). ``None`` when no frame covers it: the robot must not move.
        """
        cell = cell_of(position_in_world, self._cell_size_m)
        new_subscriber = None
        if cell not in self._cell_subscribers:
            key = wire.sim_cell_key(self.swarm, self._cell_size_m, *cell)
            new_subscriber = self.session.declare_subscriber(
                key, self._counted(functools.partial(self._on_cell, cell))
            )
        with self._lock:
            if new_subscriber is not None:
                self._cell_subscribers[cell] = new_subscriber
            frame = self._cell_frames.get(cell)
            if frame is None:
                near = [
                    f
                    for c, f in self._cell_frames.items()
                    if cell_distance_m(position_in_world, c, self._cell_size_m)
                    <= CELL_SWITCH_MARGIN_M
                ]
                frame = max(near, key=lambda f: f.tick, default=None)
                left: list[Any] = []
            else:
                left = [
                    self._cell_subscribers.pop(c) for c in list(self._cell_subscribers) if c != cell
                ]
                for old in [c for c in self._cell_frames if c != cell]:
                    del self._cell_frames[old]
        for subscriber in left:
            with contextlib.suppress(Exception):
                subscriber.undeclare()
        if frame is None:
            return None
        if self._own_pose_subscriber is not None and cell in self._cell_frames:
            with contextlib.suppress(Exception):
                self._own_pose_subscriber.undeclare()
            self._own_pose_subscriber = None
        return frozenset(p.robot for p in frame.poses)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot = wire.parse_robot_key(str(sample.key_expr)).robot
        except DecodeError:
            with self._lock:
                self.report.decode_errors += 1
            return
        if robot == self.robot:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        self.neighbors.set_alive(robot, alive, time.monotonic())
        if not alive:
            with self._lock:
                self.report.agents_lost[robot] = time.time()
            log.warning(
                "%s: agent %s is gone (liveliness token withdrawn): full responsibility at "
                "its last pose",
                self.robot,
                robot,
            )

    # ---------------------------------------------------------------- main loop
    async def run(self, stop: asyncio.Event) -> AgentReport:
        """Run the control loop until ``stop`` is set; brakes before returning."""
        self._loop = asyncio.get_running_loop()
        self._ticks = asyncio.Queue()
        # One throw-away solve before anyone can rely on this agent: compiled kernels
        # (numba, when installed) are built now, not on the first real step.
        self.controller.filter.filter(np.zeros(2), np.zeros(2), np.array([[1.0, 0.0]]))
        swarm = self.swarm
        self._declared = [
            self.session.declare_subscriber(wire.goal_key(swarm, self.robot), self._on_goal),
        ]
        if self.options.pose_source == "poses":
            self._declared.append(
                self.session.declare_subscriber(
                    wire.pose_key(swarm, "*"), self._counted(self._on_pose)
                )
            )
        elif self.options.pose_source == "cells":
            # Its own pose locates it (and its cell) at first; from then on the cell's
            # frame carries it too, and this subscription is dropped (_cell_members).
            self._own_pose_subscriber = self.session.declare_subscriber(
                wire.pose_key(swarm, self.robot), self._counted(self._on_pose)
            )
        if self.options.clock == "lockstep":
            self._declared.append(
                self.session.declare_subscriber(
                    wire.sim_tick_key(swarm), self._counted(self._on_tick)
                )
            )
        elif self.options.pose_source == "frames":
            self._declared.append(
                self.session.declare_subscriber(
                    wire.sim_tick_key(swarm), self._counted(self._on_frame)
                )
            )
        # Who is alive: a withdrawn token (crash, lease expiry) makes that robot a
        # static obstacle this agent avoids alone. history=True: tokens already there.
        self._declared.append(
            self.session.liveliness().declare_subscriber(
                wire.alive_key(swarm, "*"), self._on_alive, history=True
            )
        )
        self._safe_arrived = asyncio.Event()
        if self.config.filter == "central":
            self._declared.append(
                self.session.declare_subscriber(
                    wire.safe_velocity_key(swarm, self.robot), self._on_safe
                )
            )
            self._desired_publisher = self.session.declare_publisher(
                wire.desired_key(swarm, self.robot),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self._declared.append(self._desired_publisher)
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
        own: wire.Pose | None = None
        others = []
        ids = []
        for pose in tick.poses:
            self.neighbors.update(pose, now)
            if pose.robot == self.robot:
                own = pose
            else:
                others.append((pose.x_m, pose.y_m))
                ids.append(pose.robot)
        if own is None:
            self._note_error(f"tick {tick.tick} has no pose of {self.robot}")
            return
        neighbor_positions = np.array(others, dtype=np.float64).reshape(-1, 2)
        # A tick's poses are all of that tick: age zero.
        trust = self._trust_in(tuple(ids), np.zeros(len(ids)), 0.0, now)
        await self._step(own, neighbor_positions, tick.tick, trust)

    def _trust_in(
        self, robots: tuple[str, ...], ages_s: FloatArray, own_age_s: float, now_s: float
    ) -> NeighborTrust:
        """The stale-data rule's distances, shares and speed bounds for ``robots``."""
        return self.staleness.assess(
            ages_s,
            own_age_s,
            self.neighbors.cooperative(robots, now_s, self.options.liveliness_grace_s),
            self.neighbors.lost_for(robots, now_s),
        )

    async def _run_realtime(self, stop: asyncio.Event) -> None:
        period = 1.0 / (self.options.rate_hz or 1.0 / self.config.dt_s)
        start = time.monotonic()
        k = 0
        woken = self._woken = asyncio.Event()
        stopping = asyncio.ensure_future(stop.wait())
        try:
            while not stop.is_set():
                if self._trigger == "pose":
                    # Step on the next pose; without one for a period, step anyway so
                    # that the own-pose watchdog can brake.
                    waiter = asyncio.ensure_future(woken.wait())
                    await asyncio.wait(
                        {waiter, stopping}, timeout=period, return_when=asyncio.FIRST_COMPLETED
                    )
                    waiter.cancel()
                    woken.clear()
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
            for subscriber in (*self._cell_subscribers.values(), self._own_pose_subscriber):
                if subscriber is not None:
                    with contextlib.suppress(Exception):
                        subscriber.undeclare()

    async def _realtime_step(self) -> None:
        """One realtime step from the latest poses (or a brake without a fresh own pose)."""
        own = self.neighbors.get(self.robot)
        now, now_wall = time.monotonic(), time.time()
        if own is not None and own.tick is not None and self.report.run_started_s is None:
            self.report.run_started_s = now
        own_age = None if own is None else own.age_s(now, now_wall)
        if own is None or own_age is None or own_age > self.options.own_pose_timeout_s:
            self._brake_without_pose(own_age)
            return
        view = self.neighbors.within(
            own.position_in_world,
            self.controller.filter.sensing_radius_m,
            now,
            exclude=self.robot,
            now_wall_s=now_wall,
        )
        if self.options.pose_source == "cells":
            # Only robots the current cell frame has: one that left it is beyond the
            # sensing radius, and its last pose must not linger as a ghost.
            members = self._cell_members(own.position_in_world)
            if members is None:
                # No cell frame yet: its neighbours are unknown, so it must not move.
                self.driver.stop()
                self._publish_status(None, filter_status="awaiting_cell")
                return
            keep = np.array([r in members for r in view.robots], dtype=bool)
            view = NeighborView(
                tuple(r for r, k in zip(view.robots, keep, strict=True) if k),
                view.positions[keep],
                view.ages_s[keep],
            )
        trust = self._trust_in(view.robots, view.ages_s, own_age, now)
        pose = wire.Pose(
            robot=self.robot,
            stamp_s=own.stamp_s,
            frame="world",
            x_m=float(own.position_in_world[0]),
            y_m=float(own.position_in_world[1]),
            theta_rad=own.heading_rad,
            source="sim",
            tick=own.tick,
        )
        await self._step(pose, view.positions, own.tick, trust)

    async def _guarded(self, step: Any) -> None:
        """Run one step; an unexpected exception brakes the robot and is reported, and
        the loop goes on: nothing escapes the control loop."""
        try:
            await step
        except Exception as error:
            self.report.step_errors += 1
            self._last = None
            with contextlib.suppress(Exception):
                self.driver.stop()
            self._note_error(f"step failed, braking: {type(error).__name__}: {error}")
            log.exception("%s: step failed", self.robot)
            with contextlib.suppress(Exception):
                self._publish_status(None, filter_status="error")

    def _brake_without_pose(self, own_age_s: float | None) -> None:
        """Own pose missing or too old: stop the wheels and say so (rate-limited log)."""
        self.driver.stop()
        self._last = None
        self._trust = None
        if own_age_s is None:
            # Never localized yet: idle, not a fault.
            self._publish_status(None)
            return
        self.report.stale_pose_steps += 1
        now = time.monotonic()
        if now - self._stale_pose_logged_s >= 1.0:
            self._stale_pose_logged_s = now
            self._note_error(
                f"own pose is {own_age_s:.2f} s old (limit {self.options.own_pose_timeout_s}"
                " s): braking"
            )
        self._publish_status(None, filter_status="stale_pose", pose_age_s=own_age_s)

    async def _step(
        self,
        own: wire.Pose,
        neighbor_positions: FloatArray,
        tick: int | None,
        trust: NeighborTrust | None = None,
    ) -> None:
        position = np.array([own.x_m, own.y_m])
        with self._lock:
            goal = self._goal
            fresh_goal, self._new_goal = self._new_goal, False
        if fresh_goal:
            self.controller.new_goal()
        if goal is None:
            goal = position  # no goal yet: hold position
        self._trust = trust
        if self.config.filter == "local":
            command = self.controller.step(
                position,
                own.theta_rad,
                goal,
                neighbor_positions,
                None if trust is None else trust.responsibility,
                None if trust is None else trust.safety_distance_m,
                None if trust is None else trust.neighbor_speed_mps,
            )
        else:
            command = await self._step_without_local_filter(position, own.theta_rad, goal, tick)
        self._last = command
        self.report.steps += 1
        self.report.solve_times_s.append(command.solve_time_s)
        if command.status is not FilterStatus.OPTIMAL:
            self.report.infeasible += 1
        single = self.config.dynamics == "single"
        self.driver.send(
            DriveCommand(
                command.v_mps,
                command.omega_radps,
                (float(command.safe[0]), float(command.safe[1])) if single else None,
                tick,
                own.stamp_s,
            )
        )
        self._tick = tick if tick is not None else self._tick + 1
        now = time.monotonic()
        period = self.options.status_period_s
        # Lockstep statuses are the simulator's record of each tick: never skipped.
        if self.options.clock == "lockstep" or period is None or now >= self._next_status_s:
            self._next_status_s = now + (period or 0.0)
            self._publish_status(own, neighbor_positions)

    async def _step_without_local_filter(
        self, position: FloatArray, heading_rad: float, goal: FloatArray, tick: int | None
    ) -> StepCommand:
        """Filter ``none`` (desired passes) or ``central`` (ask the coordinator's QP)."""
        desired, perturbed = self.controller.desired(position, goal)
        if self.config.filter == "none":
            return self.controller.finish(
                desired, desired, heading_rad, FilterStatus.OPTIMAL, 0, 0.0, perturbed
            )
        step_tick = self._tick + 1 if tick is None else tick
        request = wire.DesiredVelocity(
            robot=self.robot,
            stamp_s=time.time(),
            tick=step_tick,
            vx_mps=float(desired[0]),
            vy_mps=float(desired[1]),
        )
        self._desired_publisher.put(request.encode())
        answer = await self._central_answer(step_tick)
        if answer is None:
            self.report.central_timeouts += 1
            self._note_error(f"no safe velocity for tick {step_tick}: braking")
            return self.controller.finish(
                desired, np.zeros(2), heading_rad, FilterStatus.NO_ANSWER, 0, 0.0, perturbed
            )
        return self.controller.finish(
            desired,
            np.array([answer.vx_mps, answer.vy_mps]),
            heading_rad,
            FilterStatus(answer.status),
            answer.active_rows,
            answer.solve_time_s,
            perturbed,
        )

    async def _central_answer(self, tick: int) -> wire.SafeVelocity | None:
        """Lockstep: wait for the answer to ``tick``. Realtime: the newest answer, if it
        is at most two ticks old (the service runs on its own timer)."""
        assert self._safe_arrived is not None
        if self.options.clock == "realtime":
            recent = [k for k in self._safe if k >= tick - 2]
            return self._safe[max(recent)] if recent else None
        deadline = time.monotonic() + self.options.central_timeout_s
        while tick not in self._safe:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._safe_arrived.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._safe_arrived.wait(), timeout=left)
        return self._safe.pop(tick)

    def _publish_status(
        self,
        own: wire.Pose | None,
        neighbor_positions: FloatArray | None = None,
        *,
        filter_status: str | None = None,
        pose_age_s: float | None = None,
    ) -> None:
        command = self._last
        trust = self._trust
        with self._lock:
            goal = self._goal
            report = self.report
            last_error = report.last_error or self.driver.last_error
            decode_errors = report.decode_errors
        min_distance = min_barrier = None
        if own is not None and neighbor_positions is not None and len(neighbor_positions):
            gaps = neighbor_positions - np.array([own.x_m, own.y_m])
            distance = float(np.sqrt((gaps**2).sum(axis=1)).min())
            min_distance = distance
            min_barrier = distance**2 - self.config.safety_distance_m**2
        own_entry = self.neighbors.get(self.robot)
        status = wire.AgentStatus(
            robot=self.robot,
            stamp_s=time.time(),
            tick=self._tick,
            filter_status=filter_status or (command.status.value if command else "idle"),
            active_constraints=command.active_rows if command else 0,
            solve_time_s=command.solve_time_s if command else 0.0,
            neighbors_seen=max(0, len(self.neighbors.robots()) - (own_entry is not None)),
            last_error=last_error[: wire.MAX_TEXT_LEN] if last_error else None,
            desired_vx_mps=float(command.desired[0]) if command else 0.0,
            desired_vy_mps=float(command.desired[1]) if command else 0.0,
            safe_vx_mps=float(command.safe[0]) if command else 0.0,
            safe_vy_mps=float(command.safe[1]) if command else 0.0,
            wheel_left=self.driver.last_duty[0],
            wheel_right=self.driver.last_duty[1],
            infeasible_count=report.infeasible,
            dropped_messages=self.neighbors.out_of_order,
            decode_errors=decode_errors,
            pose_age_s=pose_age_s
            if pose_age_s is not None
            else (own_entry.age_s(time.monotonic(), time.time()) if own_entry else None),
            x_m=own.x_m if own else None,
            y_m=own.y_m if own else None,
            theta_rad=own.theta_rad if own else None,
            goal_x_m=float(goal[0]) if goal is not None else None,
            goal_y_m=float(goal[1]) if goal is not None else None,
            min_neighbor_distance_m=min_distance,
            min_barrier=min_barrier,
            uptime_s=time.monotonic() - self._started,
            deadlock_events=self.controller.deadlock_events,
            stale_neighbors=int(trust.stale.sum()) if trust is not None else 0,
            uncooperative_neighbors=int(trust.uncooperative.sum()) if trust is not None else 0,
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
            with contextlib.suppress(Exception):
                self._status_publisher.undeclare()
            self.driver.close()
