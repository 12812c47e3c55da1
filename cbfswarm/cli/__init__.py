"""The ``cbfswarm`` command line: one module per command, shared options in
:mod:`cbfswarm.cli.options`.

Every command module has ``HELP`` (one line), ``DESCRIPTION``, ``add_arguments(parser)``
and ``run(args) -> int``. Only the module of the command being run is imported, so an
agent process does not load the simulator, the plots or the comparison suite.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from collections.abc import Sequence
from types import ModuleType

from cbfswarm import __version__
from cbfswarm.cli.options import run_command

__all__ = ["COMMANDS", "build_parser", "main"]

COMMANDS: dict[str, str] = {
    "sim": "simulate a swarm in-process and write metrics, trajectory and plots",
    "launch": "run a multi-process swarm on this machine (simulator, coordinator, one agent "
    "per robot) and write metrics, trajectory and plots",
    "agent": "run one robot's agent: poses -> commander -> CBF filter -> mapper -> wheels",
    "simulator": "run the simulator process (world + motion-capture stand-in) for agents",
    "coordinator": "issue goals to a live swarm (scenario or waypoint file) and report progress",
    "goto": "send one robot of a live swarm to a point",
    "mocap": "relay a motion-capture rig (vicon, optitrack, qualisys, vrpn, mock) as poses",
    "compare": "the decentralized filter against the centralized one on the same runs: table, "
    "JSON/CSV and a Markdown report with plots",
    "suite": "run a seeded randomized suite of scenarios and measure how many finish",
    "security": "secured Zenoh profile: TLS, passwords and access control (init, router)",
    "record": "record every message of a live swarm (simulated or real robots) into an MCAP file",
    "report": "metrics, plots and the filter's decisions of a recorded run (MCAP file)",
    "view": "watch a live swarm in the browser, or replay a recording",
    "router": "run a Zenoh router (no zenohd needed): every swarm process connects as a client",
}
"""Command -> its one-line help (module ``cbfswarm.cli.<command>``)."""

_EPILOG = """\
quick start:
  cbfswarm launch --agents 8 --clock lockstep --out results/demo   # multi-process swarm
  cbfswarm sim --agents 32 --filter local --out results/sim        # the same in one process
run `cbfswarm COMMAND --help` for a command's options."""


def _module(command: str) -> ModuleType:
    return importlib.import_module(f"cbfswarm.cli.{command}")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with ``only``, only that command's options are built (the
    others are listed with their help)."""
    parser = argparse.ArgumentParser(
        prog="cbfswarm",
        description="Control-barrier-function safety layer for robot swarms: simulate, run "
        "agents over Zenoh, compare filters.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"cbfswarm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command, help_text in COMMANDS.items():
        if only is not None and command != only:
            sub.add_parser(command, help=help_text)
            continue
        module = _module(command)
        command_parser = sub.add_parser(
            command,
            help=help_text,
            description=getattr(module, "DESCRIPTION", help_text),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(command_parser)
        command_parser.set_defaults(handler=module.run)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    for token in argv:
        if token in COMMANDS:
            return token
        if not token.startswith("-"):
            return None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cbfswarm`` console script and ``python -m cbfswarm``."""
    # A process started with SIGINT ignored (``cmd &`` from a script) would not stop on
    # Ctrl-C or on a parent's SIGINT: restore the default that everything here relies on.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    arguments = list(sys.argv[1:] if argv is None else argv)
    command = _command_of(arguments)
    try:
        parser = build_parser(only=command)
        if not arguments:
            parser.print_help()
            return 0
        try:
            args = parser.parse_args(arguments)
        except SystemExit as done:  # --help, --version, or a usage error argparse printed
            return done.code if isinstance(done.code, int) else 2
        if getattr(args, "handler", None) is None:
            parser.print_help()
            return 0
        return run_command(args.command, args.handler, args)
    except KeyboardInterrupt:  # Ctrl-C while loading, before the command runs
        print(f"cbfswarm {command or ''}: interrupted".replace("  ", " "), file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
