"""``cbfswarm router``: a plain Zenoh router for a swarm whose processes are its clients."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cbfswarm.cli import options
from cbfswarm.errors import ConfigError

HELP = "run a Zenoh router (no zenohd needed): every swarm process connects as a client"
DESCRIPTION = (
    "A Zenoh router in this Python process, for swarms whose processes run with "
    "--mode client --connect <this router's endpoint>: N links instead of a peer mesh's "
    "N^2/2, one place to restart, and clients that reconnect when it comes back. No "
    "authentication or access control: on a shared network use the secured profile's "
    "`cbfswarm security router` instead (docs/security.md)."
)

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable) [default: {DEFAULT_LISTEN}, every "
        "interface; with --zenoh-config: the file's]",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to connect to (repeatable) [default: none]",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help='Zenoh JSON5 config file with mode "router"; --listen and --connect apply '
        "on top of it",
    )
    group.add_argument(
        "--lease-ms",
        type=options.positive_int,
        default=None,
        metavar="MS",
        help="transport lease in ms: how soon a silent client (a robot off the network) "
        "counts as gone and its liveliness tokens are withdrawn [default: Zenoh's 10000]",
    )


def run(args: argparse.Namespace) -> int:
    from cbfswarm.wire.router import serve_router
    from cbfswarm.wire.session import make_config, open_session

    listen = args.listen
    if listen is None:
        listen = [] if args.zenoh_config is not None else [DEFAULT_LISTEN]
    if args.zenoh_config is not None:
        mode = json.loads(str(make_config((), (), args.zenoh_config))).get("mode")
        if mode != "router":
            raise ConfigError(f"{args.zenoh_config}: mode is {mode!r}, a router needs 'router'")
    session = open_session(listen, args.connect, args.zenoh_config, args.lease_ms, "router")
    try:
        return serve_router(session, "cbfswarm router", listen)
    finally:
        options.close_session(session)
