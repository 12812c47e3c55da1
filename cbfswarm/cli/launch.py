"""``cbfswarm launch``: a whole swarm on this machine, one process per robot."""

from __future__ import annotations

import argparse
from pathlib import Path

from cbfswarm.cli import options
from cbfswarm.errors import ConfigError

HELP = "run a multi-process swarm on this machine and write metrics, trajectory and plots"
DESCRIPTION = (
    "Starts the simulator, the coordinator and one agent process per robot on loopback "
    "(Zenoh peers, no router; or clients of a router: --topology router, --router, "
    "--secure), shows progress, collects telemetry, writes metrics.json, trajectory.npz "
    "and plots like `cbfswarm sim`, and stops every process it started, also on Ctrl-C or "
    "when a child fails. It ends when every robot is at its current goal (goals changed "
    "live, e.g. with `cbfswarm goto`, count), or with --hold when stopped. --secure runs "
    "every process as its role of a throw-away secured profile (TLS, passwords, access "
    "control) through the profile's router."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.sim.runner import SimConfig

    group = parser.add_argument_group("swarm processes")
    group.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: the simulator waits for every agent each tick (reproducible); "
        "realtime: wall-clock stepping [default: lockstep]",
    )
    options.add_swarm_option(group)
    group.add_argument(
        "--timeout",
        type=options.positive_float,
        default=None,
        metavar="S",
        help="stop after this many seconds of wall time, write the outputs so far and exit "
        "with status 1 [default: none]",
    )
    group.add_argument(
        "--hold",
        action="store_true",
        help="keep the swarm running after every robot reached its goal, until stopped "
        "(Ctrl-C / SIGTERM: outputs are then written, exit status 0): a live swarm for "
        "integration work; --max-steps does not apply",
    )
    group.add_argument(
        "--arena",
        type=options.positive_float,
        default=None,
        metavar="M",
        help="half size of the agents' arena in m: goals with |x| or |y| beyond it are "
        "rejected [default: twice the scenario's extent, at least the extent + 1]",
    )
    group.add_argument(
        "--lease-ms",
        type=options.positive_int,
        default=None,
        metavar="MS",
        help="Zenoh transport lease of every process in ms: how soon a frozen agent counts "
        "as gone [default: Zenoh's 10000]",
    )
    group.add_argument(
        "--topology",
        choices=("mesh", "router"),
        default=None,
        help="mesh: every process a Zenoh peer of every other; router: the launcher routes "
        "and every process is its client (N links instead of N^2/2: use it for large "
        "swarms) [default: mesh]",
    )
    group.add_argument(
        "--router",
        default=None,
        metavar="ENDPOINT",
        help="a running router (`cbfswarm router`, e.g. on a base station) that the "
        "launcher and every process connect to as clients, e.g. tcp/192.0.2.10:7447 "
        "[default: none]",
    )
    group.add_argument(
        "--secure",
        action="store_true",
        help="generate a throw-away secured profile (TLS, mutual certificates, passwords, "
        "access control) in a temporary folder removed at the end, run its router, and "
        "run every process as its role through it (needs the secure extra)",
    )
    group.add_argument(
        "--profile",
        type=Path,
        default=None,
        metavar="DIR",
        help="secured: every process uses its role's config from this `cbfswarm security "
        "init` folder; its router runs elsewhere (`cbfswarm security router`) [default: none]",
    )
    group.add_argument(
        "--remote-agents",
        action="store_true",
        help="start no agent: write each robot's agent command line to "
        "OUT/agent_commands.json and wait for the agents to join from elsewhere (needs "
        "--router or --profile)",
    )
    group.add_argument(
        "--start-timeout",
        type=options.positive_float,
        default=None,
        metavar="S",
        help="how long the simulator waits for every agent before tick 0 [default: the "
        "simulator's 60]",
    )
    group.add_argument(
        "--lost-timeout",
        type=options.positive_float,
        default=None,
        metavar="S",
        help="the simulator ends the run when no agent has been alive for this long "
        "[default: the simulator's 30]",
    )
    group.add_argument(
        "--ignore-expiry",
        action="store_true",
        help="the simulator applies each wheel command past its deadline (until the next one "
        "or its 1 s watchdog), as before commands expired: for comparisons only, unsafe on an "
        "overloaded machine",
    )
    group.add_argument(
        "--pose-source",
        choices=("frames", "cells", "poses"),
        default="frames",
        help="how agents get poses: frames (one message per tick with every pose), cells "
        "(realtime; each agent hears only the grid cell it is in) or poses (one message "
        "per robot per tick, as from a mocap relay) [default: frames]",
    )
    group.add_argument(
        "--trigger",
        choices=("timer", "pose"),
        default=None,
        help="agents' realtime stepping: own timer, or on each new frame "
        "[default: the agents' default]",
    )
    group.add_argument(
        "--status-rate",
        type=options.non_negative_float,
        default=None,
        metavar="HZ",
        help="agents' realtime status rate; 0: after every step [default: the agents' default, 10]",
    )
    group.add_argument(
        "--restart-agents",
        action="store_true",
        help="start an agent again when it dies (up to 3 times each) instead of stopping the "
        "swarm; the others avoid it alone meanwhile",
    )
    group.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="FILE",
        help="also record every message of the run into this MCAP file (`cbfswarm report "
        "FILE` and `cbfswarm view FILE` read it; needs the record extra)",
    )
    group.add_argument(
        "--record-topics",
        default=None,
        metavar="LIST",
        help="with --record: only these topics (as `cbfswarm record --topics`) "
        "[default: everything]",
    )
    options.add_scenario_options(parser)
    options.add_config_options(parser, SimConfig)
    options.add_fault_options(parser)
    options.add_share_fault_options(parser)
    options.add_output_options(parser, "results/swarm")


def run(args: argparse.Namespace) -> int:
    from cbfswarm.config import SwarmConfig, config_flags
    from cbfswarm.experiments.launch import ChildFlags, launch
    from cbfswarm.experiments.reporting import prepare_out_dir
    from cbfswarm.sim.runner import SimConfig

    _check_network(args)
    scenario, config = options.scenario_and_config(args, SimConfig)
    prepare_out_dir(args.out)
    if args.record is not None:
        from cbfswarm.cli.record import check_out_file
        from cbfswarm.experiments.record import parse_topics
        from cbfswarm.experiments.recording import require_mcap

        require_mcap()
        check_out_file(args.record, "--record")
        parse_topics(args.record_topics)
    network: list[str] = []
    if args.lease_ms is not None:
        network += ["--lease-ms", str(args.lease_ms)]
    agent: list[str] = []
    if args.trigger is not None:
        agent += ["--trigger", args.trigger]
    if args.status_rate is not None:
        agent += ["--status-rate", str(args.status_rate)]
    flags = ChildFlags(
        world=[*options.scenario_flags(args), *config_flags(config, SimConfig), *network],
        agent=[
            *config_flags(config, SwarmConfig),
            *network,
            *agent,
            *options.share_fault_flags(args),
        ],
        faults=options.fault_flags(args),
    )
    return launch(args, scenario, config, flags)


def _check_network(args: argparse.Namespace) -> None:
    """Refuse flags that contradict each other, in one line."""
    chosen = [
        flag
        for flag, given in (
            ("--router", args.router is not None),
            ("--secure", args.secure),
            ("--profile", args.profile is not None),
        )
        if given
    ]
    if len(chosen) > 1:
        raise ConfigError(f"{' and '.join(chosen)} exclude each other: choose one")
    if chosen and args.topology == "mesh":
        raise ConfigError(f"{chosen[0]} runs every process as a router's client: not a mesh")
    if chosen and args.topology == "router":
        raise ConfigError(
            f"--topology router makes the launcher the router; {chosen[0]} uses another one"
        )
    if args.remote_agents and not (args.router or args.profile):
        raise ConfigError(
            "--remote-agents needs --router ENDPOINT or --profile DIR: an endpoint the "
            "agents on other machines can reach"
        )
    if args.router is not None:
        from cbfswarm.wire.session import make_config

        make_config((), [args.router], mode="client")  # a malformed endpoint, in one line
