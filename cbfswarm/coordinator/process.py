"""Waypoint following over Zenoh (the coordinator process): :class:`Coordinator`.

It walks every robot through a list of waypoints: it issues the first one (through a
:class:`~cbfswarm.coordinator.goals.GoalIssuer`), follows the robots' poses and sends
the next waypoint once a robot is within the tolerance of its current one, until every
robot has reached its last waypoint. It only declares subscribers on the session it is
given and undeclares them in ``close()``; the session belongs to the caller.

Live goals: a goal another issuer sends (``cbfswarm goto``, an integrator's client) that
the agent accepts is that robot's goal for the rest of the run. The coordinator sees it
(the agent's accepted ack for another issuer, or its own goal answered ``superseded``),
stops sending that robot waypoints and reports it *handed over*; if it saw the goal
itself, it follows that robot to it and sends it again to a restarted agent.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import zenoh

from cbfswarm.coordinator.goals import DEFAULT_RETRY_S, Closing, GoalIssuer, positive, robot_id
from cbfswarm.coordinator.waypoints import Point
from cbfswarm.errors import DecodeError, InvalidParameterError
from cbfswarm.wire import (
    GOAL_SUPERSEDED,
    Goal,
    GoalAck,
    Pose,
    alive_key,
    goal_key,
    parse_robot_key,
    pose_key,
    validate_id,
)
from cbfswarm.wire.receive import Receiver

__all__ = [
    "DEFAULT_TOLERANCE_M",
    "PROGRESS_PERIOD_S",
    "Coordinator",
    "CoordinatorReport",
    "Outcome",
    "Plan",
    "Point",
    "Progress",
    "RejectedGoal",
]

log = logging.getLogger("cbfswarm.coordinator")

DEFAULT_TOLERANCE_M = 0.05
"""A robot this close (m) to its waypoint has reached it."""

PROGRESS_PERIOD_S = 1.0
"""``Coordinator.run`` calls ``on_progress`` at least this often (s), and on every change."""

_POLL_S = 0.1
"""Longest wait of the coordinator loop (bounds the reaction time to ``stop``)."""

Plan = Mapping[str, Sequence[Point]]
"""Waypoints of each robot, visited in order; the last one is the robot's goal."""

Outcome = Literal["completed", "rejected", "timeout", "stopped"]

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
        handed_over: Robots that follow another issuer's goal (a live goal change): no
            longer this coordinator's to drive, sorted.
    """

    elapsed_s: float
    robot_count: int
    at_goal: tuple[str, ...]
    waypoint_index: Mapping[str, int]
    waypoint_count: Mapping[str, int]
    rejected: tuple[RejectedGoal, ...]
    handed_over: tuple[str, ...]

    @property
    def n_at_goal(self) -> int:
        """Number of robots at their last waypoint."""
        return len(self.at_goal)

    @property
    def all_at_goal(self) -> bool:
        """Whether every robot reached its last waypoint (or was handed over)."""
        return len(set(self.at_goal) | set(self.handed_over)) == self.robot_count

    def describe(self) -> str:
        """One progress line: ``robots at goal 5/8, t=12.3 s``."""
        text = f"robots at goal {self.n_at_goal}/{self.robot_count}, t={self.elapsed_s:.1f} s"
        if self.rejected:
            text += f", {len(self.rejected)} rejected"
        if self.handed_over:
            text += f", {len(self.handed_over)} following live goals"
        return text


@dataclass(frozen=True)
class CoordinatorReport(Progress):
    """Final state of a coordinator run.

    Attributes:
        outcome: ``"completed"`` (every robot at its last waypoint or handed over to
            another issuer's goal), ``"rejected"``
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
        robot_id(robot)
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


class Coordinator(Closing):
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
        issued_at_s: float | None = None,
    ) -> None:
        """
        Args:
            issued_at_s: Stamp of the plan's first goals (wall clock, s; default: when
                they are sent). ``cbfswarm launch`` passes its start, so that a goal an
                operator sends after the launch began is newer and wins.

        Raises:
            InvalidParameterError: invalid swarm / robot / issuer id, empty plan or
                waypoint list, non-finite waypoint, ``tolerance_m`` or ``retry_s`` <= 0.
        """
        self.swarm = validate_id("swarm", swarm)
        self.plan = MappingProxyType(_validate_plan(plan))
        self.tolerance_m = positive("tolerance_m", tolerance_m)
        validate_id("issuer", issuer)
        positive("retry_s", retry_s)
        self._cond = threading.Condition()
        self._poses: dict[str, Pose] = {}
        self._dirty = False
        self._receiver = Receiver("coordinator", log)
        self.dropped_poses = 0
        """Poses dropped as out of order."""
        self._index = dict.fromkeys(self.plan, 0)
        self._finished: set[str] = set()
        self._rejected: dict[str, RejectedGoal] = {}
        self._started = False
        self._rejoined: set[str] = set()
        self._gone: set[str] = set()
        self._reported_handed: set[str] = set()
        self.rejoins = 0
        """Agents that came back (a new liveliness token) and were sent their goal again."""
        self.issued_at_s = issued_at_s
        self._handed: dict[str, tuple[float, float] | None] = {}
        self._others_goals: dict[tuple[str, str, float], tuple[float, float]] = {}
        self._issuer = GoalIssuer(
            session,
            swarm,
            issuer,
            retry_s=retry_s,
            on_ack=self._wake,
            on_other_ack=self._on_other_ack,
        )
        self._goal_subscriber: Any = None
        try:
            self._subscriber = session.declare_subscriber(pose_key(swarm, "*"), self._on_pose)
            # Goals other issuers send, to follow a robot handed over to one of them.
            self._goal_subscriber = session.declare_subscriber(goal_key(swarm, "*"), self._on_goal)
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
        """Pose and ack messages dropped as bad input (malformed, or naming another robot
        than their key)."""
        return self._receiver.dropped + self._issuer.decode_errors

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
            timeout_s = positive("timeout_s", timeout_s)
        if self._started or self._closed:
            raise RuntimeError("Coordinator.run() can be called once, before close()")
        self._started = True
        start_s = time.monotonic()
        deadline_s = None if timeout_s is None else start_s + timeout_s
        last_progress_s = -math.inf
        outcome: Outcome
        try:
            for robot in self.plan:
                self._send(robot, self.issued_at_s)
            while True:
                changed = self._step()
                now_s = time.monotonic()
                if on_progress is not None and (
                    changed or now_s - last_progress_s >= PROGRESS_PERIOD_S
                ):
                    on_progress(self._progress(now_s - start_s))
                    last_progress_s = now_s
                if len(self._finished | self._rejected.keys() | self._handed.keys()) == len(
                    self.plan
                ):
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
            handed_over=progress.handed_over,
            outcome=outcome,
            goals_sent=self._issuer.goals_sent,
            decode_errors=self.decode_errors,
        )

    def close(self) -> None:
        """Undeclare the pose subscriber and close the goal issuer. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for subscriber in (self._subscriber, self._alive_subscriber, self._goal_subscriber):
            try:
                subscriber.undeclare()
            except Exception as error:
                log.debug("undeclaring a subscriber failed: %s", error)
        self._issuer.close()

    # -- internals ---------------------------------------------------------------------

    def _wake(self, _ack: object = None) -> None:
        with self._cond:
            self._dirty = True
            self._cond.notify_all()

    def _on_pose(self, sample: zenoh.Sample) -> None:
        # Zenoh thread: never raise.
        pose = self._receiver.decode(sample, Pose, robot_key=True)
        if pose is None or pose.robot not in self.plan:  # not a robot this run moves
            return
        with self._cond:
            previous = self._poses.get(pose.robot)
            if previous is not None and pose.stamp_s < previous.stamp_s:
                self.dropped_poses += 1
                return
            self._poses[pose.robot] = pose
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

    def _on_goal(self, sample: zenoh.Sample) -> None:
        # Zenoh thread: never raise. Only other issuers' goals are of interest.
        goal = self._receiver.decode(sample, Goal, robot_key=True)
        if goal is None or goal.issuer == self._issuer.issuer or goal.robot not in self.plan:
            return
        with self._cond:
            self._others_goals[(goal.robot, goal.issuer, goal.stamp_s)] = (goal.x_m, goal.y_m)
            while len(self._others_goals) > 64 * len(self.plan):  # bounded memory
                del self._others_goals[next(iter(self._others_goals))]

    def _on_other_ack(self, ack: GoalAck) -> None:
        # Zenoh thread: the agent accepted another issuer's goal: it is that robot's now.
        if ack.robot not in self.plan:
            return
        with self._cond:
            known = self._others_goals.get((ack.robot, ack.issuer, ack.goal_stamp_s or -1.0))
            if ack.robot not in self._handed or known is not None:
                self._handed[ack.robot] = known
            self._dirty = True
            self._cond.notify_all()

    def _send(self, robot: str, stamp_s: float | None = None) -> None:
        with self._cond:
            handed = self._handed.get(robot)
        if handed is not None:  # a restarted agent: the live goal it followed
            self._issuer.send(robot, *handed)
            return
        if robot in self._handed:
            return
        x_m, y_m = self.plan[robot][self._index[robot]]
        self._issuer.send(robot, x_m, y_m, stamp_s=stamp_s)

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
        with self._cond:
            handed = dict(self._handed)
        for robot, waypoints in self.plan.items():
            if robot in self._finished or robot in self._rejected:
                continue
            if robot in handed:
                if robot not in self._reported_handed:
                    self._reported_handed.add(robot)
                    self._issuer.cancel(robot)
                    log.info("%s follows another issuer's goal: handed over", robot)
                    changed = True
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
            if ack is not None and not ack.accepted and ack.reason.startswith(GOAL_SUPERSEDED):
                # The agent follows a newer goal of someone else's.
                with self._cond:
                    self._handed.setdefault(robot, None)
                self._reported_handed.add(robot)
                log.info("%s follows a newer goal of another issuer: handed over", robot)
                changed = True
                continue
            if ack is not None and not ack.accepted:
                x_m, y_m = waypoints[index]
                self._rejected[robot] = RejectedGoal(robot, index, x_m, y_m, ack.reason)
                changed = True
        return changed

    def _handed_robots(self) -> set[str]:
        with self._cond:
            return set(self._handed)

    def _progress(self, elapsed_s: float) -> Progress:
        return Progress(
            elapsed_s=elapsed_s,
            robot_count=len(self.plan),
            at_goal=tuple(sorted(self._finished)),
            waypoint_index=MappingProxyType(dict(self._index)),
            waypoint_count=MappingProxyType({r: len(w) for r, w in self.plan.items()}),
            rejected=tuple(self._rejected[r] for r in sorted(self._rejected)),
            handed_over=tuple(sorted(self._handed_robots())),
        )
