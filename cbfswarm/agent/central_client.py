"""The agent's side of the centralized filter (``--filter central``, the seed's
base-station architecture): publish the desired velocity, wait for the coordinator's
safe velocity, brake without one.

Lockstep: the answer to tick k is awaited (up to a timeout). Realtime: the coordinator
solves on its own timer, so the newest answer is used if it is at most
:data:`MAX_ANSWER_AGE_TICKS` ticks old.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

import zenoh

from cbfswarm import wire
from cbfswarm.agent import bad_input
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
        if not self.lockstep:
            recent = [k for k in self._answers if k >= tick - MAX_ANSWER_AGE_TICKS]
            return self._answers[max(recent)] if recent else None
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
