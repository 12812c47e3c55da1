"""An agent's share messages over Zenoh: publish its own, keep the neighbours' latest.

Every agent with adaptive responsibility publishes one
:class:`~cbfswarm.wire.ShareClaims` per tick on its own key
(``cbfswarm/<swarm>/<robot>/shares``: one scalar per exchange neighbour) and subscribes
to every robot's. A message goes through the agent's
:class:`~cbfswarm.wire.receive.Receiver` (decoded strictly; its sender must be the
key's robot and on the roster; values finite and within range: anything else is
dropped and counted); the entries addressed to this robot of the last
:data:`KEPT_TICKS` ticks are kept per sender (a neighbour that stepped ahead has already
sent the next tick's). In lockstep the agent waits (up to ``share_wait_s``) for the messages of
the previous tick from the neighbours it exchanged with; whatever is missing then falls
back (:mod:`cbfswarm.agent.shares`). Faults can be injected into what it publishes.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import Iterable
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm import wire
from cbfswarm.agent.pipeline import RobotController, StepCommand
from cbfswarm.agent.shares import ShareCounters
from cbfswarm.agent.splits import SplitBook
from cbfswarm.agent.staleness import NeighborTrust
from cbfswarm.wire.faults import FaultConfig, FaultInjector
from cbfswarm.wire.messages import MAX_SHARE_CLAIM_M2PS
from cbfswarm.wire.receive import Receiver

__all__ = ["KEPT_TICKS", "ShareLink"]

KEPT_TICKS = 4
"""Ticks of messages kept per sender (the newest and the ones before it)."""
MAX_PENDING_SPLITS = 4096
"""Agreed-split entries held between two steps at most (a flood keeps the newest)."""

FloatArray = NDArray[Any]


class ShareLink:
    """Publishes this robot's share messages and holds the neighbours' latest.

    Args:
        session: The agent's Zenoh session.
        swarm: Swarm id.
        robot: This robot's id.
        receiver: The agent's receiver (decodes, checks and counts).
        faults: Faults injected into the messages this agent publishes (testing).
        book: Realtime: the splits agreed with each neighbour
            (:mod:`cbfswarm.agent.splits`, :meth:`step_agreed`); ``None``: the lockstep
            exchange (:meth:`step`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        robot: str,
        receiver: Receiver,
        faults: FaultConfig | None = None,
        book: SplitBook | None = None,
    ) -> None:
        self.session = session
        self.book = book
        self.swarm = swarm
        self.robot = robot
        self.receiver = receiver
        self._faults = FaultInjector(faults) if faults is not None and faults.active else None
        self._lock = threading.Lock()
        self._latest: dict[str, dict[int, float]] = {}
        self._split_entries: list[tuple[str, float, float]] = []  # (sender, epoch, value)
        self._declared: list[Any] = []
        self._publisher: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._arrived: asyncio.Event | None = None
        self.received = 0
        self.published = 0

    @property
    def fault_stats(self) -> Any:
        """The injector's counters (None without faults)."""
        return None if self._faults is None else self._faults.stats

    def declare(self, loop: asyncio.AbstractEventLoop) -> None:
        """Subscribe to every robot's share key and declare this robot's publisher."""
        self._loop = loop
        self._arrived = asyncio.Event()
        self._declared.append(
            self.session.declare_subscriber(wire.shares_key(self.swarm, "*"), self._on_claims)
        )
        self._publisher = self.session.declare_publisher(
            wire.shares_key(self.swarm, self.robot),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def _on_claims(self, sample: zenoh.Sample) -> None:
        if self.receiver.key_robot(sample, wire.SHARES_TOPIC) is None:
            return  # not a share key (dropped, counted)
        message = self.receiver.decode(sample, wire.ShareClaims, robot_key=True)
        if message is None or message.robot == self.robot:
            return
        q = message.claim_for(self.robot)
        if q is None:
            return
        if message.epochs:
            # Realtime agreed splits: the book takes them on the agent's loop.
            epoch = message.epochs[message.neighbors.index(self.robot)]
            with self._lock:
                self._split_entries.append((message.robot, epoch, q))
                del self._split_entries[:-MAX_PENDING_SPLITS]
                self.received += 1
            return
        with self._lock:
            held = self._latest.setdefault(message.robot, {})
            held[message.tick] = q
            if len(held) > KEPT_TICKS:
                newest = max(held)
                for tick in [t for t in held if t <= newest - KEPT_TICKS]:
                    del held[tick]
            self.received += 1
        if self._loop is not None and self._arrived is not None:
            self._loop.call_soon_threadsafe(self._arrived.set)

    def claims(self, tick: int) -> dict[str, tuple[int, float]]:
        """Neighbour -> (tick, q) of its message tagged ``tick`` if it is in, else of
        the newest one it sent this robot (then treated as stale)."""
        with self._lock:
            return {
                sender: (tick, held[tick]) if tick in held else (newest, held[newest])
                for sender, held in self._latest.items()
                if held
                for newest in (max(held),)
            }

    def _missing(self, senders: Iterable[str], tick: int) -> list[str]:
        with self._lock:
            return [s for s in senders if tick not in self._latest.get(s, {})]

    async def wait_for(self, senders: Iterable[str], tick: int, timeout_s: float) -> bool:
        """Wait until every sender's message tagged ``tick`` (or newer) is in, at most
        ``timeout_s``; whether all came."""
        senders = list(senders)
        deadline = time.monotonic() + timeout_s
        while self._missing(senders, tick):
            remaining = deadline - time.monotonic()
            if remaining <= 0.0 or self._arrived is None:
                return False
            self._arrived.clear()
            if not self._missing(senders, tick):
                break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._arrived.wait(), remaining)
        return True

    async def step(
        self,
        controller: RobotController,
        tick: int,
        own: tuple[FloatArray, float, FloatArray],
        neighbors: tuple[tuple[str, ...], FloatArray, NeighborTrust | None],
        wait_s: float | None,
    ) -> StepCommand:
        """One step with adaptive responsibility: wait (lockstep: ``wait_s``) for the
        neighbours' messages of the previous tick, step, publish this tick's (before the
        wheel command, so they are on their way before the simulator's next tick).

        Args:
            controller: The agent's control step (its ``shares`` set).
            tick: The tick (the simulator's).
            own: (position (m), heading (rad), goal (m)).
            neighbors: (ids, positions (k, 2) in m, the stale-data rule's verdicts).
            wait_s: Lockstep wait (s); ``None``: realtime, use what has arrived.
        """
        assert controller.shares is not None
        if wait_s is not None:
            await self.wait_for(controller.shares.expected(tick), tick - 1, wait_s)
        position, heading, goal = own
        ids, positions, trust = neighbors
        command, shared = controller.step_shared(
            tick,
            position,
            heading,
            goal,
            ids,
            positions,
            self.claims(tick - 1),
            trust,
            lockstep=wait_s is not None,
        )
        self.publish(tick, shared.claims)
        return command

    def take_splits(self) -> list[tuple[str, float, float]]:
        """Realtime: the agreed-split entries received since the last call, addressed to
        this robot: (sender, epoch, value), in arrival order."""
        with self._lock:
            entries, self._split_entries = self._split_entries, []
        return entries

    def counters(self, controller: RobotController) -> ShareCounters:
        """What the exchange counted, for the status (the book's, or the lockstep
        exchange's)."""
        if self.book is not None:
            return self.book.share_counters()
        assert controller.shares is not None
        return controller.shares.counters

    def step_agreed(
        self,
        controller: RobotController,
        own: tuple[FloatArray, float, FloatArray],
        neighbors: tuple[tuple[str, ...], FloatArray, NeighborTrust, FloatArray | None],
        tick: int,
    ) -> StepCommand:
        """A realtime step with agreed splits (:mod:`cbfswarm.agent.splits`): take what
        arrived, step with each cooperating neighbour's agreed fraction of its row, then
        publish this step's proposals and acknowledgements."""
        book = self.book
        assert book is not None, "agreed splits need a book"
        for sender, epoch, value in self.take_splits():
            book.receive(sender, epoch, value)
        position, heading, goal = own
        ids, positions, trust, headings = neighbors
        cooperating = np.flatnonzero(~np.asarray(trust.uncooperative, dtype=bool))
        for k in np.flatnonzero(trust.uncooperative):
            book.forget(ids[k])  # taken alone; agree again once it cooperates
        terms = trust.terms
        shares = terms.responsibility.copy()
        shares[cooperating] = book.fractions([ids[k] for k in cooperating])
        command = controller.step(
            position, heading, goal, positions, terms.with_responsibility(shares), headings
        )
        entries = book.outgoing(
            time.time(),
            position,
            command.desired,
            [ids[k] for k in cooperating],
            positions[cooperating],
            trust.safety_distance_m[cooperating],
        )
        self.publish(tick, [(e.neighbor, e.value) for e in entries], [e.epoch_s for e in entries])
        return command

    def publish(
        self,
        tick: int,
        claims: Iterable[tuple[str, float]],
        epochs: Iterable[float] | None = None,
    ) -> None:
        """Send this tick's messages (one scalar per exchange neighbour, with its epoch
        for agreed splits; a value out of the wire's range is left out: its neighbour
        then falls back, or keeps its agreement)."""
        pairs = list(claims)
        stamps = list(epochs) if epochs is not None else [None] * len(pairs)
        entries = [
            (r, q, e)
            for (r, q), e in zip(pairs, stamps, strict=True)
            if math.isfinite(q) and abs(q) <= MAX_SHARE_CLAIM_M2PS
        ]
        payload = wire.ShareClaims(
            robot=self.robot,
            tick=tick,
            stamp_s=time.time(),
            neighbors=tuple(robot for robot, _, _ in entries),
            claims=tuple(q for _, q, _ in entries),
            epochs=() if epochs is None else tuple(float(e) for _, _, e in entries),  # type: ignore[arg-type]
        ).encode()
        publisher = self._publisher
        if publisher is None:
            return
        self.published += 1
        if self._faults is None:
            publisher.put(payload)
        else:
            self._faults.put(lambda: publisher.put(payload))

    def close(self) -> None:
        """Undeclare everything; faults in flight are lost."""
        for declared in reversed(self._declared):
            with contextlib.suppress(Exception):
                declared.undeclare()
        self._declared.clear()
        if self._publisher is not None:
            with contextlib.suppress(Exception):
                self._publisher.undeclare()
            self._publisher = None
        if self._faults is not None:
            self._faults.close()
