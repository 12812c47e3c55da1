#!/usr/bin/env python3
"""Attach to a running cbfswarm swarm, read its poses, send one robot a goal, see the
agent's answer to *this* client, and wait until the robot is there.

Written from docs/protocol.md alone: it needs nothing but `pip install eclipse-zenoh
msgpack` (no cbfswarm import). Start a swarm that keeps running, then point this at the
endpoint the launcher printed:

    cbfswarm launch --agents 4 --clock realtime --hold --out results/live
    python docs/examples/client.py --connect tcp/127.0.0.1:PORT --robot r1 --goal 0.3 0.3

Exit status: 0 the robot arrived, 1 the goal was rejected, 2 no ready swarm / no answer,
3 the robot did not arrive in time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from typing import Any

import msgpack
import zenoh

PROTOCOL_VERSION = 1
DEFAULT_SWARM = "swarm"  # what `cbfswarm launch` and every process use without --swarm
GOAL_TOLERANCE_M = 0.05  # the agents' default: a robot this close to its goal is there
RETRY_S = 0.5  # a put is fire-and-forget: send the goal again until it is answered


def make_config(connect: str) -> zenoh.Config:
    """A loopback peer as every cbfswarm process is: no multicast, explicit endpoints."""
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "peer",
                "scouting": {"multicast": {"enabled": False}},
                "listen": {"endpoints": ["tcp/127.0.0.1:0"]},  # any free port
                "connect": {"endpoints": [connect]},
            }
        )
    )


def unpack(sample: zenoh.Sample, type_tag: str) -> dict[str, Any] | None:
    """Payload -> message map, or None unless it is a version-1 `type_tag` message."""
    try:
        message = msgpack.unpackb(sample.payload.to_bytes())
    except Exception:  # garbage on the wire: not ours to crash on
        return None
    if not isinstance(message, dict) or message.get("v") != PROTOCOL_VERSION:
        return None
    return message if message.get("t") == type_tag else None


class Client:
    """What the Zenoh callbacks (their own threads) found, under one condition."""

    def __init__(self, robot: str, issuer: str) -> None:
        self.robot = robot
        self.issuer = issuer
        self.cond = threading.Condition()
        self.ready = False
        self.poses: dict[str, dict[str, Any]] = {}
        self.goal_stamp_s: float | None = None
        self.ack: dict[str, Any] | None = None

    def on_ready(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.ready = sample.kind == zenoh.SampleKind.PUT
            self.cond.notify_all()

    def on_pose(self, sample: zenoh.Sample) -> None:
        pose = unpack(sample, "pose")
        if pose is None or f"/{pose['r']}/pose" not in str(sample.key_expr):
            return  # only a pose on its own robot's key counts
        with self.cond:
            first = pose["r"] not in self.poses
            self.poses[pose["r"]] = pose
            self.cond.notify_all()
        if first:
            print(
                f"pose {pose['r']:>4}  x={pose['x']:+.3f} m  y={pose['y']:+.3f} m  "
                f"theta={math.degrees(pose['th']):+6.1f} deg  tick={pose['k']}",
                flush=True,
            )

    def on_goal_ack(self, sample: zenoh.Sample) -> None:
        ack = unpack(sample, "goal_ack")
        with self.cond:
            # Every issuer's acks travel on this key (the coordinator's too): ours carry
            # our issuer id and our goal's stamp.
            if ack is None or ack["i"] != self.issuer or ack["gs"] != self.goal_stamp_s:
                return
            if self.ack is None:
                self.ack = ack
                self.cond.notify_all()

    def wait(self, done: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not done():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(min(left, 0.1))
            return True


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True, help="the endpoint the launcher printed")
    parser.add_argument("--swarm", default=DEFAULT_SWARM, help="swarm id [default: swarm]")
    parser.add_argument("--robot", default="r0", help="robot to send (r0, r1, ...)")
    parser.add_argument("--goal", nargs=2, type=float, required=True, metavar=("X_M", "Y_M"))
    parser.add_argument("--issuer", default="client", help="issuer id put in the goal")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds for each wait")
    args = parser.parse_args()
    swarm, robot = args.swarm, args.robot
    x_m, y_m = args.goal
    client = Client(robot, args.issuer)

    with zenoh.open(make_config(args.connect)) as session:
        # 1. Ready: the simulator declares this token once every agent is up with a goal.
        session.liveliness().declare_subscriber(
            f"cbfswarm/{swarm}/sim/ready", client.on_ready, history=True
        )
        if not client.wait(lambda: client.ready, args.timeout):
            print(f"swarm {swarm!r} not ready within {args.timeout:g} s", file=sys.stderr)
            return 2
        print(f"swarm {swarm!r} is ready", flush=True)
        # 2. Poses of every robot, and the answers to goals for ours.
        session.declare_subscriber(f"cbfswarm/{swarm}/*/pose", client.on_pose)
        session.declare_subscriber(f"cbfswarm/{swarm}/{robot}/goal_ack", client.on_goal_ack)
        if not client.wait(lambda: robot in client.poses, args.timeout):
            print(f"no pose of {robot} within {args.timeout:g} s", file=sys.stderr)
            return 2
        # 3. The goal: every field present (h: final heading, nil for any), stamped now;
        # the newest goal (largest s) is the one the agent follows.
        stamp_s = time.time()
        goal = {
            "v": PROTOCOL_VERSION,
            "t": "goal",
            "r": robot,
            "x": float(x_m),
            "y": float(y_m),
            "h": None,
            "s": stamp_s,
            "i": args.issuer,
        }
        with client.cond:
            client.goal_stamp_s = stamp_s
        deadline = time.monotonic() + args.timeout
        while client.ack is None and time.monotonic() < deadline:
            session.put(f"cbfswarm/{swarm}/{robot}/goal", msgpack.packb(goal))
            client.wait(lambda: client.ack is not None, RETRY_S)
        if client.ack is None:
            print(f"no answer from {robot} within {args.timeout:g} s", file=sys.stderr)
            return 2
        print(f"sent goal ({x_m:.2f}, {y_m:.2f}) to {robot} as {args.issuer!r}", flush=True)
        if not client.ack["ok"]:
            print(f"{robot} rejected the goal: {client.ack['why']}", file=sys.stderr)
            return 1
        print(f"{robot} accepted the goal", flush=True)
        # 4. Arrival: its pose within the goal tolerance.
        started = time.monotonic()

        def arrived() -> bool:
            pose = client.poses[robot]
            return math.hypot(pose["x"] - x_m, pose["y"] - y_m) <= GOAL_TOLERANCE_M

        if not client.wait(arrived, args.timeout):
            print(f"{robot} did not arrive within {args.timeout:g} s", file=sys.stderr)
            return 3
        pose = client.poses[robot]
        print(
            f"{robot} arrived at ({pose['x']:.3f}, {pose['y']:.3f}) after "
            f"{time.monotonic() - started:.1f} s",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
