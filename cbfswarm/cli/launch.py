"""``cbfswarm launch``: a whole swarm on this machine, one process per robot."""

from __future__ import annotations

import argparse

from cbfswarm.cli import options

HELP = "run a multi-process swarm on this machine and write metrics, trajectory and plots"
DESCRIPTION = (
    "Starts the simulator, the coordinator and one agent process per robot on loopback "
    "(Zenoh peers, no router), shows progress, collects telemetry, writes metrics.json, "
    "trajectory.npz and plots like `cbfswarm sim`, and stops every process it started, "
    "also on Ctrl-C or when a child fails."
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
        help="give up after this many seconds of wall time [default: none]",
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
        default="mesh",
        help="mesh: every process a Zenoh peer of every other; router: the launcher routes "
        "and every process is its client (N links instead of N^2/2: use it for large "
        "swarms) [default: mesh]",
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
        type=options.positive_float,
        default=None,
        metavar="HZ",
        help="agents' realtime status rate [default: after every step]",
    )
    group.add_argument(
        "--restart-agents",
        action="store_true",
        help="start an agent again when it dies (up to 3 times each) instead of stopping the "
        "swarm; the others avoid it alone meanwhile",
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

    scenario, config = options.scenario_and_config(args, SimConfig)
    prepare_out_dir(args.out)
    network: list[str] = []
    if args.lease_ms is not None:
        network += ["--lease-ms", str(args.lease_ms)]
    if args.topology == "router":
        network += ["--mode", "client"]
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
