"""The centralized filter as a live service: the seed's base-station architecture.

Agents publish their desired velocities (``desired``); the service solves one QP over
the whole swarm with the robots' poses and answers each robot on ``safe_velocity``. The
agents then map and drive as usual. Clocks:

- ``lockstep``: positions come from the simulator's tick k; the service solves tick k
  once it has every robot's desired velocity for that tick (or after ``gather_s``,
  treating a silent robot's desired velocity as zero).
- ``realtime``: on its own timer, with the latest pose and desired velocity of each
  robot; every answer echoes the tick of the desired velocity it used.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import zenoh

from cbfswarm import wire
from cbfswarm.config import SwarmConfig
from cbfswarm.coordinator.central_cbf import CentralFilter, CentralFilterResult, filter_swarm
from cbfswarm.wire.receive import Limits, Problem, Receiver

__all__ = ["CentralService", "CentralServiceReport"]

log = logging.getLogger("cbfswarm.central")


@dataclass
class CentralServiceReport:
    """Counters of a centralized-filter service run (drops: ``CentralService.receiver``)."""

    solves: int = 0
    incomplete: int = 0
    """Lockstep solves that went ahead without every robot's desired velocity."""
    solve_times_s: list[float] = field(default_factory=list)


class CentralService:
    """Solve the centralized QP for a live swarm (see the module docstring).

    Args:
        session: Zenoh session (owned by the caller).
        swarm: Swarm id.
        robots: The swarm's robot ids, in the order the QP stacks them.
        config: Filter parameters (Ds, gamma, max speed, class-K) and dt.
        clock: ``lockstep`` or ``realtime``.
        gather_s: Lockstep: how long to wait for the desired velocities of a tick.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        robots: Sequence[str],
        config: SwarmConfig,
        clock: Literal["lockstep", "realtime"] = "lockstep",
        gather_s: float = 1.0,
    ) -> None:
        self.session = session
        self.swarm = wire.validate_id("swarm", swarm)
        self.robots = tuple(wire.validate_id("robot", r) for r in robots)
        self.index = {robot: i for i, robot in enumerate(self.robots)}
        self.config = config
        self.clock = clock
        self.gather_s = gather_s
        self.filter = CentralFilter.from_config(config)
        self.report = CentralServiceReport()
        self.receiver = Receiver(
            "central filter", log, self.robots, limits=Limits(max_speed_mps=config.max_speed_mps)
        )
        """Decodes, checks (roster, key, limits: stamps, speeds) and counts what arrives."""
        self._cond = threading.Condition()
        self._desired: dict[int, dict[str, wire.DesiredVelocity]] = {}
        self._latest_desired: dict[str, wire.DesiredVelocity] = {}
        self._poses: dict[str, wire.Pose] = {}
        self._ticks: list[wire.SimTick] = []

    # Zenoh threads: decode, store, notify; never raise.
    def _on_desired(self, sample: zenoh.Sample) -> None:
        message = self.receiver.decode(
            sample, wire.DesiredVelocity, self._desired_problem, robot_key=True
        )
        if message is None:
            return
        with self._cond:
            self._desired.setdefault(message.tick, {})[message.robot] = message
            self._latest_desired[message.robot] = message
            self._cond.notify_all()

    def _desired_problem(self, message: wire.DesiredVelocity) -> Problem | None:
        """A desired velocity beyond any commander's output is bad input (it would only
        distort the QP): commanders saturate its norm to the speed bound."""
        limit = self.config.max_speed_mps * (1.0 + 1e-6)
        if math.hypot(message.vx_mps, message.vy_mps) > limit:
            return Problem(
                "too_fast",
                f"desired velocity ({message.vx_mps:.3g}, {message.vy_mps:.3g}) m/s exceeds "
                f"the speed limit {self.config.max_speed_mps} m/s",
            )
        return None

    def _on_tick(self, sample: zenoh.Sample) -> None:
        tick = self.receiver.decode(sample, wire.SimTick)
        if tick is None:
            return
        with self._cond:
            self._ticks.append(tick)
            self._cond.notify_all()

    def _on_pose(self, sample: zenoh.Sample) -> None:
        pose = self.receiver.decode(sample, wire.Pose, robot_key=True)
        if pose is None:
            return
        with self._cond:
            self._poses[pose.robot] = pose

    def warm_up(self) -> None:
        """Solve once on a made-up two-robot state, so that the first real solve does
        not pay for first calls (compiled kernels, lazy imports): on a loaded machine that
        took seconds, and a stop arriving meanwhile found the solver thread still busy."""
        positions = np.array([[0.0, 0.0], [1.0, 0.0]])
        wanted = np.array([[0.1, 0.0], [-0.1, 0.0]])
        for shares in (False, True):
            filter_swarm(self.filter, self.config, positions, np.zeros(2), wanted, shares)

    def run(self, stop: threading.Event) -> CentralServiceReport:
        """Serve until ``stop`` is set."""
        swarm = self.swarm
        declared = [self.session.declare_subscriber(wire.desired_key(swarm, "*"), self._on_desired)]
        if self.clock == "lockstep":
            declared.append(
                self.session.declare_subscriber(wire.sim_tick_key(swarm), self._on_tick)
            )
        else:
            declared.append(
                self.session.declare_subscriber(wire.pose_key(swarm, "*"), self._on_pose)
            )
        publishers = {
            robot: self.session.declare_publisher(
                wire.safe_velocity_key(swarm, robot),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for robot in self.robots
        }
        try:
            if self.clock == "lockstep":
                self._serve_lockstep(stop, publishers)
            else:
                self._serve_realtime(stop, publishers)
        finally:
            for subscriber in declared:
                subscriber.undeclare()
            for publisher in publishers.values():
                publisher.undeclare()
        return self.report

    def _serve_lockstep(
        self, stop: threading.Event, publishers: dict[str, zenoh.Publisher]
    ) -> None:
        while not stop.is_set():
            with self._cond:
                if not self._ticks:
                    self._cond.wait(0.1)
                    continue
                tick = self._ticks.pop(0)
                deadline = time.monotonic() + self.gather_s
                present = {p.robot for p in tick.poses if p.robot in self.index}
                while not stop.is_set():
                    got = self._desired.get(tick.tick, {})
                    if present <= got.keys() or time.monotonic() > deadline:
                        break
                    self._cond.wait(max(0.0, deadline - time.monotonic()))
                desired = self._desired.pop(tick.tick, {})
                # Older ticks can no longer be answered usefully.
                for stale in [k for k in self._desired if k < tick.tick]:
                    del self._desired[stale]
            if not present <= desired.keys():
                self.report.incomplete += 1
            poses = {p.robot: p for p in tick.poses}
            self._solve_and_answer(
                poses, desired, publishers, {r: tick.tick for r in self.robots}, shares=True
            )

    def _serve_realtime(
        self, stop: threading.Event, publishers: dict[str, zenoh.Publisher]
    ) -> None:
        period = self.config.dt_s
        start = time.monotonic()
        k = 0
        while not stop.wait(max(0.0, start + k * period - time.monotonic())):
            k += 1
            with self._cond:
                poses = dict(self._poses)
                desired = dict(self._latest_desired)
            if not desired:
                continue
            ticks = {robot: message.tick for robot, message in desired.items()}
            self._solve_and_answer(poses, desired, publishers, ticks)

    def _solve_and_answer(
        self,
        poses: dict[str, wire.Pose],
        desired: dict[str, wire.DesiredVelocity],
        publishers: dict[str, zenoh.Publisher],
        ticks: dict[str, int],
        shares: bool = False,
    ) -> None:
        """Solve for the robots with a pose and answer those that asked; with
        ``shares`` (lockstep: every agent certifies against the same solve), each answer
        carries the robot's shares of the pair rows."""
        robots = [r for r in self.robots if r in poses]
        if not robots:
            return
        positions = np.array([[poses[r].x_m, poses[r].y_m] for r in robots], dtype=np.float64)
        headings = np.array([poses[r].theta_rad for r in robots], dtype=np.float64)
        wanted = np.array(
            [
                [desired[r].vx_mps, desired[r].vy_mps] if r in desired else [0.0, 0.0]
                for r in robots
            ],
            dtype=np.float64,
        )
        # The same step as the in-process simulator's (near-identity: look-ahead points).
        result = filter_swarm(self.filter, self.config, positions, headings, wanted, shares)
        self.report.solves += 1
        self.report.solve_times_s.append(result.solve_time_s)
        now = time.time()
        # Realtime: the solve is as old as its oldest pose; an agent may act on it for
        # the hold time from then, and brakes after (lockstep holds one tick exactly).
        valid_until = (
            min(poses[r].stamp_s for r in robots) + self.config.hold_s
            if self.clock == "realtime"
            else None
        )
        for i, robot in enumerate(robots):
            if robot not in ticks or robot not in desired:
                continue
            answer = wire.SafeVelocity(
                robot=robot,
                stamp_s=now,
                tick=ticks[robot],
                vx_mps=float(result.velocities[i, 0]),
                vy_mps=float(result.velocities[i, 1]),
                status=result.status.value,
                active_rows=int(result.active_rows[i]),
                solve_time_s=result.solve_time_s,
                share_rows=_share_rows(result, i) if shares else (),
                valid_until_s=valid_until,
            )
            publishers[robot].put(answer.encode())


def _share_rows(result: CentralFilterResult, index: int) -> tuple[float, ...]:
    """Robot ``index``'s shares as the flat ``(a_x, a_y, b)`` triples of the wire."""
    if result.shares is None:
        return ()
    A, b = result.shares.of_robot(index)
    return tuple(float(x) for x in np.column_stack([A, b]).reshape(-1))
