"""Goals over Zenoh that are not lost: :class:`GoalIssuer`.

It sends :class:`~cbfswarm.wire.Goal` messages and re-publishes each one every
``retry_s`` until the agent answers with a matching :class:`~cbfswarm.wire.GoalAck`:
Zenoh ``put`` is fire-and-forget and a put sent right after the agent declared its
subscriber is silently lost (``docs/protocol.md``). It only declares subscribers on the
session it is given and undeclares them in ``close()``; the session belongs to the
caller. Malformed payloads are counted (``decode_errors``) and dropped.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import zenoh

from cbfswarm.errors import InvalidParameterError
from cbfswarm.wire import (
    RESERVED_ROBOT_IDS,
    Goal,
    GoalAck,
    goal_ack_key,
    goal_key,
    validate_id,
)
from cbfswarm.wire.receive import Receiver

__all__ = [
    "DEFAULT_GOTO_TIMEOUT_S",
    "DEFAULT_RETRY_S",
    "Closing",
    "GoalIssuer",
    "positive",
    "robot_id",
]

log = logging.getLogger("cbfswarm.coordinator")

DEFAULT_RETRY_S = 0.5
"""Seconds between two publications of a goal that has not been acknowledged."""

DEFAULT_GOTO_TIMEOUT_S = 5.0
"""How long ``cbfswarm goto`` waits for the agent's answer (s)."""


@dataclass
class _Pending:
    """The current goal of one robot and its delivery state (guarded by the lock)."""

    goal: Goal
    key: str
    payload: bytes
    attempts: int
    next_send_s: float
    ack: GoalAck | None = None
    cancelled: bool = False

    @property
    def retrying(self) -> bool:
        return self.ack is None and not self.cancelled


def robot_id(robot: object) -> str:
    """``robot`` if it is a valid, non-reserved robot id (no wildcard), else raise."""
    robot = validate_id("robot", robot)
    if robot in RESERVED_ROBOT_IDS:
        raise InvalidParameterError("robot", robot, "is reserved")
    return robot


def positive(name: str, value: object) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value <= 0
    ):
        raise InvalidParameterError(name, value, "must be a finite number > 0")
    return float(value)


class Closing:
    """``with`` support for the coordinator's pieces: leaving the block calls ``close()``."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class GoalIssuer(Closing):
    """Sends goals and re-publishes each until its agent acknowledges it.

    One goal per robot is current: :meth:`send` replaces the previous goal of that robot
    (its late acks are ignored). A goal is re-published every ``retry_s`` until a
    :class:`GoalAck` with this issuer's id and the goal's ``stamp_s`` arrives; a
    rejection (``accepted=False``) also ends the retries and is reported by
    :meth:`ack` / :meth:`wait`. Acks without ``goal_stamp_s`` cannot be matched and are
    ignored. Stamps are wall-clock time (``time.time()``), strictly increasing per robot.

    Thread-safe. Subscribes once to ``goal_ack_key(swarm, "*")``; call :meth:`close`
    (or use it as a context manager) to undeclare it and stop the retry thread.

    Attributes:
        decode_errors: Acks dropped as bad input (see :attr:`receiver`).
        ignored_acks: Acks for another issuer, an old goal, or already acknowledged.
        publish_errors: Re-publications that raised (the session was closed, ...).
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        issuer: str = "coordinator",
        *,
        retry_s: float = DEFAULT_RETRY_S,
        on_ack: Callable[[GoalAck], None] | None = None,
        arena_half_size_m: float | None = None,
        on_other_ack: Callable[[GoalAck], None] | None = None,
    ) -> None:
        """
        Args:
            session: Open Zenoh session (owned by the caller, never closed here).
            swarm: Swarm id.
            issuer: Id written into every goal (``[A-Za-z0-9_-]{1,64}``).
            retry_s: Seconds between publications of an unacknowledged goal.
            on_ack: Called (on a Zenoh thread) with the first matching ack of each goal;
                keep it short. Exceptions it raises are logged and dropped.
            arena_half_size_m: If given, :meth:`send` refuses goals with ``|x|`` or
                ``|y|`` beyond it (m) instead of sending what the agents would reject.
            on_other_ack: Called (on a Zenoh thread) with every accepted ack of another
                issuer's goal: that robot now follows someone else's goal.

        Raises:
            InvalidParameterError: invalid swarm or issuer id, ``retry_s`` <= 0 or
                ``arena_half_size_m`` <= 0.
        """
        self.swarm = validate_id("swarm", swarm)
        self.issuer = validate_id("issuer", issuer)
        self.retry_s = positive("retry_s", retry_s)
        self.arena_half_size_m = (
            None if arena_half_size_m is None else positive("arena_half_size_m", arena_half_size_m)
        )
        self._session = session
        self._on_ack_callback = on_ack
        self._on_other_ack = on_other_ack
        self._cond = threading.Condition()
        # Serializes publications so a replaced goal is never put after its successor.
        # Reentrant: a local subscriber may answer synchronously inside put().
        self._publish_lock = threading.RLock()
        self._goals: dict[str, _Pending] = {}
        self._closed = False
        self.receiver = Receiver(f"goal issuer {issuer}", log)
        """Decodes and counts the acks (drops: malformed, or a robot not its key's)."""
        self.ignored_acks = 0
        self.publish_errors = 0
        self._subscriber = session.declare_subscriber(goal_ack_key(self.swarm, "*"), self._on_ack)
        self._thread = threading.Thread(
            target=self._retry_loop, name=f"goal-issuer-{self.issuer}", daemon=True
        )
        self._thread.start()

    # -- public API --------------------------------------------------------------------

    def send(
        self,
        robot: str,
        x_m: float,
        y_m: float,
        heading_rad: float | None = None,
        *,
        stamp_s: float | None = None,
    ) -> Goal:
        """Publish a new goal for ``robot`` now and keep re-publishing it until acked.

        ``stamp_s`` is the goal's time of issue (default now, wall clock): agents follow
        the goal with the largest stamp, so a plan decided earlier (a launch's scenario)
        may be stamped with that earlier time and a goal sent since then wins.

        Raises:
            InvalidParameterError: invalid robot id, a coordinate or heading that is not
                a finite number, or a goal outside the arena (``arena_half_size_m``).
                Nothing is sent.
            RuntimeError: the issuer is closed.
        """
        key = goal_key(self.swarm, robot_id(robot))
        # Validate before anything is sent: Goal() checks types, finiteness and the
        # protocol's position bound; the arena is the agents' own, tighter limit.
        Goal(robot, x_m, y_m, heading_rad, 0.0, self.issuer)
        limit = self.arena_half_size_m
        if limit is not None:
            for name, value in (("x_m", x_m), ("y_m", y_m)):
                if abs(value) > limit:
                    raise InvalidParameterError(
                        name, value, f"goal is outside the arena (+/-{limit:g} m)"
                    )
        with self._publish_lock:
            with self._cond:
                self._check_open()
                previous = self._goals.get(robot)
                stamp_s = time.time() if stamp_s is None else float(stamp_s)
                if previous is not None and stamp_s <= previous.goal.stamp_s:
                    stamp_s = math.nextafter(previous.goal.stamp_s, math.inf)
                goal = Goal(robot, x_m, y_m, heading_rad, stamp_s, self.issuer)
                entry = _Pending(
                    goal,
                    key,
                    goal.encode(),
                    attempts=1,
                    next_send_s=time.monotonic() + self.retry_s,
                )
                self._goals[robot] = entry
                self._cond.notify_all()
            try:
                self._session.put(key, entry.payload)
            except Exception:
                with self._cond:
                    if self._goals.get(robot) is entry:
                        del self._goals[robot]
                raise
        return goal

    def wait(self, robot: str, timeout_s: float | None = None) -> GoalAck | None:
        """Block until the current goal of ``robot`` is acknowledged (or rejected).

        If :meth:`send` replaces the goal meanwhile, waits for the new goal's ack.

        Returns:
            The ack (check ``accepted``), or ``None`` on timeout, after :meth:`close` or
            if the goal was cancelled.

        Raises:
            InvalidParameterError: no goal was ever sent to ``robot``.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            if robot not in self._goals:
                raise InvalidParameterError("robot", robot, "no goal was sent to it")
            while True:
                entry = self._goals[robot]
                if entry.ack is not None:
                    return entry.ack
                if self._closed or entry.cancelled:
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def goal(self, robot: str) -> Goal | None:
        """Current goal of ``robot``, or ``None`` if none was sent."""
        with self._cond:
            entry = self._goals.get(robot)
            return None if entry is None else entry.goal

    def ack(self, robot: str) -> GoalAck | None:
        """Ack of the current goal of ``robot``, or ``None`` while unanswered."""
        with self._cond:
            entry = self._goals.get(robot)
            return None if entry is None else entry.ack

    def attempts(self, robot: str) -> int:
        """How many times the current goal of ``robot`` was published (0 if none)."""
        with self._cond:
            entry = self._goals.get(robot)
            return 0 if entry is None else entry.attempts

    @property
    def goals_sent(self) -> int:
        """Publications so far (first sends and retries) of the current goals."""
        with self._cond:
            return sum(entry.attempts for entry in self._goals.values())

    def cancel(self, robot: str) -> None:
        """Stop re-publishing the current goal of ``robot`` (no-op if none)."""
        with self._cond:
            entry = self._goals.get(robot)
            if entry is not None:
                entry.cancelled = True
                self._cond.notify_all()

    def cancel_all(self) -> None:
        """Stop re-publishing every goal."""
        with self._cond:
            for entry in self._goals.values():
                entry.cancelled = True
            self._cond.notify_all()

    def close(self) -> None:
        """Stop retrying and undeclare the ack subscriber. Idempotent; keeps the session."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join()
        try:
            self._subscriber.undeclare()
        except Exception as error:  # the caller may have closed the session already
            log.debug("undeclaring the goal-ack subscriber failed: %s", error)

    # -- internals ---------------------------------------------------------------------

    @property
    def decode_errors(self) -> int:
        """Acks dropped as bad input (malformed, or naming another robot than the key)."""
        return self.receiver.dropped

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("GoalIssuer is closed")

    def _on_ack(self, sample: zenoh.Sample) -> None:
        # Zenoh thread: never raise.
        ack = self.receiver.decode(sample, GoalAck, robot_key=True)
        if ack is None:
            return
        if ack.issuer != self.issuer and ack.accepted and self._on_other_ack is not None:
            try:
                self._on_other_ack(ack)
            except Exception:
                log.exception("on_other_ack callback failed")
        with self._cond:
            entry = self._goals.get(ack.robot)
            if (
                ack.issuer != self.issuer
                or entry is None
                or entry.ack is not None
                or ack.goal_stamp_s is None
                or ack.goal_stamp_s != entry.goal.stamp_s
            ):
                self.ignored_acks += 1
                return
            entry.ack = ack
            self._cond.notify_all()
        callback = self._on_ack_callback
        if callback is not None:
            try:
                callback(ack)
            except Exception:
                log.exception("on_ack callback failed")

    def _next_due_s(self) -> float | None:
        due = [entry.next_send_s for entry in self._goals.values() if entry.retrying]
        return min(due) if due else None

    def _retry_loop(self) -> None:
        while True:
            with self._publish_lock:
                with self._cond:
                    if self._closed:
                        return
                    now = time.monotonic()
                    due = [
                        entry
                        for entry in self._goals.values()
                        if entry.retrying and entry.next_send_s <= now
                    ]
                    for entry in due:
                        entry.attempts += 1
                        entry.next_send_s = now + self.retry_s
                for entry in due:
                    try:
                        self._session.put(entry.key, entry.payload)
                    except Exception as error:
                        with self._cond:
                            self.publish_errors += 1
                        log.warning("re-publishing goal on %s failed: %s", entry.key, error)
            with self._cond:
                if self._closed:
                    return
                next_s = self._next_due_s()
                wait_s = None if next_s is None else next_s - time.monotonic()
                if wait_s is None or wait_s > 0:
                    self._cond.wait(wait_s)
