"""Receiving messages: decode, check against the key, the roster and the receiver's
limits, count what is dropped. Every process's Zenoh callbacks go through
:class:`Receiver`.

A payload can be malformed (the decoder rejects it) or well-formed but wrong for the
receiver: a message on robot X's key that names robot Y, a robot outside the swarm's
roster, a frame bigger than this swarm's roster can fill, a field beyond the
receiver's :class:`Limits` (a stamp from the future, a position outside the arena, a
speed beyond the configured limit: one rule per field *role*, declared with the field
in :mod:`cbfswarm.wire.messages`), or a value the receiver's own check refuses. Each of
these is dropped, counted per kind and per reason (:attr:`DropLog.reasons`, e.g.
``"sim_tick/future_stamp"``) and logged at most once a second per kind, and never
raises: a Zenoh callback must not die on bad input.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Collection
from typing import Any, Protocol, TypeAlias, TypeVar

from cbfswarm.errors import DecodeError
from cbfswarm.wire.checks import MAX_FUTURE_STAMP_S, MAX_HOLD_S, describe
from cbfswarm.wire.keys import parse_robot_key
from cbfswarm.wire.messages import SimTick, sim_tick_payload_limit
from cbfswarm.wire.schema import MessageBase

__all__ = [
    "SPEED_TOLERANCE",
    "Check",
    "Decoder",
    "DropLog",
    "Limits",
    "Problem",
    "Receiver",
]

SPEED_TOLERANCE = 1e-3
"""Relative slack on a configured speed limit (solver tolerances)."""


@dataclasses.dataclass(frozen=True, slots=True)
class Problem:
    """Why a decoded message is dropped.

    Attributes:
        category: Short, stable name of the rule (``future_stamp``, ``outside_arena``,
            ``too_fast``, ``jump``, ``roster``, ``key``, ``too_big``, ...): the counter
            key in :attr:`DropLog.reasons` is ``"<kind>/<category>"``.
        text: One line for the log and ``last_error``.
    """

    category: str
    text: str

    def __str__(self) -> str:
        return self.text


Check: TypeAlias = Callable[[Any], "str | Problem | None"]
"""A receiver check: why a decoded message must be dropped (a :class:`Problem`, or a
plain reason, counted as category ``check``), or ``None``."""


@dataclasses.dataclass(frozen=True, slots=True)
class Limits:
    """The per-field range rules of one receiver, on top of the protocol's own bounds.

    Each field of a message declares a *role* with its check (``stamp``, ``position``,
    ``goal``, ``speed``; :class:`cbfswarm.wire.checks.CheckInfo`); this applies the
    receiver's limit for each role to every field that has it, nested poses included.

    Attributes:
        max_future_stamp_s: Stamps more than this far ahead of the receiver's wall clock
            are rejected (the clock-skew bound, s).
        arena_half_size_m: Goals with ``|x|`` or ``|y|`` beyond this are rejected (m);
            ``None``: no arena.
        position_margin_m: Positions of robots may be this far outside the arena (m):
            a robot just outside it can still be within sensing range of one inside.
        max_speed_mps: Speeds beyond this (+ :data:`SPEED_TOLERANCE`) are rejected
            (m/s); ``None``: only the protocol's bound.
    """

    max_future_stamp_s: float = MAX_FUTURE_STAMP_S
    arena_half_size_m: float | None = None
    position_margin_m: float = 0.0
    max_speed_mps: float | None = None

    def problem(self, message: object, now_s: float | None = None) -> Problem | None:
        """The first field of ``message`` (or of a pose nested in it) beyond a limit."""
        if not isinstance(message, MessageBase):
            return None
        now = time.time() if now_s is None else now_s
        return self._problem(message, now, "")

    def _problem(self, message: MessageBase, now_s: float, where: str) -> Problem | None:
        for attr, wire_key, role in _roles(type(message)):
            value = getattr(message, attr)
            if value is None:
                continue
            if role == "nested":
                for item in value:
                    robot = getattr(item, "robot", "?")
                    nested = self._problem(item, now_s, f"pose of {robot!r}: ")
                    if nested is not None:
                        return nested
                continue
            broken = self._field(role, value, now_s)
            if broken is not None:
                category, rule = broken
                return Problem(category, f"{where}field {wire_key!r} ({attr}) {rule}")
        return None

    def _field(self, role: str, value: float, now_s: float) -> tuple[str, str] | None:
        if role == "stamp":
            if value > now_s + self.max_future_stamp_s:
                return (
                    "future_stamp",
                    f"= {value:.3f} s is {value - now_s:.3g} s ahead of this clock (clock-skew "
                    f"bound {self.max_future_stamp_s:g} s)",
                )
        elif role == "deadline":
            if value > now_s + self.max_future_stamp_s + MAX_HOLD_S:
                return (
                    "far_deadline",
                    f"= {value:.3f} s is {value - now_s:.3g} s ahead of this clock (at most "
                    f"{MAX_HOLD_S:g} s of hold + {self.max_future_stamp_s:g} s of clock skew)",
                )
        elif role in ("position", "goal") and self.arena_half_size_m is not None:
            margin = self.position_margin_m if role == "position" else 0.0
            bound = self.arena_half_size_m + margin
            if abs(value) > bound:
                return ("outside_arena", f"= {value:.6g} m is outside the arena (+/-{bound:g} m)")
        elif role == "speed" and self.max_speed_mps is not None:
            limit = self.max_speed_mps * (1.0 + SPEED_TOLERANCE) + 1e-9
            if abs(value) > limit:
                return (
                    "too_fast",
                    f"= {value:.6g} m/s exceeds the speed limit {self.max_speed_mps:g} m/s",
                )
        return None


_ROLES: dict[type, tuple[tuple[str, str, str], ...]] = {}


def _roles(cls: type[MessageBase]) -> tuple[tuple[str, str, str], ...]:
    """(attribute, wire key, role) of every field of ``cls`` that a limit applies to."""
    found = _ROLES.get(cls)
    if found is None:
        rows = []
        for f in cls.FIELDS:
            if f.from_wire is not None:
                rows.append((f.attr, f.wire, "nested"))
                continue
            role = describe(f.check).role
            if role is not None:
                rows.append((f.attr, f.wire, role))
        found = _ROLES[cls] = tuple(rows)
    return found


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
        reasons: Drops per kind and rule, ``"<kind>/<category>"`` (``"pose/future_stamp"``,
            ``"sim_tick/too_big"``, ``"goal/decode"``, ...; see :class:`Problem`).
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
        self.reasons: dict[str, int] = {}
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

    def drop(self, owner: str, kind: str, reason: str, category: str = "invalid") -> None:
        """Count a dropped ``kind`` message (under ``category`` too) and log it unless one
        was logged recently."""
        now_s = self.clock()
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            bucket = f"{kind}/{category}"
            self.reasons[bucket] = self.reasons.get(bucket, 0) + 1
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
        self.logger.warning(
            "%s: dropped a %s message [%s]: %s%s", owner, kind, category, reason[:300], since
        )


class Receiver:
    """Decodes and checks the samples one process receives.

    Args:
        owner: Who receives (a robot id, ``"simulator"``, ...), for the log.
        logger: Where drops are logged.
        roster: The swarm's robot ids: a message about any other robot is dropped and
            counted, and so is a frame (:class:`~cbfswarm.wire.SimTick`) bigger than
            one with every robot of the roster could be (before it is decoded). ``None``
            accepts every valid id.
        on_drop: Called with the reason of every drop (e.g. to report the last error).
        limits: The per-field range rules (:class:`Limits`); default: only the
            clock-skew bound on stamps.
    """

    def __init__(
        self,
        owner: str,
        logger: logging.Logger | None = None,
        roster: Collection[str] | None = None,
        on_drop: Callable[[str], None] | None = None,
        limits: Limits | None = None,
    ) -> None:
        self.owner = owner
        self.drops = DropLog(logger)
        self.roster = None if roster is None else frozenset(roster)
        self.on_drop = on_drop
        self.limits = Limits() if limits is None else limits
        self.max_frame_bytes = (
            None if self.roster is None else sim_tick_payload_limit(len(self.roster))
        )
        """Largest frame this swarm's roster can fill (bytes), or ``None``."""

    @property
    def dropped(self) -> int:
        """Messages dropped so far, every kind."""
        return self.drops.total

    def drop(
        self, kind: str, reason: str | Problem, key: object = None, category: str | None = None
    ) -> None:
        """Count and log one dropped message (``category``: the rule, default the
        :class:`Problem`'s or ``invalid``)."""
        if isinstance(reason, Problem):
            category = category or reason.category
            reason = reason.text
        text = reason if key is None else f"{reason} (on {key})"
        self.drops.drop(self.owner, kind, text, category or "invalid")
        if self.on_drop is not None:
            self.on_drop(f"cannot decode {kind} message: {reason}")

    def stranger(self, robots: Collection[str]) -> Problem | None:
        """Why messages about ``robots`` are unacceptable (ids outside the roster), or None.

        A frame naming any unknown robot is dropped whole: it is not what this swarm's
        simulator or relay publishes."""
        if self.roster is None:
            return None
        unknown = set(robots) - self.roster
        if not unknown:
            return None
        shown = sorted(unknown)[:5]
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        return Problem("roster", f"unknown robot id(s) {shown}{more}")

    def key_robot(self, sample: Any, topic: str | None = None) -> str | None:
        """The robot of a per-robot key (checking its topic if given), or None (counted)
        if the key is not one."""
        try:
            key = parse_robot_key(str(sample.key_expr))
            if topic is not None and key.topic != topic:
                raise DecodeError("key", f"unexpected topic {key.topic!r}")
        except DecodeError as error:
            self.drop("key", error.reason, sample.key_expr, "key")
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
            payload = sample.payload.to_bytes()
            if (
                tag == SimTick.TYPE_TAG
                and self.max_frame_bytes is not None
                and len(payload) > self.max_frame_bytes
            ):
                assert self.roster is not None
                self.drop(
                    tag,
                    Problem(
                        "too_big",
                        f"payload is {len(payload)} bytes, a frame of this swarm's "
                        f"{len(self.roster)} robots is at most {self.max_frame_bytes}",
                    ),
                    sample.key_expr,
                )
                return None
            message = kind.decode(payload)
            problem: str | Problem | None = None
            robot = getattr(message, "robot", None)
            if robot_key:
                try:
                    key = parse_robot_key(str(sample.key_expr))
                except DecodeError as error:  # e.g. a put on a wildcard key
                    self.drop(tag, Problem("key", error.reason), sample.key_expr)
                    return None
                if robot is not None and key.robot != robot:
                    problem = Problem(
                        "key",
                        f"message names robot {robot!r} but came on the key of {key.robot!r}",
                    )
                elif robot is None:
                    robot = key.robot
            if problem is None and isinstance(robot, str):
                problem = self.stranger((robot,))
            if problem is None and isinstance(message, SimTick):
                problem = self.stranger([p.robot for p in message.poses])
            if problem is None:
                problem = self.limits.problem(message)
            if problem is None and check is not None:
                problem = check(message)
            if problem is not None:
                self.drop(
                    tag, problem, sample.key_expr, None if isinstance(problem, Problem) else "check"
                )
                return None
            return message
        except DecodeError as error:
            self.drop(error.kind, error.reason, sample.key_expr, "decode")
        except Exception as error:  # never let a callback die on input
            self.drop(tag, f"{type(error).__name__}: {error}", sample.key_expr, "error")
        return None
