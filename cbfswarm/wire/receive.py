"""Receiving messages: decode, check against the key and the roster, count what is
dropped. Every process's Zenoh callbacks go through :class:`Receiver`.

A payload can be malformed (the decoder rejects it) or well-formed but wrong for the
receiver: a message on robot X's key that names robot Y, a robot outside the swarm's
roster, a value the receiver's own check refuses (a stamp from the future, a speed
beyond the limit). Each of these is dropped, counted per kind and logged at most once a
second per kind, and never raises: a Zenoh callback must not die on bad input.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Collection
from typing import Any, Protocol, TypeAlias, TypeVar

from cbfswarm.errors import DecodeError
from cbfswarm.wire.keys import parse_robot_key

__all__ = ["Check", "Decoder", "DropLog", "Receiver"]

Check: TypeAlias = Callable[[Any], str | None]
"""A receiver check: the reason a decoded message must be dropped, or ``None``."""


M = TypeVar("M")
M_co = TypeVar("M_co", covariant=True)


class Decoder(Protocol[M_co]):
    """What :meth:`Receiver.decode` needs of a message class: a type tag (for the
    counters) and a strict decoder."""

    @property
    def TYPE_TAG(self) -> str: ...  # noqa: N802 - the message classes' attribute

    def decode(self, payload: bytes) -> M_co: ...


class DropLog:
    """Counts dropped messages per kind and logs them, rate-limited.

    At most one warning per ``period_s`` per kind; a warning says how many drops of that
    kind were not logged since the previous one. Thread-safe (Zenoh callbacks).

    Attributes:
        counts: Drops per kind (``"pose"``, ``"goal"``, ``"sim_tick"``, ``"key"``, ...).
        warnings: Warnings logged so far.
    """

    def __init__(
        self,
        logger: logging.Logger | None = None,
        period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.logger = logger or logging.getLogger("cbfswarm.wire")
        self.period_s = period_s
        self.clock = clock
        self.counts: dict[str, int] = {}
        self.warnings = 0
        self.last_reason: str | None = None
        self._lock = threading.Lock()
        self._last_log_s: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    @property
    def total(self) -> int:
        """Drops of every kind."""
        with self._lock:
            return sum(self.counts.values())

    def drop(self, owner: str, kind: str, reason: str) -> None:
        """Count a dropped ``kind`` message and log it unless one was logged recently."""
        now_s = self.clock()
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            self.last_reason = f"cannot decode {kind} message: {reason}"
            last = self._last_log_s.get(kind)
            if last is not None and now_s - last < self.period_s:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return
            suppressed = self._suppressed.pop(kind, 0)
            self._last_log_s[kind] = now_s
            self.warnings += 1
        since = (
            f" (+{suppressed} more {kind} drops not logged since the last warning)"
            if suppressed
            else ""
        )
        self.logger.warning("%s: dropped a %s message: %s%s", owner, kind, reason[:300], since)


class Receiver:
    """Decodes and checks the samples one process receives.

    Args:
        owner: Who receives (a robot id, ``"simulator"``, ...), for the log.
        logger: Where drops are logged.
        roster: The swarm's robot ids: a message about any other robot is dropped and
            counted. ``None`` accepts every valid id.
        on_drop: Called with the reason of every drop (e.g. to report the last error).
    """

    def __init__(
        self,
        owner: str,
        logger: logging.Logger | None = None,
        roster: Collection[str] | None = None,
        on_drop: Callable[[str], None] | None = None,
    ) -> None:
        self.owner = owner
        self.drops = DropLog(logger)
        self.roster = None if roster is None else frozenset(roster)
        self.on_drop = on_drop

    @property
    def dropped(self) -> int:
        """Messages dropped so far, every kind."""
        return self.drops.total

    def drop(self, kind: str, reason: str, key: object = None) -> None:
        """Count and log one dropped message."""
        self.drops.drop(self.owner, kind, reason if key is None else f"{reason} (on {key})")
        if self.on_drop is not None:
            self.on_drop(f"cannot decode {kind} message: {reason}")

    def stranger(self, robots: Collection[str]) -> str | None:
        """Why messages about ``robots`` are unacceptable (ids outside the roster), or None."""
        if self.roster is None:
            return None
        unknown = sorted(set(robots) - self.roster)
        return f"unknown robot id(s) {unknown[:5]}" if unknown else None

    def key_robot(self, sample: Any, topic: str | None = None) -> str | None:
        """The robot of a per-robot key (checking its topic if given), or None (counted)
        if the key is not one."""
        try:
            key = parse_robot_key(str(sample.key_expr))
            if topic is not None and key.topic != topic:
                raise DecodeError("key", f"unexpected topic {key.topic!r}")
        except DecodeError as error:
            self.drop("key", error.reason, sample.key_expr)
            return None
        return key.robot

    def decode(
        self,
        sample: Any,
        kind: Decoder[M],
        check: Check | None = None,
        *,
        robot_key: bool = False,
    ) -> M | None:
        """The decoded message, or None (dropped, counted, logged).

        Args:
            sample: A Zenoh sample.
            kind: The message class (anything with ``TYPE_TAG`` and ``decode``).
            check: The receiver's own check of the decoded message.
            robot_key: The sample came on a per-robot key: its robot must be the
                message's ``robot`` (and on the roster).
        """
        tag = getattr(kind, "TYPE_TAG", "message")
        try:
            message = kind.decode(sample.payload.to_bytes())
            problem = None
            robot = getattr(message, "robot", None)
            if robot_key:
                key = parse_robot_key(str(sample.key_expr))
                if robot is not None and key.robot != robot:
                    problem = f"message names robot {robot!r} but came on the key of {key.robot!r}"
                elif robot is None:
                    robot = key.robot
            if problem is None and isinstance(robot, str):
                problem = self.stranger((robot,))
            if problem is None and check is not None:
                problem = check(message)
            if problem is not None:
                raise DecodeError(tag, problem)
            return message
        except DecodeError as error:
            self.drop(error.kind, error.reason, sample.key_expr)
        except Exception as error:  # never let a callback die on input
            self.drop(tag, f"{type(error).__name__}: {error}", sample.key_expr)
        return None
