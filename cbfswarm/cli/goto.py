"""``cbfswarm goto``: send one robot of a live swarm to a point."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from cbfswarm.cli import options

HELP = "send one robot of a live swarm to a point"
DESCRIPTION = "Send ROBOT a goal (x, y in m, world frame) and wait for its answer."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.coordinator.goals import DEFAULT_GOTO_TIMEOUT_S
    from cbfswarm.wire import DEFAULT_ARENA_HALF_SIZE_M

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
        default=DEFAULT_ARENA_HALF_SIZE_M,
        metavar="M",
        help="refuse goals with |x| or |y| beyond this many metres without sending them "
        f"(the agents' arena) [default: {DEFAULT_ARENA_HALF_SIZE_M:g}]",
    )
    options.add_zenoh_options(parser)


def run(args: argparse.Namespace) -> int:
    """Send one goal and wait for the agent's answer (issuer id ``operator``).

    Returns:
        0 accepted, 1 rejected, 2 no answer within ``--timeout``.
    """
    return options.in_session(args, lambda session: send_goal(args, session))


def send_goal(args: argparse.Namespace, session: Any) -> int:
    """:func:`run` on an open session."""
    from cbfswarm.coordinator.goals import GoalIssuer

    where = f"({args.x:.2f}, {args.y:.2f})"
    with GoalIssuer(session, args.swarm, "operator", arena_half_size_m=args.arena) as issuer:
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
    print(
        f"{args.robot} rejected goal {where}: {ack.reason or 'no reason given'}",
        file=sys.stderr,
    )
    return 1
