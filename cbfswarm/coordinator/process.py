"""Goal issuing and waypoint following over Zenoh (the coordinator process).

:class:`GoalIssuer` sends :class:`~cbfswarm.protocol.Goal` messages and re-publishes each
one every ``retry_s`` until the agent answers with a matching
:class:`~cbfswarm.protocol.GoalAck`: Zenoh ``put`` is fire-and-forget and a put sent
right after the agent declared its subscriber is silently lost (``docs/protocol.md``).

:class:`Coordinator` walks every robot through a list of waypoints: it issues the first
one, follows the robots' poses and sends the next waypoint once a robot is within the
tolerance of its current one, until every robot has reached its last waypoint.

Both only declare subscribers on the session they are given and undeclare them in
``close()``; the session belongs to the caller and is never closed here. Malformed
payloads are counted (``decode_errors``) and dropped.

The ``add_*_arguments`` / ``run_*`` functions wire both into the ``cbfswarm`` CLI.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Any, Literal, Self

import zenoh

from cbfswarm import _validation
from cbfswarm.errors import ConfigError, DecodeError, InvalidParameterError
from cbfswarm.protocol import (
    DEFAULT_ARENA_HALF_SIZE_M,
    RESERVED_ROBOT_IDS,
    Goal,
    GoalAck,
    Pose,
    alive_key,
    config_robot_id,
    goal_ack_key,
    goal_key,
    parse_robot_key,
    pose_key,
    validate_id,
)
from cbfswarm.sim.scenarios import Scenario

__all__ = [
    "DEFAULT_RETRY_S",
    "DEFAULT_TOLERANCE_M",
    "Coordinator",
    "CoordinatorReport",
    "GoalIssuer",
    "Outcome",
    "Plan",
    "Point",
    "Progress",
    "RejectedGoal",
    "Waypoints",
    "add_coordinator_arguments",
    "add_goto_arguments",
    "load_waypoints",
    "plan_from_scenario",
    "run_coordinator",
    "run_goto",
]

log = logging.getLogger(__name__)

DEFAULT_RETRY_S = 0.5
"""Seconds between two publications of a goal that has not been acknowledged."""

DEFAULT_TOLERANCE_M = 0.05
"""A robot this close (m) to its waypoint has reached it."""

DEFAULT_GOTO_TIMEOUT_S = 5.0
"""How long ``cbfswarm goto`` waits for the agent's answer (s)."""

PROGRESS_PERIOD_S = 1.0
"""``Coordinator.run`` calls ``on_progress`` at least this often (s), and on every change."""

_POLL_S = 0.1
"""Longest wait of the coordinator loop (bounds the reaction time to ``stop``)."""

Point = tuple[float, float]
"""A waypoint ``(x_m, y_m)`` in the pose frame."""

Plan = Mapping[str, Sequence[Point]]
"""Waypoints of each robot, visited in order; the last one is the robot's goal."""

Outcome = Literal["completed", "rejected", "timeout", "stopped"]


# --------------------------------------------------------------------------------------
# Goal issuer
# --------------------------------------------------------------------------------------


def _decode_robot_sample(
    sample: zenoh.Sample, kind: Any, what: str, only: Any = None
) -> tuple[Any, Any] | None:
    """(key, message) of a per-robot sample, or None (logged) if it does not decode.

    With ``only``, a sample for a robot not in it is not decoded: ``(None, None)``.
    Runs on Zenoh threads, so it never raises.
    """
    try:
        key = parse_robot_key(str(sample.key_expr))
        if only is not None and key.robot not in only:
            return None, None
        return key, kind.decode(sample.payload.to_bytes())
    except DecodeError as error:
        log.debug("dropping %s on %s: %s", what, sample.key_expr, error.reason)
    except Exception:
        log.exception("unexpected error decoding a %s", what)
    return None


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


def _robot_id(robot: object) -> str:
    """``robot`` if it is a valid, non-reserved robot id (no wildcard), else raise."""
    robot = validate_id("robot", robot)
    if robot in RESERVED_ROBOT_IDS:
        raise InvalidParameterError("robot", robot, "is reserved")
    return robot


def _positive(name: str, value: object) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value <= 0
    ):
        raise InvalidParameterError(name, value, "must be a finite number > 0")
    return float(value)


class GoalIssuer:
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
        decode_errors: Ack payloads (or keys) the decoder rejected.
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

        Raises:
            InvalidParameterError: invalid swarm or issuer id, ``retry_s`` <= 0 or
                ``arena_half_size_m`` <= 0.
        """
        self.swarm = validate_id("swarm", swarm)
        self.issuer = validate_id("issuer", issuer)
        self.retry_s = _positive("retry_s", retry_s)
        self.arena_half_size_m = (
            None if arena_half_size_m is None else _positive("arena_half_size_m", arena_half_size_m)
        )
        self._session = session
        self._on_ack_callback = on_ack
        self._cond = threading.Condition()
        # Serializes publications so a replaced goal is never put after its successor.
        # Reentrant: a local subscriber may answer synchronously inside put().
        self._publish_lock = threading.RLock()
        self._goals: dict[str, _Pending] = {}
        self._closed = False
        self.decode_errors = 0
        self.ignored_acks = 0
        self.publish_errors = 0
        self._subscriber = session.declare_subscriber(goal_ack_key(self.swarm, "*"), self._on_ack)
        self._thread = threading.Thread(
            target=self._retry_loop, name=f"goal-issuer-{self.issuer}", daemon=True
        )
        self._thread.start()

    # -- public API --------------------------------------------------------------------

    def send(self, robot: str, x_m: float, y_m: float, heading_rad: float | None = None) -> Goal:
        """Publish a new goal for ``robot`` now and keep re-publishing it until acked.

        Raises:
            InvalidParameterError: invalid robot id, a coordinate or heading that is not
                a finite number, or a goal outside the arena (``arena_half_size_m``).
                Nothing is sent.
            RuntimeError: the issuer is closed.
        """
        key = goal_key(self.swarm, _robot_id(robot))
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
                stamp_s = time.time()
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

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("GoalIssuer is closed")

    def _on_ack(self, sample: zenoh.Sample) -> None:
        # Zenoh thread: never raise.
        decoded = _decode_robot_sample(sample, GoalAck, "goal ack")
        if decoded is None:
            with self._cond:
                self.decode_errors += 1
            return
        key, ack = decoded
        with self._cond:
            entry = self._goals.get(key.robot)
            if (
                ack.robot != key.robot
                or ack.issuer != self.issuer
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


# --------------------------------------------------------------------------------------
# Coordinator
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RejectedGoal:
    """A waypoint an agent refused.

    Attributes:
        robot: Robot id.
        waypoint_index: Index of the waypoint in the robot's plan (0-based).
        x_m: Waypoint x (m).
        y_m: Waypoint y (m).
        reason: The agent's reason (may be empty).
    """

    robot: str
    waypoint_index: int
    x_m: float
    y_m: float
    reason: str


@dataclass(frozen=True)
class Progress:
    """Snapshot of a coordinator run.

    Attributes:
        elapsed_s: Seconds since :meth:`Coordinator.run` started.
        robot_count: Robots in the plan.
        at_goal: Robots that reached their last waypoint, sorted.
        waypoint_index: Per robot, the index (0-based) of the waypoint it is heading to
            (its last index once it has arrived).
        waypoint_count: Per robot, the number of waypoints in its plan.
        rejected: Goals the agents rejected (those robots stop there).
    """

    elapsed_s: float
    robot_count: int
    at_goal: tuple[str, ...]
    waypoint_index: Mapping[str, int]
    waypoint_count: Mapping[str, int]
    rejected: tuple[RejectedGoal, ...]

    @property
    def n_at_goal(self) -> int:
        """Number of robots at their last waypoint."""
        return len(self.at_goal)

    @property
    def all_at_goal(self) -> bool:
        """Whether every robot reached its last waypoint."""
        return len(self.at_goal) == self.robot_count

    def describe(self) -> str:
        """One progress line: ``robots at goal 5/8, t=12.3 s``."""
        text = f"robots at goal {self.n_at_goal}/{self.robot_count}, t={self.elapsed_s:.1f} s"
        if self.rejected:
            text += f", {len(self.rejected)} rejected"
        return text


@dataclass(frozen=True)
class CoordinatorReport(Progress):
    """Final state of a coordinator run.

    Attributes:
        outcome: ``"completed"`` (every robot at its last waypoint), ``"rejected"``
            (every robot finished or had a goal rejected, at least one rejected),
            ``"timeout"`` or ``"stopped"`` (the ``stop`` event was set).
        goals_sent: Goal publications of the current goals (first sends and retries).
        decode_errors: Pose and ack payloads dropped because they did not decode.
    """

    outcome: Outcome
    goals_sent: int
    decode_errors: int

    @property
    def completed(self) -> bool:
        """Whether every robot reached its last waypoint."""
        return self.outcome == "completed"


def _validate_plan(plan: Plan) -> dict[str, tuple[Point, ...]]:
    if not isinstance(plan, Mapping) or not plan:
        raise InvalidParameterError("plan", plan, "must map at least one robot to waypoints")
    result: dict[str, tuple[Point, ...]] = {}
    for robot, waypoints in plan.items():
        _robot_id(robot)
        points: list[Point] = []
        for point in waypoints:
            if len(point) != 2 or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in point
            ):
                raise InvalidParameterError(
                    "plan", plan, f"waypoint {point!r} of {robot} must be finite (x, y)"
                )
            points.append((float(point[0]), float(point[1])))
        if not points:
            raise InvalidParameterError("plan", plan, f"{robot} has no waypoint")
        result[robot] = tuple(points)
    return result


class Coordinator:
    """Walks every robot of a plan through its waypoints.

    :meth:`run` issues each robot's first waypoint, then follows the poses published on
    ``pose_key(swarm, "*")``: a robot within ``tolerance_m`` of its current waypoint is
    sent the next one (several at once if it is already near them), until it reaches
    its last waypoint. A rejected goal stops that robot (reported, not retried).
    Poses of robots outside the plan are ignored; out-of-order poses (older
    ``stamp_s``) and poses whose ``robot`` differs from the key are dropped.

    Declares a pose subscriber and a :class:`GoalIssuer`; :meth:`close` (or the context
    manager) undeclares both. The session stays open.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        plan: Plan,
        tolerance_m: float = DEFAULT_TOLERANCE_M,
        *,
        issuer: str = "coordinator",
        retry_s: float = DEFAULT_RETRY_S,
    ) -> None:
        """
        Raises:
            InvalidParameterError: invalid swarm / robot / issuer id, empty plan or
                waypoint list, non-finite waypoint, ``tolerance_m`` or ``retry_s`` <= 0.
        """
        self.swarm = validate_id("swarm", swarm)
        self.plan = MappingProxyType(_validate_plan(plan))
        self.tolerance_m = _positive("tolerance_m", tolerance_m)
        validate_id("issuer", issuer)
        _positive("retry_s", retry_s)
        self._cond = threading.Condition()
        self._poses: dict[str, Pose] = {}
        self._dirty = False
        self._decode_errors = 0
        self.dropped_poses = 0
        """Poses dropped as out of order or with a robot id that differs from the key."""
        self._index = dict.fromkeys(self.plan, 0)
        self._finished: set[str] = set()
        self._rejected: dict[str, RejectedGoal] = {}
        self._started = False
        self._rejoined: set[str] = set()
        self._gone: set[str] = set()
        self.rejoins = 0
        """Agents that came back (a new liveliness token) and were sent their goal again."""
        self._issuer = GoalIssuer(session, swarm, issuer, retry_s=retry_s, on_ack=self._wake)
        try:
            self._subscriber = session.declare_subscriber(pose_key(swarm, "*"), self._on_pose)
            # A restarted agent knows no goal: a token that comes back after it was
            # withdrawn means "send it again" (first appearances get theirs from run()).
            self._alive_subscriber = session.liveliness().declare_subscriber(
                alive_key(swarm, "*"), self._on_alive, history=True
            )
        except BaseException:
            self._issuer.close()
            raise
        self._closed = False

    @property
    def issuer(self) -> GoalIssuer:
        """The goal issuer (for its counters)."""
        return self._issuer

    @property
    def decode_errors(self) -> int:
        """Pose and ack payloads dropped because they did not decode."""
        with self._cond:
            own = self._decode_errors
        return own + self._issuer.decode_errors

    def run(
        self,
        stop: threading.Event | None = None,
        timeout_s: float | None = None,
        on_progress: Callable[[Progress], None] | None = None,
    ) -> CoordinatorReport:
        """Drive the robots until all reached their last waypoint, ``stop`` or timeout.

        Also returns (outcome ``"rejected"``) once every robot has either arrived or had
        a goal rejected. Retries of unanswered goals are cancelled on return.

        Args:
            stop: Set it (from another thread) to end the run early.
            timeout_s: Give up after this many seconds (``None``: no limit).
            on_progress: Called in this thread on every change (waypoint reached, goal
                rejected) and at least every second.

        Raises:
            RuntimeError: called twice, or after :meth:`close`.
        """
        if timeout_s is not None:
            timeout_s = _positive("timeout_s", timeout_s)
        if self._started or self._closed:
            raise RuntimeError("Coordinator.run() can be called once, before close()")
        self._started = True
        start_s = time.monotonic()
        deadline_s = None if timeout_s is None else start_s + timeout_s
        last_progress_s = -math.inf
        outcome: Outcome
        try:
            for robot in self.plan:
                self._send(robot)
            while True:
                changed = self._step()
                now_s = time.monotonic()
                if on_progress is not None and (
                    changed or now_s - last_progress_s >= PROGRESS_PERIOD_S
                ):
                    on_progress(self._progress(now_s - start_s))
                    last_progress_s = now_s
                if len(self._finished) + len(self._rejected) == len(self.plan):
                    outcome = "rejected" if self._rejected else "completed"
                    break
                if stop is not None and stop.is_set():
                    outcome = "stopped"
                    break
                if deadline_s is not None and now_s >= deadline_s:
                    outcome = "timeout"
                    break
                wait_s = _POLL_S if deadline_s is None else min(_POLL_S, deadline_s - now_s)
                with self._cond:
                    if not self._dirty:
                        self._cond.wait(max(wait_s, 0.0))
                    self._dirty = False
        finally:
            self._issuer.cancel_all()
        progress = self._progress(time.monotonic() - start_s)
        return CoordinatorReport(
            elapsed_s=progress.elapsed_s,
            robot_count=progress.robot_count,
            at_goal=progress.at_goal,
            waypoint_index=progress.waypoint_index,
            waypoint_count=progress.waypoint_count,
            rejected=progress.rejected,
            outcome=outcome,
            goals_sent=self._issuer.goals_sent,
            decode_errors=self.decode_errors,
        )

    def close(self) -> None:
        """Undeclare the pose subscriber and close the goal issuer. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for subscriber in (self._subscriber, self._alive_subscriber):
            try:
                subscriber.undeclare()
            except Exception as error:
                log.debug("undeclaring a subscriber failed: %s", error)
        self._issuer.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------

    def _wake(self, _ack: object = None) -> None:
        with self._cond:
            self._dirty = True
            self._cond.notify_all()

    def _on_pose(self, sample: zenoh.Sample) -> None:
        # Zenoh thread: never raise.
        decoded = _decode_robot_sample(sample, Pose, "pose", only=self.plan)
        if decoded is None:
            with self._cond:
                self._decode_errors += 1
            return
        key, pose = decoded
        if key is None:  # a robot outside the plan
            return
        with self._cond:
            previous = self._poses.get(key.robot)
            if pose.robot != key.robot or (
                previous is not None and pose.stamp_s < previous.stamp_s
            ):
                self.dropped_poses += 1
                return
            self._poses[key.robot] = pose
            self._dirty = True
            self._cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        # Zenoh thread: never raise.
        try:
            robot = parse_robot_key(str(sample.key_expr)).robot
        except DecodeError:
            return
        if robot not in self.plan:
            return
        with self._cond:
            if sample.kind != zenoh.SampleKind.PUT:
                self._gone.add(robot)
            elif robot in self._gone:
                self._gone.discard(robot)
                self._rejoined.add(robot)
                self._dirty = True
                self._cond.notify_all()

    def _send(self, robot: str) -> None:
        x_m, y_m = self.plan[robot][self._index[robot]]
        self._issuer.send(robot, x_m, y_m)

    def _step(self) -> bool:
        """Advance robots near their waypoint and record rejections; True if changed."""
        with self._cond:
            poses = dict(self._poses)
            rejoined, self._rejoined = self._rejoined, set()
        changed = False
        if self._started:
            for robot in sorted(rejoined - self._rejected.keys()):
                log.info("agent %s (re)joined: sending its current goal again", robot)
                self.rejoins += 1
                self._send(robot)
        for robot, waypoints in self.plan.items():
            if robot in self._finished or robot in self._rejected:
                continue
            pose = poses.get(robot)
            index = start = self._index[robot]
            while pose is not None:
                x_m, y_m = waypoints[index]
                if math.hypot(pose.x_m - x_m, pose.y_m - y_m) > self.tolerance_m:
                    break
                if index == len(waypoints) - 1:
                    self._finished.add(robot)
                    self._issuer.cancel(robot)
                    changed = True
                    break
                index += 1
            if index != start:
                self._index[robot] = index
                changed = True
                if robot not in self._finished:
                    self._send(robot)
                continue
            if robot in self._finished:
                continue
            ack = self._issuer.ack(robot)
            if ack is not None and not ack.accepted:
                x_m, y_m = waypoints[index]
                self._rejected[robot] = RejectedGoal(robot, index, x_m, y_m, ack.reason)
                changed = True
        return changed

    def _progress(self, elapsed_s: float) -> Progress:
        return Progress(
            elapsed_s=elapsed_s,
            robot_count=len(self.plan),
            at_goal=tuple(sorted(self._finished)),
            waypoint_index=MappingProxyType(dict(self._index)),
            waypoint_count=MappingProxyType({r: len(w) for r, w in self.plan.items()}),
            rejected=tuple(self._rejected[r] for r in sorted(self._rejected)),
        )


# --------------------------------------------------------------------------------------
# Plans: from a scenario or a waypoint file
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Waypoints:
    """A waypoint file.

    Attributes:
        plan: Waypoints of each robot, in file order.
        tolerance_m: The file's ``tolerance`` (m), or ``None`` if it has none.
    """

    plan: dict[str, list[Point]]
    tolerance_m: float | None = None


def plan_from_scenario(scenario: Scenario) -> dict[str, list[Point]]:
    """One waypoint per robot: its scenario goal."""
    return {
        robot: [(float(scenario.goals[i, 0]), float(scenario.goals[i, 1]))]
        for i, robot in enumerate(scenario.robot_ids)
    }


def _finite_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def load_waypoints(path: str | Path) -> Waypoints:
    """Load a waypoint file (TOML).

    Format::

        tolerance = 0.05           # m, optional
        [[robot]]
        id = "db1"
        waypoints = [[0.5, 0.0], [1.0, 0.5]]   # m, visited in order

    Raises:
        ConfigError: missing file, invalid TOML, unknown keys, no robots, a bad or
            duplicate id, an empty waypoint list, a waypoint that is not ``[x, y]`` of
            finite numbers, or a tolerance that is not a number > 0.
    """
    path = Path(path)
    data = _validation.load_toml(path, "waypoint file")
    unknown = set(data) - {"robot", "tolerance", "name"}
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)} (known: robot, tolerance)")
    tolerance = data.get("tolerance")
    if tolerance is not None and (not _finite_number(tolerance) or tolerance <= 0):
        raise ConfigError(f"{path}: tolerance must be a number > 0 (m), got {tolerance!r}")
    robots = data.get("robot")
    if not isinstance(robots, list) or not robots:
        raise ConfigError(f"{path}: needs at least one [[robot]] table with id and waypoints")
    plan: dict[str, list[Point]] = {}
    for index, robot in enumerate(robots):
        where = f"{path}: robot #{index}"
        if not isinstance(robot, dict):
            raise ConfigError(f"{where}: must be a table")
        unknown = set(robot) - {"id", "waypoints"}
        if unknown:
            raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (known: id, waypoints)")
        robot_id = config_robot_id(robot.get("id"), where, "id")
        if robot_id in plan:
            raise ConfigError(f"{where}: duplicate id {robot_id!r}")
        where = f"{path}: robot {robot_id!r}"
        waypoints = robot.get("waypoints")
        if not isinstance(waypoints, list) or not waypoints:
            raise ConfigError(f"{where}: waypoints must be a non-empty list of [x, y]")
        points: list[Point] = []
        for number, point in enumerate(waypoints):
            if not (
                isinstance(point, list) and len(point) == 2 and all(map(_finite_number, point))
            ):
                raise ConfigError(
                    f"{where}: waypoint #{number} must be [x, y] in metres, got {point!r}"
                )
            points.append((float(point[0]), float(point[1])))
        plan[robot_id] = points
    return Waypoints(plan, None if tolerance is None else float(tolerance))


# --------------------------------------------------------------------------------------
# CLI wiring
# --------------------------------------------------------------------------------------


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def add_coordinator_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``cbfswarm coordinator``: --swarm, --waypoints, --tolerance, --timeout,
    --quiet (the scenario flags are the caller's)."""
    group = parser.add_argument_group("coordinator")
    group.add_argument("--swarm", default="swarm", help="swarm id [default: swarm]")
    group.add_argument(
        "--waypoints",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML file with [[robot]] tables (id, waypoints = [[x, y], ...]) and an "
        "optional top-level tolerance; replaces the scenario's goals",
    )
    group.add_argument(
        "--tolerance",
        type=_positive_float,
        default=None,
        help="a robot this close to its waypoint (m) has reached it "
        f"[default: the file's tolerance, else {DEFAULT_TOLERANCE_M}]",
    )
    group.add_argument(
        "--timeout",
        type=_positive_float,
        default=None,
        help="give up after this many seconds [default: no limit]",
    )
    group.add_argument("--quiet", action="store_true", help="no progress lines, no summary")


def _tolerance_for(args: argparse.Namespace, file_tolerance: Any) -> float:
    if args.tolerance is not None:
        return float(args.tolerance)
    # The simulator / agent flag --goal-tolerance, when the CLI also registers it: the
    # agents stop within that distance, so a tighter tolerance here would never be met.
    sim_tolerance = getattr(args, "goal_tolerance_m", None)
    if sim_tolerance is not None:
        file_tolerance = sim_tolerance
    if file_tolerance is not None:
        if not _finite_number(file_tolerance) or file_tolerance <= 0:
            raise ConfigError(f"goal tolerance must be a number > 0 (m), got {file_tolerance!r}")
        return float(file_tolerance)
    return DEFAULT_TOLERANCE_M


def run_coordinator(
    args: argparse.Namespace, scenario: Scenario | None, session: zenoh.Session
) -> int:
    """Run the coordinator for the CLI.

    Uses ``args.waypoints`` if given, else the scenario's goals. Tolerance: --tolerance,
    else ``args.goal_tolerance_m`` (the sim flag --goal-tolerance, if registered), else
    the file's ``tolerance`` or the scenario's ``goal_tolerance_m`` option, else 0.05 m.
    Prints ``robots at goal 5/8, t=12.3 s`` at most every second and a summary unless
    ``--quiet``; rejections and timeouts go to stderr regardless.

    Returns:
        0 when every robot reached its last waypoint, 1 on timeout or rejected goals.

    Raises:
        ConfigError: bad waypoint file, or neither a waypoint file nor a scenario.
        InvalidParameterError: bad swarm id.
    """
    if args.waypoints is not None:
        waypoints = load_waypoints(args.waypoints)
        plan: Plan = waypoints.plan
        tolerance_m = _tolerance_for(args, waypoints.tolerance_m)
    elif scenario is not None:
        plan = plan_from_scenario(scenario)
        tolerance_m = _tolerance_for(args, scenario.options.get("goal_tolerance_m"))
    else:
        raise ConfigError("the coordinator needs a scenario or a --waypoints file")
    quiet = bool(getattr(args, "quiet", False))
    last_print_s = -math.inf

    def on_progress(progress: Progress) -> None:
        nonlocal last_print_s
        now_s = time.monotonic()
        if now_s - last_print_s >= PROGRESS_PERIOD_S:
            print(progress.describe(), flush=True)
            last_print_s = now_s

    with Coordinator(session, args.swarm, plan, tolerance_m) as coordinator:
        report = coordinator.run(timeout_s=args.timeout, on_progress=None if quiet else on_progress)
    for rejected in report.rejected:
        reason = rejected.reason or "no reason given"
        print(
            f"{rejected.robot} rejected waypoint {rejected.waypoint_index + 1}/"
            f"{report.waypoint_count[rejected.robot]} ({rejected.x_m:.2f}, {rejected.y_m:.2f}):"
            f" {reason}",
            file=sys.stderr,
        )
    if report.outcome == "completed":
        if not quiet:
            print(
                f"all {report.robot_count} robots reached their last waypoint "
                f"in {report.elapsed_s:.1f} s"
            )
        return 0
    if report.outcome in ("timeout", "stopped"):
        late = [
            f"{robot} at waypoint {report.waypoint_index[robot] + 1}/{count}"
            for robot, count in report.waypoint_count.items()
            if robot not in report.at_goal and robot not in {r.robot for r in report.rejected}
        ]
        what = "timeout" if report.outcome == "timeout" else "stopped"
        print(
            f"{what} after {report.elapsed_s:.1f} s: robots at goal "
            f"{report.n_at_goal}/{report.robot_count}"
            + (f"; still moving: {', '.join(late)}" if late else ""),
            file=sys.stderr,
        )
    elif not quiet:
        print(f"robots at goal {report.n_at_goal}/{report.robot_count}, some goals rejected")
    return 1


def add_goto_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cbfswarm goto``: robot x y, --heading, --swarm, --timeout, --arena."""
    parser.add_argument("robot", help="robot id")
    parser.add_argument("x", type=_finite_float, help="goal x in m")
    parser.add_argument("y", type=_finite_float, help="goal y in m")
    parser.add_argument(
        "--heading", type=_finite_float, default=None, help="final heading in rad [default: any]"
    )
    parser.add_argument("--swarm", default="swarm", help="swarm id [default: swarm]")
    parser.add_argument(
        "--timeout",
        type=_positive_float,
        default=DEFAULT_GOTO_TIMEOUT_S,
        help=f"seconds to wait for the agent's answer [default: {DEFAULT_GOTO_TIMEOUT_S:g}]",
    )
    parser.add_argument(
        "--arena",
        type=_positive_float,
        default=DEFAULT_ARENA_HALF_SIZE_M,
        metavar="M",
        help="refuse goals with |x| or |y| beyond this many metres without sending them "
        "(the agents' arena) [default: %(default)g]",
    )


def run_goto(args: argparse.Namespace, session: zenoh.Session) -> int:
    """Send one goal and wait for the agent's answer (issuer id ``operator``).

    Prints ``r3 accepted goal (1.00, 0.50)`` on stdout, or the rejection with the agent's
    reason / the missing answer on stderr.

    Returns:
        0 accepted, 1 rejected, 2 no answer within ``--timeout``.

    Raises:
        InvalidParameterError: invalid robot or swarm id, or a goal outside ``--arena``
            (nothing is sent).
    """
    where = f"({args.x:.2f}, {args.y:.2f})"
    arena = getattr(args, "arena", DEFAULT_ARENA_HALF_SIZE_M)
    with GoalIssuer(session, args.swarm, "operator", arena_half_size_m=arena) as issuer:
        issuer.send(args.robot, args.x, args.y, args.heading)
        ack = issuer.wait(args.robot, args.timeout)
    if ack is None:
        print(
            f"no answer from {args.robot} (swarm {args.swarm!r}) within {args.timeout:g} s: "
            "is its agent running? The Zenoh endpoint may be wrong.",
            file=sys.stderr,
        )
        return 2
    if ack.accepted:
        print(f"{args.robot} accepted goal {where}")
        return 0
    print(f"{args.robot} rejected goal {where}: {ack.reason or 'no reason given'}", file=sys.stderr)
    return 1
