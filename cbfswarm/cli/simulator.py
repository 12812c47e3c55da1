"""``cbfswarm simulator``: the world of a multi-process swarm."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any

from cbfswarm.cli import options

HELP = "run the simulator process (world + motion-capture stand-in) for agents"
DESCRIPTION = (
    "The world of a multi-process swarm: integrates every robot's wheel command and "
    "publishes poses as a motion-capture rig would (per-robot pose keys and one frame per "
    "tick), lockstep or realtime."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.sim.process import SimulatorOptions
    from cbfswarm.sim.runner import SimConfig

    defaults = SimulatorOptions()
    group = parser.add_argument_group("simulator process")
    options.add_swarm_option(group)
    group.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default=defaults.clock,
        help="lockstep: wait for every agent's command at each tick (reproduces the "
        "in-process run); realtime: wall-clock ticks of dt; the agents must use the same "
        f"[default: {defaults.clock}]",
    )
    group.add_argument(
        "--tick-timeout",
        type=options.positive_float,
        default=defaults.tick_timeout_s,
        metavar="S",
        help="lockstep: seconds to wait for the commands of one tick; a robot whose command "
        f"is late brakes for that tick [default: {defaults.tick_timeout_s:g}]",
    )
    group.add_argument(
        "--cell-frames",
        action="store_true",
        help="also publish one frame per grid cell each tick, for agents with --pose-source "
        "cells (see --cell-size)",
    )
    group.add_argument(
        "--cell-size",
        type=options.positive_float,
        default=None,
        metavar="M",
        help="grid cell size in m [default: the agents' sensing radius + 0.2, computed from "
        "the same flags]",
    )
    group.add_argument(
        "--wheel-timeout",
        type=options.positive_float,
        default=defaults.wheel_timeout_s,
        metavar="S",
        help="realtime: a robot whose latest wheel command is older than this stops, like a "
        f"Duckiebot's own safety stop [default: {defaults.wheel_timeout_s:g}]",
    )
    group.add_argument(
        "--ignore-expiry",
        action="store_true",
        help="realtime: apply each wheel command until the next one (or --wheel-timeout) even "
        "past its valid_until deadline, as before commands expired: for comparisons only, "
        "unsafe on an overloaded machine",
    )
    group.add_argument(
        "--start-timeout",
        type=options.positive_float,
        default=defaults.start_timeout_s,
        metavar="S",
        help="seconds to wait for every agent (liveliness token + status with a goal) before "
        f"tick 0 [default: {defaults.start_timeout_s:g}]",
    )
    group.add_argument(
        "--lost-timeout",
        type=options.positive_float,
        default=defaults.lost_timeout_s,
        metavar="S",
        help="end the run (agents_lost) when no agent has been alive for this long; "
        "meanwhile every robot brakes (a restarted router drops every agent for a few "
        f"seconds) [default: {defaults.lost_timeout_s:g}]",
    )
    group.add_argument(
        "--hold",
        action="store_true",
        help="keep running after every robot reached its goal (and past --max-steps) until "
        "stopped (SIGINT/SIGTERM), for integration work",
    )
    options.add_scenario_options(parser)
    options.add_config_options(parser, SimConfig)
    options.add_zenoh_options(parser)
    options.add_fault_options(parser)
    options.add_output_options(parser, "results/swarm", plots=False)


def run(args: argparse.Namespace) -> int:
    """Run the simulator; 0 on success, 1 if the agents never showed up. SIGINT /
    SIGTERM stop the run cleanly, outputs included."""
    from cbfswarm.sim.runner import SimConfig

    scenario, config = options.scenario_and_config(args, SimConfig)
    return options.in_session(args, lambda session: serve(args, scenario, config, session))


def serve(args: argparse.Namespace, scenario: Any, config: Any, session: Any) -> int:
    """:func:`run` on an open session."""
    from cbfswarm.experiments.reporting import prepare_out_dir
    from cbfswarm.sim.process import SimulatorOptions, SimulatorProcess
    from cbfswarm.wire.cells import default_cell_size_m

    simulator_options = SimulatorOptions(
        swarm=args.swarm,
        clock=args.clock,
        tick_timeout_s=args.tick_timeout,
        start_timeout_s=args.start_timeout,
        out_dir=prepare_out_dir(args.out),
        wheel_timeout_s=args.wheel_timeout,
        lost_timeout_s=args.lost_timeout,
        hold=args.hold,
        enforce_expiry=not args.ignore_expiry,
        faults=options.faults_from_args(args),
        cell_size_m=(
            (args.cell_size or default_cell_size_m(config.effective_sensing_radius_m()))
            if args.cell_frames
            else None
        ),
    )

    simulator = SimulatorProcess(scenario, config, simulator_options, session)
    stop = threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, lambda *_: stop.set())
    try:
        report = simulator.run(stop)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
    if not report.started:
        print(f"simulator: agents did not all show up ({report.end_reason})", file=sys.stderr)
        return 1
    reach = "n/a" if report.reach_time_s is None else f"{report.reach_time_s:.2f} s"
    print(
        f"simulator: {report.ticks} ticks ({report.end_reason}) at "
        f"{report.tick_rate_hz:.1f} Hz, reached all: {report.reached_all} ({reach}), "
        f"timeouts {report.timeouts}, missed {report.missed_ticks}, decode errors "
        f"{report.decode_errors}, saturated commands {report.saturated_commands}, goal "
        f"changes {report.goal_changes}; outputs in {simulator_options.out_dir}"
    )
    return 0
