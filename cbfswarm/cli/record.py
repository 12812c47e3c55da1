"""``cbfswarm record``: every message of a live swarm into an MCAP file."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from cbfswarm.cli import options

HELP = "record every message of a live swarm (simulated or real robots) into an MCAP file"
DESCRIPTION = (
    "Subscribes to cbfswarm/<swarm>/** and the agents' liveliness tokens and writes every "
    "message with its receive time to an MCAP file: one channel per key, payloads as they "
    "travelled (msgpack, with a JSON Schema per channel) so Foxglove and other MCAP tools "
    "can decode them. Runs until Ctrl-C, SIGTERM or --duration; the file is closed "
    "properly in each case. `cbfswarm report FILE` turns it into metrics and plots, "
    "`cbfswarm view FILE` replays it. Needs the record extra: pip install 'cbfswarm[record]'."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("recording")
    options.add_swarm_option(group)
    group.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="FILE",
        help="the MCAP file to write (replaced if it exists), e.g. run.mcap",
    )
    group.add_argument(
        "--duration",
        type=options.positive_float,
        default=None,
        metavar="S",
        help="stop after this many seconds [default: until Ctrl-C or SIGTERM]",
    )
    group.add_argument(
        "--buffer-mib",
        type=options.positive_int,
        default=64,
        metavar="MIB",
        help="payload that may wait for the disk; beyond it messages are dropped and "
        "counted [default: 64]",
    )
    group.add_argument(
        "--topics",
        default=None,
        metavar="LIST",
        help="record only these topics, comma-separated, from pose, wheels, goal, goal_ack, "
        "status, desired, safe_velocity, alive, tick, cell (e.g. leave out pose for a "
        "simulated swarm: its ticks hold every pose) [default: everything]",
    )
    group.add_argument("--quiet", action="store_true", help="print only errors")
    options.add_zenoh_options(parser)


def check_out_file(path: Path, flag: str = "--out") -> Path:
    """``path`` can be a file to write (its folder is created), or ConfigError."""
    from cbfswarm.errors import ConfigError
    from cbfswarm.experiments.reporting import prepare_out_dir

    if path.is_dir():
        raise ConfigError(f"{flag} {path} is a directory, not a file")
    prepare_out_dir(path.parent, flag)
    return path


def run(args: argparse.Namespace) -> int:
    from cbfswarm.experiments.record import parse_topics
    from cbfswarm.experiments.recording import require_mcap

    require_mcap()  # before joining the swarm: a missing extra is the first thing said
    check_out_file(args.out)
    parse_topics(args.topics)
    return options.in_session(args, lambda session: record(args, session))


def record(args: argparse.Namespace, session: Any) -> int:
    """Record on an open session until stopped; prints the summary line."""
    from cbfswarm.experiments.record import SwarmRecorder, parse_topics
    from cbfswarm.experiments.signals import sigterm_interrupts

    recorder = SwarmRecorder(
        session,
        args.out,
        args.swarm,
        {"source": "cbfswarm record"},
        max_buffer_bytes=args.buffer_mib << 20,
        topics=parse_topics(args.topics),
    )
    terminated: list[bool] = []
    previous = sigterm_interrupts(terminated)
    done = threading.Event()
    try:
        recorder.start()
        if not args.quiet:
            print(
                f"cbfswarm record: recording swarm '{args.swarm}' to {args.out}; Ctrl-C stops",
                flush=True,
            )
        done.wait(args.duration)  # None: until interrupted
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the normal way to stop
        pass
    finally:
        with _signals_ignored():  # a second Ctrl-C must not cut the file short
            report = recorder.stop()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if report.error is not None:
        print(f"cbfswarm record: error: {report.error}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"cbfswarm record: {report.summary()}", flush=True)
    return 0


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """SIGINT and SIGTERM ignored meanwhile (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.signal(signum, signal.SIG_IGN) for signum in _STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
