"""The agent's side of the centralized filter (``--filter central``, the seed's
base-station architecture): publish the desired velocity, wait for the coordinator's
safe velocity, brake without one.

Lockstep: the answer to tick k is awaited (up to a timeout). Realtime: the coordinator
solves on its own timer, so the newest answer is used if it is at most
:data:`MAX_ANSWER_AGE_TICKS` ticks old, and certified against the agent's own half rows
(:meth:`CentralClient.finish`): it was solved on poses of mixed ages, before this robot
and its neighbours moved on.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm import wire
from cbfswarm.agent.pipeline import RobotController, StepCommand
from cbfswarm.agent.rows import RobotRows
from cbfswarm.agent.runtime import bad_input
from cbfswarm.cbf import FilterStatus
from cbfswarm.wire.receive import Receiver

__all__ = ["MAX_ANSWER_AGE_TICKS", "CentralClient"]

MAX_ANSWER_AGE_TICKS = 2
"""Realtime: an answer for a tick older than this many ticks is not used."""


class CentralClient:
    """Asks the coordinator's centralized QP for this robot's safe velocity.

    Args:
        session: The agent's Zenoh session.
        swarm: Swarm id.
        robot: This robot's id.
        receiver: The agent's receiver (drops are counted with its other input).
        max_speed_mps: The speed bound an answer must respect.
        lockstep: Wait for the answer to each tick (else use the newest recent one).
        timeout_s: Lockstep: how long to wait for an answer before braking.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        robot: str,
        receiver: Receiver,
        max_speed_mps: float,
        lockstep: bool,
        timeout_s: float,
    ) -> None:
        self.session = session
        self.swarm = swarm
        self.robot = robot
        self.receiver = receiver
        self.max_speed_mps = max_speed_mps
        self.lockstep = lockstep
        self.timeout_s = timeout_s
        self.last_tick = 0
        """The agent's last step (answers far ahead of it are dropped)."""
        self.valid_until_s: float | None = None
        """The deadline of the answer :meth:`ask` returned last (``None``: none)."""
        self.expired = 0
        """Realtime: answers not used because their ``valid_until_s`` had passed."""
        self._answers: dict[int, wire.SafeVelocity] = {}
        self._arrived: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._publisher: Any = None
        self._subscriber: Any = None

    def declare(self, loop: asyncio.AbstractEventLoop) -> None:
        """Subscribe to this robot's answers and declare the request publisher."""
        self._loop = loop
        self._arrived = asyncio.Event()
        self._subscriber = self.session.declare_subscriber(
            wire.safe_velocity_key(self.swarm, self.robot), self._on_answer
        )
        # A lost request stalls a lockstep tick: block instead of dropping.
        self._publisher = self.session.declare_publisher(
            wire.desired_key(self.swarm, self.robot),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def _on_answer(self, sample: zenoh.Sample) -> None:
        answer = self.receiver.decode(
            sample,
            wire.SafeVelocity,
            lambda a: bad_input.safe_velocity_problem(
                a, self.robot, self.max_speed_mps, self.last_tick
            ),
        )
        if answer is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self._store, answer)

    def _store(self, answer: wire.SafeVelocity) -> None:
        self._answers[answer.tick] = answer
        for old in [k for k in self._answers if k < answer.tick - MAX_ANSWER_AGE_TICKS]:
            del self._answers[old]
        if self._arrived is not None:
            self._arrived.set()

    async def ask(self, tick: int, vx_mps: float, vy_mps: float) -> wire.SafeVelocity | None:
        """Publish the desired velocity for ``tick`` and return the answer (None: none in
        time, the robot must brake)."""
        request = wire.DesiredVelocity(
            robot=self.robot, stamp_s=time.time(), tick=tick, vx_mps=vx_mps, vy_mps=vy_mps
        )
        self._publisher.put(request.encode())
        self.valid_until_s = None
        if not self.lockstep:
            recent = [k for k in self._answers if k >= tick - MAX_ANSWER_AGE_TICKS]
            if not recent:
                return None
            answer = self._answers[max(recent)]
            if answer.valid_until_s is not None and answer.valid_until_s <= time.time():
                self.expired += 1  # solved on poses too old to act on: brake
                return None
            self.valid_until_s = answer.valid_until_s
            return answer
        assert self._arrived is not None
        deadline = time.monotonic() + self.timeout_s
        while tick not in self._answers:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._arrived.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._arrived.wait(), timeout=left)
        return self._answers.pop(tick)

    def close(self) -> None:
        """Undeclare the subscription and the publisher."""
        for declared in (self._subscriber, self._publisher):
            if declared is not None:
                with contextlib.suppress(Exception):
                    declared.undeclare()
        self._subscriber = self._publisher = None

    async def step(
        self,
        controller: RobotController,
        tick: int,
        desired: NDArray[np.float64],
        heading_rad: float,
        perturbed: bool,
        own_rows: RobotRows,
    ) -> tuple[StepCommand, bool]:
        """Ask for ``tick``'s safe velocity and :meth:`finish` the step with it; and
        whether an answer came (without one the robot brakes)."""
        answer = await self.ask(tick, float(desired[0]), float(desired[1]))
        command = self.finish(controller, answer, desired, heading_rad, perturbed, own_rows)
        return command, answer is not None

    def finish(
        self,
        controller: RobotController,
        answer: wire.SafeVelocity | None,
        desired: NDArray[np.float64],
        heading_rad: float,
        perturbed: bool,
        own_rows: RobotRows,
    ) -> StepCommand:
        """The step with the coordinator's answer (``None``: brake), certified against
        this robot's rows: in lockstep, a unicycle's shares of the very solve it got; in
        realtime, where the coordinator solved on poses of mixed ages up to
        :data:`MAX_ANSWER_AGE_TICKS` ago, its own half rows from its own (predicted) view,
        for both robot models (``own_rows``)."""
        config = controller.config
        rows: RobotRows | None = own_rows
        if self.lockstep:
            rows = own_rows if config.certified else None
            if config.certified and answer is not None and answer.share_rows:
                shares = np.array(answer.share_rows, dtype=np.float64).reshape(-1, 3)
                rows = RobotRows.of_pairs(
                    shares[:, :2], shares[:, 2], own_rows.limit, config.safety_distance_m
                )
        if answer is None:
            return controller.finish(
                desired=desired,
                safe=np.zeros(2),
                heading_rad=heading_rad,
                status=FilterStatus.NO_ANSWER,
                active_rows=0,
                solve_time_s=0.0,
                perturbed=perturbed,
                rows=rows,
            )
        return controller.finish(
            desired=desired,
            safe=np.array([answer.vx_mps, answer.vy_mps]),
            heading_rad=heading_rad,
            status=FilterStatus(answer.status),
            active_rows=answer.active_rows,
            solve_time_s=answer.solve_time_s,
            perturbed=perturbed,
            rows=rows,
        )
