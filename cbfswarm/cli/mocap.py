"""``cbfswarm mocap``: relay a motion-capture rig to the swarm."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

from cbfswarm.cli import options

log = logging.getLogger("cbfswarm.coordinator.mocap")

HELP = "relay a motion-capture rig (vicon, optitrack, qualisys, vrpn, mock) as robot poses"
DESCRIPTION = """\
Relay a motion-capture rig to the swarm: every rig frame, each rigid body named in the
bodies file is projected to a planar pose and published as a Pose (source "mocap") on
cbfswarm/<swarm>/<robot>/pose, so poses arrive at the rig's rate. SIGINT/SIGTERM stop it.

Units and frames: the rig frame is the mocap system's world frame (libmotioncapture
reports metres; set [arena] units = "mm" or "cm" if yours streams those). The arena frame
is the swarm's frame (goals, safety distance): z up, x and y on the floor. The bodies file
gives the rig's up axis (up_axis = "z", or "y" for Y-up rigs such as OptiTrack's default),
the arena origin in the rig floor plane (origin_m = [x, y], metres) and the angle of the
arena x axis counter-clockwise from the rig x axis (yaw_rad, radians). Published x_m, y_m
are metres in the arena frame; theta_rad is the heading of the body's x axis on the floor,
counter-clockwise from the arena x axis, plus the body's heading_offset_rad.

Bodies file (TOML):
  frame = "world"
  [arena]
  units = "m"
  up_axis = "z"
  origin_m = [0.0, 0.0]
  yaw_rad = 0.0
  [[body]]
  name = "duckie01"
  robot = "db1"
  heading_offset_rad = 0.0
"""


def _rig_option(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.coordinator.mocap.rig import KNOWN_SYSTEMS

    group = parser.add_argument_group("motion capture")
    group.add_argument(
        "--system",
        required=True,
        metavar="SYSTEM",
        help=f"motioncapture backend: {', '.join(KNOWN_SYSTEMS)} (mock: a simulated rig with "
        "fixed bodies, see --rig-option)",
    )
    group.add_argument(
        "--host", default=None, help="the rig's host name or IP address (required except for mock)"
    )
    group.add_argument(
        "--bodies",
        type=Path,
        required=True,
        metavar="FILE",
        help="TOML bodies file: [[body]] name -> robot, and the [arena] frame transform",
    )
    options.add_swarm_option(group)
    group.add_argument(
        "--rig-option",
        type=_rig_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="backend option passed to motioncapture.connect (repeatable), e.g. port=22222 "
        "(qualisys), interface_ip=192.0.2.5 (optitrack); mock: "
        "rigid_bodies='db1(x,y,z,qw,qx,qy,qz);db2(...)' (positions in rig units, quaternion w "
        "first) and frequency=HZ (integer, default 100)",
    )
    group.add_argument(
        "--connect-timeout",
        type=options.positive_float,
        default=5.0,
        metavar="S",
        help="give up when the rig's server (vicon, qualisys, vrpn) does not answer within "
        "this many seconds [default: 5]",
    )
    group.add_argument(
        "--max-frames",
        type=options.positive_int,
        default=None,
        help="stop after this many rig frames [default: run until SIGINT/SIGTERM]",
    )
    group.add_argument(
        "--stats-period",
        type=options.non_negative_float,
        default=5.0,
        metavar="SECONDS",
        help="print the counters to stderr this often, 0 = never [default: 5]",
    )
    group.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the final counters (JSON) here on exit",
    )
    group.add_argument("--quiet", action="store_true", help="no periodic or final counters")
    options.add_zenoh_options(parser)


def run(args: argparse.Namespace) -> int:
    """Run the relay until SIGINT/SIGTERM, ``--max-frames`` or a rig error.

    The rig is read on a worker thread; the main thread handles signals. The vendors' SDKs
    may hold the interpreter while they connect, so the server is probed first (a clear
    error instead of a hang) and, while connecting, SIGINT/SIGTERM keep their default
    action (the process ends at once: nothing is published yet).

    Returns:
        0 on a clean stop, 1 if the rig failed while running.
    """
    from cbfswarm.coordinator.mocap import (
        MocapRelay,
        RelayCounters,
        check_mock_options,
        connect_rig,
        load_mocap_config,
        probe_rig,
        relay_frames,
    )
    from cbfswarm.errors import CbfSwarmError, ConfigError
    from cbfswarm.wire import validate_id

    config = load_mocap_config(args.bodies)
    validate_id("swarm", args.swarm)
    if args.system != "mock" and not args.host:
        raise ConfigError(f"--host is required for --system {args.system}")
    rig_options = dict(args.rig_option)
    if args.system == "mock":
        check_mock_options(rig_options)  # before the session and the thread: a plain error
    quiet = bool(args.quiet)
    if not quiet:
        where = f" at {args.host}" if args.host else ""
        print(f"mocap: connecting to {args.system}{where}", file=sys.stderr, flush=True)
    probe_rig(args.system, args.host, rig_options, args.connect_timeout)
    stop = threading.Event()
    failure: list[BaseException] = []
    last_stats = [time.monotonic()]
    connected = threading.Event()
    if args.system == "mock":
        connected.set()  # the mock connects at once, in Python's hands

    def on_frame(counters: RelayCounters) -> None:
        if quiet or args.stats_period <= 0:
            return
        now = time.monotonic()
        if now - last_stats[0] >= args.stats_period:
            last_stats[0] = now
            print(f"mocap: {counters.describe()}", file=sys.stderr, flush=True)

    def serve(session: Any) -> int:
        with MocapRelay(session, args.swarm, config) as relay:

            def work() -> None:
                try:
                    rig = connect_rig(args.system, args.host, rig_options)
                    connected.set()
                    if stop.is_set():
                        return
                    if not quiet:
                        robots = ", ".join(f"{b.body_name}->{b.robot}" for b in config.bodies)
                        print(
                            f"mocap: relaying {robots} to swarm {args.swarm}",
                            file=sys.stderr,
                            flush=True,
                        )
                    relay_frames(rig, relay, stop, args.max_frames, on_frame)
                except BaseException as error:  # re-raised on the main thread
                    failure.append(error)
                finally:
                    stop.set()

            worker = threading.Thread(target=work, name="mocap-rig", daemon=True)
            with _Signals(stop, connected) as signals:
                signals.poll()
                worker.start()
                while not stop.wait(0.2):
                    signals.poll()
            # A rig that stopped streaming keeps the worker in waitForNextFrame: give it a
            # frame period or two, then leave it (a daemon thread) and exit anyway.
            worker.join(2.0)
            if worker.is_alive():
                log.warning("the rig did not return a frame within 2 s of the stop; exiting anyway")
            counters = relay.counters
        if args.report is not None:
            args.report.write_text(
                json.dumps(counters.to_dict(), indent=2) + "\n", encoding="utf-8"
            )
        if not quiet:
            print(f"mocap: stopped; {counters.describe()}", file=sys.stderr, flush=True)
        if failure:
            error = failure[0]
            if isinstance(error, CbfSwarmError):
                raise error
            print(f"mocap: the rig failed: {type(error).__name__}: {error}", file=sys.stderr)
            return 1
        return 0

    return options.in_session(args, serve)


class _Signals:
    """SIGINT/SIGTERM while the relay runs (main thread only; previous handlers restored).

    Until the rig is connected they keep their default action, which ends the process at
    once: a connecting SDK may hold the interpreter, so a Python handler would never run,
    and nothing has been published yet. Once :meth:`poll` sees the connection, they set
    ``stop`` instead, for a clean stop with the final counters.
    """

    def __init__(self, stop: threading.Event, connected: threading.Event) -> None:
        self.stop = stop
        self.connected = connected
        self.previous: dict[int, Any] = {}
        self._main = threading.current_thread() is threading.main_thread()
        self._handling = False

    def __enter__(self) -> _Signals:
        if self._main:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, signal.SIG_DFL)
        return self

    def poll(self) -> None:
        """Take over the signals once connected (call from the main thread's loop)."""
        if not self._main or self._handling or not self.connected.is_set():
            return

        def handler(signum: int, frame: FrameType | None) -> None:
            self.stop.set()

        for sig in self.previous:
            signal.signal(sig, handler)
        self._handling = True

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self.previous.items():
            signal.signal(sig, previous)
