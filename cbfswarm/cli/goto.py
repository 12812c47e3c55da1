"""``cbfswarm goto``: send one robot of a live swarm to a point."""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import threading
import time
from typing import Any

from cbfswarm.cli import options

HELP = "send one robot of a live swarm to a point"
DESCRIPTION = (
    "Send ROBOT a goal (x, y in m, world frame) and wait for its answer; with --wait, also "
    "until it is there. The goal replaces the robot's current one for the rest of the run "
    "(a later goal, from anyone, replaces it in turn)."
)

ISSUER = "operator"
"""Issuer id of the goals ``goto`` sends."""

LIVELINESS_WAIT_S = 1.0
"""How long ``goto`` listens for the swarm's liveliness tokens to say which robots exist."""

EXIT_ACCEPTED, EXIT_REJECTED, EXIT_NO_ANSWER, EXIT_NOT_ARRIVED = 0, 1, 2, 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.coordinator.goals import DEFAULT_GOTO_TIMEOUT_S
    from cbfswarm.coordinator.process import DEFAULT_TOLERANCE_M

    parser.add_argument("robot", help="robot id (r0, r1, ... in a launched swarm)")
    parser.add_argument("x", type=options.finite_float, help="goal x in m")
    parser.add_argument("y", type=options.finite_float, help="goal y in m")
    parser.add_argument(
        "--heading",
        type=options.finite_float,
        default=None,
        metavar="RAD",
        help="final heading in rad [default: any]",
    )
    options.add_swarm_option(parser)
    parser.add_argument(
        "--timeout",
        type=options.positive_float,
        default=DEFAULT_GOTO_TIMEOUT_S,
        metavar="S",
        help=f"seconds to wait for the agent's answer [default: {DEFAULT_GOTO_TIMEOUT_S:g}]",
    )
    parser.add_argument(
        "--arena",
        type=options.positive_float,
        default=None,
        metavar="M",
        help="refuse goals with |x| or |y| beyond this many metres without sending them "
        "[default: no check here: the agent, which knows its arena, answers]",
    )
    parser.add_argument(
        "--wait",
        action="store_true",
        help="after the agent accepted the goal, wait until the robot is there (its status "
        "puts it within --tolerance of the goal); exit status 3 if it is not within "
        "--wait-timeout or its goal is replaced first",
    )
    parser.add_argument(
        "--wait-timeout",
        type=options.positive_float,
        default=300.0,
        metavar="S",
        help="with --wait: seconds to wait for the arrival [default: 300]",
    )
    parser.add_argument(
        "--tolerance",
        type=options.positive_float,
        default=DEFAULT_TOLERANCE_M,
        metavar="M",
        help="with --wait: the robot is there within this distance of the goal "
        f"[default: {DEFAULT_TOLERANCE_M:g}, the agents' default goal tolerance]",
    )
    options.add_zenoh_options(parser)


def run(args: argparse.Namespace) -> int:
    """Send one goal and wait for the agent's answer (issuer id ``operator``).

    Returns:
        0 accepted (and, with ``--wait``, arrived), 1 rejected, 2 no answer within
        ``--timeout``, 3 (``--wait``) not there within ``--wait-timeout`` or its goal
        was replaced first.
    """
    return options.in_session(args, lambda session: send_goal(args, session))


def send_goal(args: argparse.Namespace, session: Any) -> int:
    """:func:`run` on an open session."""
    from cbfswarm.coordinator.goals import GoalIssuer

    where = f"({args.x:.2f}, {args.y:.2f})"
    robots = _Roster(session, args.swarm)
    watcher = _Arrival(session, args.swarm, args.robot) if getattr(args, "wait", False) else None
    try:
        with GoalIssuer(session, args.swarm, ISSUER, arena_half_size_m=args.arena) as issuer:
            issuer.send(args.robot, args.x, args.y, args.heading)
            ack = issuer.wait(args.robot, args.timeout)
        if ack is None:
            print(_no_answer(args, robots.seen()), file=sys.stderr)
            return EXIT_NO_ANSWER
        if not ack.accepted:
            print(
                f"{args.robot} rejected goal {where}: {ack.reason or 'no reason given'}",
                file=sys.stderr,
            )
            return EXIT_REJECTED
        print(f"{args.robot} accepted goal {where}", flush=True)
        if watcher is None:
            return EXIT_ACCEPTED
        return watcher.wait(args, where)
    finally:
        robots.close()
        if watcher is not None:
            watcher.close()


def _no_answer(args: argparse.Namespace, robots: set[str]) -> str:
    """Why nobody answered, as plainly as the swarm's liveliness tokens tell."""
    if robots and args.robot not in robots:
        listed = ", ".join(sorted(robots)[:20]) + (" ..." if len(robots) > 20 else "")
        return f"no robot {args.robot!r} in swarm {args.swarm!r}: its robots are {listed}"
    if robots:
        return (
            f"{args.robot} (swarm {args.swarm!r}) is up but did not answer within "
            f"{args.timeout:g} s: its agent may be overloaded; try a longer --timeout"
        )
    return (
        f"no agent of swarm {args.swarm!r} is reachable within {args.timeout:g} s: is the "
        "swarm running, and are --swarm and --connect (the endpoint the launcher printed) "
        "right?"
    )


class _Roster:
    """The robots of a swarm whose agents hold a liveliness token (history included)."""

    def __init__(self, session: Any, swarm: str) -> None:
        from cbfswarm import wire
        from cbfswarm.errors import DecodeError

        self._robots: set[str] = set()
        self._lock = threading.Lock()

        def on_alive(sample: Any) -> None:
            try:
                robot = wire.parse_robot_key(str(sample.key_expr)).robot
            except DecodeError:
                return
            with self._lock:
                self._robots.add(robot)

        self._subscriber = session.liveliness().declare_subscriber(
            wire.alive_key(swarm, "*"), on_alive, history=True
        )
        self._started = time.monotonic()

    def seen(self) -> set[str]:
        # Tokens already there arrive within moments of the subscription.
        time.sleep(max(0.0, self._started + LIVELINESS_WAIT_S - time.monotonic()))
        with self._lock:
            return set(self._robots)

    def close(self) -> None:
        with contextlib.suppress(Exception):  # the session may be closing
            self._subscriber.undeclare()


class _Arrival:
    """Follows one robot's status: position and current goal."""

    def __init__(self, session: Any, swarm: str, robot: str) -> None:
        from cbfswarm import wire
        from cbfswarm.wire.receive import Receiver

        self._cond = threading.Condition()
        self._status: Any = None
        receiver = Receiver(f"goto {robot}")

        def on_status(sample: Any) -> None:
            status = receiver.decode(sample, wire.AgentStatus, robot_key=True)
            if status is not None:
                with self._cond:
                    self._status = status
                    self._cond.notify_all()

        self._subscriber = session.declare_subscriber(wire.status_key(swarm, robot), on_status)

    def wait(self, args: argparse.Namespace, where: str) -> int:
        deadline = time.monotonic() + args.wait_timeout
        mine = False  # its status showed this goal once (a replacement is seen after)
        with self._cond:
            while True:
                status = self._status
                if status is not None and status.goal_x_m is not None:
                    goal = (status.goal_x_m, status.goal_y_m)
                    ours = math.hypot(goal[0] - args.x, goal[1] - args.y) <= 1e-9
                    mine = mine or ours
                    if mine and not ours:
                        print(
                            f"{args.robot}'s goal was replaced by ({goal[0]:.2f}, "
                            f"{goal[1]:.2f}) before it reached {where}",
                            file=sys.stderr,
                        )
                        return EXIT_NOT_ARRIVED
                    if ours and status.x_m is not None and status.y_m is not None:
                        distance = math.hypot(status.x_m - args.x, status.y_m - args.y)
                        if distance <= args.tolerance:
                            print(f"{args.robot} reached {where}", flush=True)
                            return EXIT_ACCEPTED
                left = deadline - time.monotonic()
                if left <= 0:
                    print(
                        f"{args.robot} did not reach {where} within {args.wait_timeout:g} s",
                        file=sys.stderr,
                    )
                    return EXIT_NOT_ARRIVED
                self._cond.wait(min(left, 0.5))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._subscriber.undeclare()
