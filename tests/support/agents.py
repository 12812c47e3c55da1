"""Stand-ins for agents, for tests of the processes that talk to them.

:class:`FakeAgents` plays every agent of a scenario in one Zenoh session: a liveliness
token per robot, a status with the robot's goal for each startup pose (what a simulator
waits for before tick 0), then an answer to each tick (lockstep) or pose (realtime).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from cbfswarm.sim.scenarios import Scenario
from cbfswarm.wire import (
    AgentStatus,
    Pose,
    SimTick,
    WheelCommand,
    alive_key,
    pose_key,
    sim_tick_key,
    status_key,
    wheels_key,
)

_BLOCK = zenoh.CongestionControl.BLOCK

# A reply to one SimTick (or pose): robot -> (command, status), robots left out stay quiet.
Responder = Callable[[SimTick], dict[str, tuple[WheelCommand, AgentStatus]]]


def command(
    robot: str, tick: int | None, vx: float, vy: float, pose_stamp_s: float
) -> WheelCommand:
    """A single-integrator wheel command (vx, vy) answering the pose stamped ``pose_stamp_s``."""
    return WheelCommand(robot, time.time(), 0.0, 0.0, 0.0, 0.0, tick, vx, vy, pose_stamp_s)


def status(
    robot: str, tick: int, goal: tuple[float, float], desired: Any = (0.0, 0.0), safe: Any = None
) -> AgentStatus:
    """An agent's status at ``tick`` with its goal (``safe`` defaults to ``desired``)."""
    safe = desired if safe is None else safe
    return AgentStatus(
        robot=robot,
        stamp_s=time.time(),
        tick=tick,
        filter_status="ok",
        desired_vx_mps=float(desired[0]),
        desired_vy_mps=float(desired[1]),
        safe_vx_mps=float(safe[0]),
        safe_vy_mps=float(safe[1]),
        goal_x_m=float(goal[0]),
        goal_y_m=float(goal[1]),
    )


class FakeAgents:
    """Agents of several robots in one session, driven by Zenoh callbacks.

    Lockstep: answer each SimTick with ``respond``; realtime: answer each pose. Before the
    run, each startup pose is answered with a status carrying the robot's goal.
    """

    def __init__(
        self,
        session: zenoh.Session,
        scenario: Scenario,
        respond: Responder,
        *,
        realtime: bool = False,
        swarm: str = "test",
    ) -> None:
        self.session = session
        self.swarm = swarm
        self.goals = {r: tuple(scenario.goals[i]) for i, r in enumerate(scenario.robot_ids)}
        self.respond = respond
        self.started = threading.Event()
        self.tokens: dict[str, Any] = {}
        self.errors: list[BaseException] = []
        self.subscribers = [
            session.declare_subscriber(pose_key(self.swarm, "*"), self._on_pose),
            session.declare_subscriber(sim_tick_key(self.swarm), self._on_tick),
        ]
        self.realtime = realtime
        for robot in scenario.robot_ids:
            self.tokens[robot] = session.liveliness().declare_token(alive_key(self.swarm, robot))

    def drop(self, robot: str) -> None:
        """The agent of ``robot`` goes away (its liveliness token disappears)."""
        token = self.tokens.pop(robot, None)
        if token is not None:
            token.undeclare()

    def rejoin(self, robot: str) -> None:
        """The agent of ``robot`` is back (its token declared again)."""
        if robot not in self.tokens:
            self.tokens[robot] = self.session.liveliness().declare_token(
                alive_key(self.swarm, robot)
            )

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()
        for robot in list(self.tokens):
            self.drop(robot)

    def _send(self, replies: dict[str, tuple[WheelCommand, AgentStatus]]) -> None:
        for robot, (wheels, agent_status) in replies.items():
            self.session.put(
                wheels_key(self.swarm, robot), wheels.encode(), congestion_control=_BLOCK
            )
            self.session.put(
                status_key(self.swarm, robot), agent_status.encode(), congestion_control=_BLOCK
            )

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            pose = Pose.decode(sample.payload.to_bytes())
            if pose.tick is None and not self.started.is_set():
                if pose.robot in self.tokens:
                    goal = self.goals[pose.robot]
                    self.session.put(
                        status_key(self.swarm, pose.robot), status(pose.robot, 0, goal).encode()
                    )
            elif self.realtime and pose.tick is not None:
                self._send(self.respond(SimTick(pose.tick, 0.0, pose.stamp_s, (pose,))))
        except BaseException as error:  # surfaced by the test, not swallowed by Zenoh
            self.errors.append(error)

    def _on_tick(self, sample: zenoh.Sample) -> None:
        try:
            self.started.set()
            if not self.realtime:
                self._send(self.respond(SimTick.decode(sample.payload.to_bytes())))
        except BaseException as error:
            self.errors.append(error)
