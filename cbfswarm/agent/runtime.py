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
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm import protocol
from cbfswarm.agent.drivers import SimWheelDriver, WheelDriver
from cbfswarm.agent.neighbors import NeighborTable
from cbfswarm.agent.pipeline import RobotController, StepCommand
from cbfswarm.cbf import FilterStatus
from cbfswarm.errors import DecodeError
from cbfswarm.sim.runner import SimConfig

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
        clock: ``lockstep`` (answer the simulator's ticks) or ``realtime`` (own timer).
        rate_hz: Realtime control rate (Hz); default 1 / dt.
        arena_half_size_m: Goals farther than this from the origin on either axis are
            rejected (m).
        central_timeout_s: With ``filter = "central"`` in lockstep: how long to wait for
            the coordinator's safe velocity before braking (s).
        pose_source: ``poses`` (one message per robot on its pose key, as a mocap relay
            publishes them) or ``frames`` (the simulator's tick message with every
            pose at once: one message per tick instead of N, so N agents cost the
            publisher N deliveries per tick instead of N^2).
    """

    robot: str
    swarm: str
    clock: Clock = "lockstep"
    rate_hz: float | None = None
    arena_half_size_m: float = 100.0
    central_timeout_s: float = 2.0
    pose_source: Literal["poses", "frames"] = "poses"


@dataclass
class AgentReport:
    """Counters of a finished agent run."""

    steps: int = 0
    infeasible: int = 0
    decode_errors: int = 0
    goals_accepted: int = 0
    goals_rejected: int = 0
    central_timeouts: int = 0
    """Steps braked because the centralized filter's answer did not come in time."""
    last_error: str | None = None
    solve_times_s: list[float] = field(default_factory=list)


class Agent:
    """One robot's agent. ``await agent.run(stop)`` until ``stop`` is set."""

    def __init__(
        self,
        options: AgentOptions,
        config: SimConfig,
        session: zenoh.Session,
        driver: WheelDriver | None = None,
    ) -> None:
        self.options = options
        self.config = config
        self.session = session
        self.robot = protocol.validate_id("robot", options.robot)
        self.swarm = protocol.validate_id("swarm", options.swarm)
        self.driver = driver or SimWheelDriver(session, self.swarm, self.robot)
        self.controller = RobotController(config, self.robot)
        self.neighbors = NeighborTable()
        self.report = AgentReport()
        self._lock = threading.Lock()
        self._goal: FloatArray | None = None
        self._new_goal = False
        self._started = time.monotonic()
        self._last: StepCommand | None = None
        self._tick = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ticks: asyncio.Queue[protocol.SimTick] | None = None
        self._safe: dict[int, protocol.SafeVelocity] = {}
        self._safe_arrived: asyncio.Event | None = None
        self._desired_publisher: Any = None
        self._declared: list[Any] = []

    # ----------------------------------------------------------------- callbacks
    def _decode(self, kind: type[Any], sample: zenoh.Sample) -> Any | None:
        try:
            return kind.decode(sample.payload.to_bytes())
        except DecodeError as error:
            with self._lock:
                self.report.decode_errors += 1
                self.report.last_error = str(error)
            return None

    def _on_pose(self, sample: zenoh.Sample) -> None:
        pose = self._decode(protocol.Pose, sample)
        if pose is None:
            return
        try:
            key_robot = protocol.parse_robot_key(str(sample.key_expr)).robot
        except DecodeError:
            key_robot = None
        if key_robot != pose.robot:
            with self._lock:
                self.report.decode_errors += 1
                self.report.last_error = f"pose for {pose.robot!r} on key {sample.key_expr}"
            return
        self.neighbors.update(pose, time.monotonic())

    def _on_goal(self, sample: zenoh.Sample) -> None:
        goal = self._decode(protocol.Goal, sample)
        if goal is None:
            return
        limit = self.options.arena_half_size_m
        if goal.robot != self.robot:
            accepted, reason = False, f"goal is for {goal.robot!r}, this is {self.robot!r}"
        elif abs(goal.x_m) > limit or abs(goal.y_m) > limit:
            accepted, reason = (
                False,
                f"goal ({goal.x_m}, {goal.y_m}) is outside the arena (+/-{limit} m)",
            )
        else:
            accepted, reason = True, ""
        with self._lock:
            if accepted:
                self._goal = np.array([goal.x_m, goal.y_m])
                self._new_goal = True
                self.report.goals_accepted += 1
            else:
                self.report.goals_rejected += 1
                self.report.last_error = reason
        ack = protocol.GoalAck(
            robot=self.robot,
            accepted=accepted,
            reason=reason,
            stamp_s=time.time(),
            issuer=goal.issuer,
            goal_stamp_s=goal.stamp_s,
        )
        self.session.put(protocol.goal_ack_key(self.swarm, self.robot), ack.encode())

    def _on_safe(self, sample: zenoh.Sample) -> None:
        answer = self._decode(protocol.SafeVelocity, sample)
        if answer is None or answer.robot != self.robot or self._loop is None:
            return
        self._loop.call_soon_threadsafe(self._store_safe, answer)

    def _store_safe(self, answer: protocol.SafeVelocity) -> None:
        self._safe[answer.tick] = answer
        for old in [k for k in self._safe if k < answer.tick - 2]:
            del self._safe[old]
        if self._safe_arrived is not None:
            self._safe_arrived.set()

    def _on_tick(self, sample: zenoh.Sample) -> None:
        tick = self._decode(protocol.SimTick, sample)
        if tick is None or self._loop is None or self._ticks is None:
            return
        self._loop.call_soon_threadsafe(self._ticks.put_nowait, tick)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        frame = self._decode(protocol.SimTick, sample)
        if frame is None:
            return
        now = time.monotonic()
        for pose in frame.poses:
            self.neighbors.update(pose, now)

    # ---------------------------------------------------------------- main loop
    async def run(self, stop: asyncio.Event) -> AgentReport:
        """Run the control loop until ``stop`` is set; brakes before returning."""
        self._loop = asyncio.get_running_loop()
        self._ticks = asyncio.Queue()
        swarm = self.swarm
        self._declared = [
            self.session.declare_subscriber(protocol.goal_key(swarm, self.robot), self._on_goal),
        ]
        if self.options.pose_source == "poses":
            self._declared.append(
                self.session.declare_subscriber(protocol.pose_key(swarm, "*"), self._on_pose)
            )
        if self.options.clock == "lockstep":
            self._declared.append(
                self.session.declare_subscriber(protocol.sim_tick_key(swarm), self._on_tick)
            )
        elif self.options.pose_source == "frames":
            self._declared.append(
                self.session.declare_subscriber(protocol.sim_tick_key(swarm), self._on_frame)
            )
        self._safe_arrived = asyncio.Event()
        if self.config.filter == "central":
            self._declared.append(
                self.session.declare_subscriber(
                    protocol.safe_velocity_key(swarm, self.robot), self._on_safe
                )
            )
            self._desired_publisher = self.session.declare_publisher(
                protocol.desired_key(swarm, self.robot),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self._declared.append(self._desired_publisher)
        # Lockstep: a dropped status or command stalls a tick; block instead of dropping.
        self._status_publisher = self.session.declare_publisher(
            protocol.status_key(swarm, self.robot),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        # The token last: whoever sees it may rely on every subscription above.
        self._declared.append(
            self.session.liveliness().declare_token(protocol.alive_key(swarm, self.robot))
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
                await self._step_from_tick(tick)
        finally:
            stopping.cancel()

    async def _step_from_tick(self, tick: protocol.SimTick) -> None:
        now = time.monotonic()
        own: protocol.Pose | None = None
        others = []
        for pose in tick.poses:
            self.neighbors.update(pose, now)
            if pose.robot == self.robot:
                own = pose
            else:
                others.append((pose.x_m, pose.y_m))
        if own is None:
            self._note_error(f"tick {tick.tick} has no pose of {self.robot}")
            return
        neighbor_positions = np.array(others, dtype=np.float64).reshape(-1, 2)
        await self._step(own, neighbor_positions, tick.tick)

    async def _run_realtime(self, stop: asyncio.Event) -> None:
        period = 1.0 / (self.options.rate_hz or 1.0 / self.config.dt_s)
        start = time.monotonic()
        k = 0
        while not stop.is_set():
            k += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(
                    stop.wait(), timeout=max(0.0, start + k * period - time.monotonic())
                )
            if stop.is_set():
                break
            own = self.neighbors.get(self.robot)
            if own is None:
                self._publish_status(None)
                continue
            view = self.neighbors.within(
                own.position_in_world,
                self.controller.filter.sensing_radius_m,
                time.monotonic(),
                exclude=self.robot,
            )
            pose = protocol.Pose(
                robot=self.robot,
                stamp_s=own.stamp_s,
                frame="world",
                x_m=float(own.position_in_world[0]),
                y_m=float(own.position_in_world[1]),
                theta_rad=own.heading_rad,
                source="sim",
                tick=own.tick,
            )
            await self._step(pose, view.positions, own.tick)

    async def _step(
        self, own: protocol.Pose, neighbor_positions: FloatArray, tick: int | None
    ) -> None:
        position = np.array([own.x_m, own.y_m])
        with self._lock:
            goal = self._goal
            fresh_goal, self._new_goal = self._new_goal, False
        if fresh_goal:
            self.controller.new_goal()
        if goal is None:
            goal = position  # no goal yet: hold position
        if self.config.filter == "local":
            command = self.controller.step(position, own.theta_rad, goal, neighbor_positions)
        else:
            command = await self._step_without_local_filter(position, own.theta_rad, goal, tick)
        self._last = command
        self.report.steps += 1
        self.report.solve_times_s.append(command.solve_time_s)
        if command.status is not FilterStatus.OPTIMAL:
            self.report.infeasible += 1
        single = self.config.dynamics == "single"
        self.driver.send(
            protocol.WheelCommand(
                robot=self.robot,
                stamp_s=time.time(),
                left=command.left,
                right=command.right,
                v_mps=command.v_mps,
                omega_radps=command.omega_radps,
                tick=tick,
                vx_mps=float(command.safe[0]) if single else None,
                vy_mps=float(command.safe[1]) if single else None,
                pose_stamp_s=own.stamp_s,
            )
        )
        self._tick = tick if tick is not None else self._tick + 1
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
        request = protocol.DesiredVelocity(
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

    async def _central_answer(self, tick: int) -> protocol.SafeVelocity | None:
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
        self, own: protocol.Pose | None, neighbor_positions: FloatArray | None = None
    ) -> None:
        command = self._last
        with self._lock:
            goal = self._goal
            report = self.report
            last_error = report.last_error
            decode_errors = report.decode_errors
        min_distance = min_barrier = None
        if own is not None and neighbor_positions is not None and len(neighbor_positions):
            gaps = neighbor_positions - np.array([own.x_m, own.y_m])
            distance = float(np.sqrt((gaps**2).sum(axis=1)).min())
            min_distance = distance
            min_barrier = distance**2 - self.config.safety_distance_m**2
        own_entry = self.neighbors.get(self.robot)
        status = protocol.AgentStatus(
            robot=self.robot,
            stamp_s=time.time(),
            tick=self._tick,
            filter_status=command.status.value if command else "idle",
            active_constraints=command.active_rows if command else 0,
            solve_time_s=command.solve_time_s if command else 0.0,
            neighbors_seen=max(0, len(self.neighbors.robots()) - (own_entry is not None)),
            last_error=last_error[: protocol.MAX_TEXT_LEN] if last_error else None,
            desired_vx_mps=float(command.desired[0]) if command else 0.0,
            desired_vy_mps=float(command.desired[1]) if command else 0.0,
            safe_vx_mps=float(command.safe[0]) if command else 0.0,
            safe_vy_mps=float(command.safe[1]) if command else 0.0,
            wheel_left=command.left if command else 0.0,
            wheel_right=command.right if command else 0.0,
            infeasible_count=report.infeasible,
            dropped_messages=self.neighbors.out_of_order,
            decode_errors=decode_errors,
            pose_age_s=own_entry.age_s(time.monotonic()) if own_entry else None,
            x_m=own.x_m if own else None,
            y_m=own.y_m if own else None,
            theta_rad=own.theta_rad if own else None,
            goal_x_m=float(goal[0]) if goal is not None else None,
            goal_y_m=float(goal[1]) if goal is not None else None,
            min_neighbor_distance_m=min_distance,
            min_barrier=min_barrier,
            uptime_s=time.monotonic() - self._started,
            deadlock_events=self.controller.deadlock_events,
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
