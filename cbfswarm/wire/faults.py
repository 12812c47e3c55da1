"""Fault injection for publications: lost, late, jittered and reordered messages.

A :class:`FaultInjector` sits between a process and its Zenoh publishers. Each message
handed to :meth:`FaultInjector.put` is dropped with probability ``drop``, or delivered
after ``delay_ms`` plus a uniform jitter in ``[0, jitter_ms)``; messages whose jittered
delivery times cross arrive out of order, as over a congested wireless link. Delayed
messages go out from one background thread, in order of their delivery time.

The simulator applies it to what it publishes (poses, frames, ticks: the "motion
capture" link) and each agent to its wheel commands (the "radio" link), from the CLI
flags ``--drop``, ``--delay-ms``, ``--jitter-ms`` and ``--fault-seed``.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from cbfswarm.errors import InvalidParameterError

__all__ = ["FaultConfig", "FaultInjector", "FaultStats"]

log = logging.getLogger("cbfswarm.wire.faults")


@dataclass(frozen=True)
class FaultConfig:
    """What goes wrong with each publication.

    Attributes:
        drop: Probability that a message is lost, in [0, 1).
        delay_ms: Fixed delay added to every message that is not lost (ms).
        jitter_ms: Extra uniform delay in [0, jitter_ms) per message (ms); messages can
            overtake each other when it exceeds their spacing.
        seed: Seed of the random draws (``None``: from the OS).
    """

    drop: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    seed: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop < 1.0:
            raise InvalidParameterError("drop", self.drop, "must be in [0, 1)")
        for name in ("delay_ms", "jitter_ms"):
            value = getattr(self, name)
            if not 0.0 <= value < 60_000.0:
                raise InvalidParameterError(name, value, "must be in [0, 60000) ms")

    @property
    def active(self) -> bool:
        """Whether any fault is configured."""
        return self.drop > 0.0 or self.delay_ms > 0.0 or self.jitter_ms > 0.0


@dataclass
class FaultStats:
    """Counters of an injector.

    Attributes:
        offered: Messages handed to :meth:`FaultInjector.put`.
        dropped: Messages lost on purpose.
        delayed: Messages delivered late (delay or jitter > 0).
        reordered: Deliveries that went out before a message offered earlier.
        failed: Deliveries whose put raised (e.g. the session closed meanwhile).
    """

    offered: int = 0
    dropped: int = 0
    delayed: int = 0
    reordered: int = 0
    failed: int = 0


class FaultInjector:
    """Applies a :class:`FaultConfig` to ``put`` calls. Thread-safe; :meth:`close` it."""

    def __init__(self, config: FaultConfig) -> None:
        self.config = config
        self.stats = FaultStats()
        self._random = random.Random(config.seed)
        self._cond = threading.Condition()
        self._queue: list[tuple[float, int, Callable[[], object]]] = []
        self._sequence = itertools.count()
        self._last_sent_sequence = -1
        self._closed = False
        self._thread: threading.Thread | None = None

    def put(self, send: Callable[[], object]) -> None:
        """Deliver ``send()`` (one publication) now, later, or never."""
        config = self.config
        with self._cond:
            self.stats.offered += 1
            if self._closed:
                return
            if config.drop > 0.0 and self._random.random() < config.drop:
                self.stats.dropped += 1
                return
            delay_s = 1e-3 * (config.delay_ms + config.jitter_ms * self._random.random())
            sequence = next(self._sequence)
            if delay_s <= 0.0:
                self._mark_sent(sequence)
                immediate = True
            else:
                immediate = False
                self.stats.delayed += 1
                heapq.heappush(self._queue, (time.monotonic() + delay_s, sequence, send))
                if self._thread is None:
                    self._thread = threading.Thread(
                        target=self._deliver_loop, name="fault-injector", daemon=True
                    )
                    self._thread.start()
                self._cond.notify()
        if immediate:
            self._send(send)

    def _mark_sent(self, sequence: int) -> None:
        if sequence < self._last_sent_sequence:
            self.stats.reordered += 1
        self._last_sent_sequence = max(self._last_sent_sequence, sequence)

    def _send(self, send: Callable[[], object]) -> None:
        try:
            send()
        except Exception as error:  # a closed session must not kill the caller
            with self._cond:
                self.stats.failed += 1
            log.debug("delayed put failed: %s", error)

    def _deliver_loop(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (
                    not self._queue or self._queue[0][0] > time.monotonic()
                ):
                    timeout = self._queue[0][0] - time.monotonic() if self._queue else None
                    self._cond.wait(timeout)
                if self._closed:
                    return
                _, sequence, send = heapq.heappop(self._queue)
                self._mark_sent(sequence)
            self._send(send)

    def close(self) -> None:
        """Stop delivering; messages still in flight are lost (as on a dead link)."""
        with self._cond:
            self._closed = True
            self._queue.clear()
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
