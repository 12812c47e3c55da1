"""``cbfswarm security``: the secured Zenoh profile (init, router)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cbfswarm.cli import options
from cbfswarm.errors import ConfigError

HELP = "secured Zenoh profile: TLS, passwords and access control (init, router)"
DESCRIPTION = "Generate and run a secured Zenoh profile (see docs/security.md)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.wire.security import DEFAULT_ENDPOINT, DEFAULT_HOSTS

    actions = parser.add_subparsers(dest="security_command", required=True, metavar="ACTION")
    init = actions.add_parser(
        "init",
        help="generate a CA, certificates, passwords and one Zenoh config per role",
        description="Writes router.json5 (run it with `cbfswarm security router`), "
        "coordinator.json5, simulator.json5, agent-<robot>.json5 (each for --zenoh-config), "
        "credentials.txt (the router's password dictionary), ca.pem and profile.json. "
        "Secrets are written mode 0600; the CA private key is not written at all.",
    )
    init.add_argument("--out", type=Path, required=True, help="output directory")
    init.add_argument("--robots", required=True, help="comma-separated robot ids, e.g. r0,r1,r2")
    init.add_argument("--swarm", default="swarm", help="swarm namespace [default: swarm]")
    init.add_argument(
        "--endpoint",
        default=DEFAULT_ENDPOINT,
        help=f"router endpoint the clients connect to [default: {DEFAULT_ENDPOINT}]",
    )
    init.add_argument(
        "--router-listen",
        default=None,
        metavar="ENDPOINT",
        help="router listen endpoint, e.g. tls/0.0.0.0:7447 [default: --endpoint]",
    )
    init.add_argument(
        "--hosts",
        default=",".join(DEFAULT_HOSTS),
        help="comma-separated names/addresses for the router certificate; the host of "
        "--endpoint is always added [default: %(default)s]",
    )
    init.add_argument(
        "--days", type=int, default=365, help="certificate validity in days [default: 365]"
    )
    init.add_argument("--force", action="store_true", help="overwrite an existing profile")
    init.set_defaults(action_handler=_run_init)

    router = actions.add_parser(
        "router",
        help="run the access-control router of a secured profile",
        description="A Zenoh router (this Python process) that authenticates every client "
        "and enforces the profile's access rules. Pass --zenoh-config DIR/router.json5.",
    )
    options.add_zenoh_options(router)
    router.set_defaults(action_handler=_run_router)


def _split(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def run(args: argparse.Namespace) -> int:
    """Dispatch to the action's handler."""
    return int(args.action_handler(args))


def _run_init(args: argparse.Namespace) -> int:
    from cbfswarm.wire.security import init_profile

    profile = init_profile(
        args.out,
        _split(args.robots),
        swarm=args.swarm,
        endpoint=args.endpoint,
        router_listen=args.router_listen,
        hosts=_split(args.hosts),
        days=args.days,
        force=args.force,
    )
    print(f"secured profile for swarm {profile.swarm!r} written to {profile.directory}")
    print(f"  router       cbfswarm security router --zenoh-config {profile.router_config}")
    print(f"  coordinator  --zenoh-config {profile.coordinator_config}")
    print(f"  simulator    --zenoh-config {profile.simulator_config}")
    for robot in profile.robots:
        print(f"  agent {robot:<6} --zenoh-config {profile.agent_config(robot)}")
    print("each config holds a private key and a password: copy it only to its machine")
    return 0


def _run_router(args: argparse.Namespace) -> int:
    from cbfswarm.wire.security import run_router

    if args.zenoh_config is None:
        raise ConfigError("cbfswarm security router needs --zenoh-config DIR/router.json5")
    _check_router_file(args.zenoh_config)
    return options.in_session(args, run_router)


def _check_router_file(path: Path) -> None:
    from cbfswarm.wire.session import make_config

    config = json.loads(str(make_config((), (), path)))
    if config.get("mode") != "router":
        raise ConfigError(f"{path}: mode is {config.get('mode')!r}, the router needs 'router'")
    if not config.get("access_control", {}).get("enabled"):
        raise ConfigError(f"{path}: access_control is not enabled")
