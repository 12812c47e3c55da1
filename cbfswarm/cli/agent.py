"""``cbfswarm agent``: one robot's agent process."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from cbfswarm.cli import options

DEFAULT_STATUS_RATE_HZ = 10.0
"""Realtime statuses per second (each costs every listener a decode: at 50 Hz and 32
agents, 1,600 a second for the launcher alone); lockstep reports every tick."""

HELP = "run one robot's agent: poses -> commander -> CBF filter -> mapper -> wheels"
DESCRIPTION = (
    "One robot's agent process. Subscribes to the swarm's poses and its own goal, runs P "
    "commander -> deadlock rule -> local CBF (adaptive responsibility: one scalar per "
    "neighbour per tick on its shares key, or half-shared rows; or asks the coordinator's "
    "centralized filter) -> motion mapper -> wheel driver, publishes status. "
    "SIGINT/SIGTERM brake and exit."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.agent.runtime import AgentOptions
    from cbfswarm.config import SwarmConfig

    d = AgentOptions("r0", "swarm")
    parser.add_argument("--id", dest="robot", required=True, help="this robot's id")
    options.add_swarm_option(parser)
    parser.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default=d.clock,
        help="realtime: step on new poses or an own timer; lockstep: answer the simulator's "
        f"ticks (the simulator must use the same) [default: {d.clock}]",
    )
    parser.add_argument(
        "--rate",
        type=options.positive_float,
        default=None,
        metavar="HZ",
        help="realtime control rate [default: 1/dt]",
    )
    parser.add_argument(
        "--pose-source",
        choices=("poses", "frames", "cells"),
        default=d.pose_source,
        help="poses: one message per robot on its pose key (what a mocap relay and the "
        "simulator send); frames: the simulator's tick message with every pose, one message "
        "per tick (cheaper with many robots); cells (realtime): its own pose plus the frame "
        "of the grid cell it is in, so what it receives does not grow with the swarm (the "
        f"simulator needs --cell-frames) [default: {d.pose_source}]",
    )
    parser.add_argument(
        "--cell-size",
        type=options.positive_float,
        default=None,
        metavar="M",
        help="grid cell size for --pose-source cells, m; must match the simulator's "
        "[default: sensing radius + 0.2]",
    )
    parser.add_argument(
        "--status-rate",
        type=options.non_negative_float,
        default=DEFAULT_STATUS_RATE_HZ,
        metavar="HZ",
        help="realtime: publish status at most this often; brakes are reported at once "
        f"whatever the rate; 0: after every step [default: {DEFAULT_STATUS_RATE_HZ:g}]",
    )
    parser.add_argument(
        "--compiled-kernels",
        action="store_true",
        help="solve with the numba kernels: a few us per step instead of ~100 us, but ~140 MB "
        "more memory [default: numpy]",
    )
    parser.add_argument(
        "--arena",
        type=options.positive_float,
        default=d.arena_half_size_m,
        metavar="M",
        help="half size of the arena: goals with |x| or |y| beyond it are rejected, and so "
        "are poses beyond it plus the sensing radius (dropped as bad input) "
        f"[default: {d.arena_half_size_m:g}]",
    )
    parser.add_argument(
        "--known-robots",
        default=None,
        metavar="ID,ID,...",
        help="the swarm's roster: poses of any other robot id are dropped and counted as bad "
        "input [default: accept every valid id]",
    )
    parser.add_argument(
        "--trigger",
        choices=("timer", "pose"),
        default=None,
        help="realtime: step every period (timer) or as soon as a new pose/frame arrives "
        "(pose) [default: pose with frames or cells, timer with poses]",
    )
    parser.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the agent's counters as JSON when it exits (steps, braking for a stale "
        "own pose, stale and lost neighbours, agents lost, bad messages) [default: none]",
    )
    safety = parser.add_argument_group(
        "stale data and lost agents (see docs/faults.md, cbfswarm.agent.staleness)"
    )
    safety.add_argument(
        "--stale-after",
        type=options.positive_float,
        default=d.stale_after_s,
        metavar="S",
        help="a neighbour is reported stale (status stale_neighbors) when its pose is older "
        "than this; the distance kept from it grows by sqrt(2)*alpha*age whatever the age "
        f"[default: {d.stale_after_s:g}]",
    )
    safety.add_argument(
        "--static-after",
        type=options.positive_float,
        default=d.static_after_s,
        metavar="S",
        help="a neighbour pose older than this makes this robot take the pair's whole row, "
        f"robust to the neighbour's motion [default: {d.static_after_s:g}]",
    )
    safety.add_argument(
        "--own-pose-timeout",
        type=options.positive_float,
        default=d.own_pose_timeout_s,
        metavar="S",
        help="realtime: brake and report stale_pose when this robot's own pose is older "
        f"[default: {d.own_pose_timeout_s:g}]",
    )
    safety.add_argument(
        "--own-error",
        type=options.non_negative_float,
        default=d.own_error_m,
        metavar="M",
        help="realtime: error assumed in this robot's own pose, predicted from its stamped "
        "pose with the commands it sent since; kept as extra distance to every neighbour "
        "(the largest error measured in the last second is used when larger) "
        f"[default: {d.own_error_m:g}]",
    )
    options.add_config_options(parser, SwarmConfig)
    options.add_zenoh_options(parser)
    options.add_fault_options(parser)
    options.add_share_fault_options(parser)
    _add_driver_options(parser)


def _add_driver_options(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.agent.runtime.drivers.duckiebot import DEFAULT_SWITCHBOARD_PORT

    group = parser.add_argument_group("wheels")
    group.add_argument(
        "--driver",
        choices=("sim", "duckiebot"),
        default="sim",
        help="sim: publish wheel commands for the simulator; duckiebot: drive a DB21M/DB21J "
        "over DTPS (needs pip install 'cbfswarm[duckiebot]' and --dynamics unicycle) "
        "[default: sim]",
    )
    group.add_argument(
        "--robot-name",
        default=None,
        metavar="NAME",
        help="duckiebot: the robot's Duckietown name (its hostname) [default: --id]",
    )
    group.add_argument(
        "--robot-host",
        default=None,
        metavar="HOST",
        help="duckiebot: the robot's host name or IP [default: NAME.local]",
    )
    group.add_argument(
        "--robot-port",
        type=options.positive_int,
        default=DEFAULT_SWITCHBOARD_PORT,
        metavar="PORT",
        help="duckiebot: DTPS port of the robot's switchboard "
        f"[default: {DEFAULT_SWITCHBOARD_PORT}]",
    )
    group.add_argument(
        "--calibration",
        type=Path,
        default=None,
        metavar="FILE",
        help="wheel kinematics calibration YAML (gain, trim, baseline, radius, k, limit; on "
        "a Duckiebot /data/config/calibrations/kinematics/NAME.yaml) [default: Duckietown's "
        "default calibration]",
    )


def _driver(args: argparse.Namespace, config: Any, session: Any) -> Any:
    """The wheel driver the flags ask for (connects, with retries, before the loop)."""
    from cbfswarm.errors import ConfigError

    if args.driver == "sim":
        given = [
            flag
            for flag, value in (
                ("--robot-host", args.robot_host),
                ("--robot-name", args.robot_name),
            )
            if value is not None
        ]
        if given:
            raise ConfigError(f"{', '.join(given)} only apply with --driver duckiebot")
        from cbfswarm.agent.runtime.drivers.sim import SimWheelDriver

        return SimWheelDriver(
            session, args.swarm, args.robot, options.faults_from_args(args), _calibration(args)
        )
    if config.dynamics != "unicycle":
        raise ConfigError(
            "--driver duckiebot needs --dynamics unicycle: a Duckiebot is a unicycle, and "
            "single-integrator commands carry no (v, omega) for its wheels"
        )
    from cbfswarm.agent.runtime.drivers.duckiebot import DuckiebotConnection, DuckiebotWheelDriver

    calibration = _calibration(args)
    if calibration is None:
        print(
            "cbfswarm agent: no --calibration: using Duckietown's default wheel calibration",
            file=sys.stderr,
        )
    name = args.robot_name or args.robot
    connection = DuckiebotConnection(
        args.robot_host or f"{name}.local", args.robot_port, vehicle=name
    )
    return DuckiebotWheelDriver(args.robot, connection, calibration)


def _calibration(args: argparse.Namespace) -> Any:
    if args.calibration is None:
        return None
    from cbfswarm.agent.runtime.drivers.duckiebot import load_kinematics_calibration

    return load_kinematics_calibration(args.calibration)


def _write_report(path: Path, report: dict[str, Any]) -> None:
    import json

    try:
        path.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    except OSError as error:
        print(f"cbfswarm agent: cannot write --report {path}: {error.strerror}", file=sys.stderr)


def _reasons(report: Any) -> str:
    """`` (pose/future_stamp 3, sim_tick/too_big 1)``: the drops per reason, if any."""
    counts = sorted(report.drops.reasons.items())
    return f" ({', '.join(f'{reason} {n}' for reason, n in counts)})" if counts else ""


def run(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from cbfswarm import wire
    from cbfswarm.agent.runtime import Agent, AgentOptions
    from cbfswarm.config import SwarmConfig

    config = options.config_from_args(args, SwarmConfig)
    agent_options = AgentOptions(
        robot=args.robot,
        swarm=args.swarm,
        clock=args.clock,
        rate_hz=args.rate,
        arena_half_size_m=args.arena,
        pose_source=args.pose_source,
        stale_after_s=args.stale_after,
        static_after_s=args.static_after,
        own_pose_timeout_s=args.own_pose_timeout,
        own_error_m=args.own_error,
        faults=options.faults_from_args(args),
        cell_size_m=args.cell_size,
        trigger=args.trigger,
        status_period_s=None if args.status_rate == 0 else 1.0 / args.status_rate,
        compiled_kernels=args.compiled_kernels,
        share_faults=options.share_faults_from_args(args),
        share_wait_s=args.share_wait,
        known_robots=(
            None
            if args.known_robots is None
            else frozenset(
                wire.validate_id("robot", r.strip()) for r in args.known_robots.split(",")
            )
        ),
    )

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        session = options.session_from_args(args)
        try:
            driver = _driver(args, config, session)
            agent = Agent(agent_options, config, session, driver)
            report = await agent.run(stop)
        finally:
            options.close_session(session)
        messages_per_s, bytes_per_s = report.pose_message_rate_per_s()
        if args.report is not None:
            _write_report(args.report, report.to_dict())
        print(
            f"agent {args.robot}: {report.steps} steps, {report.infeasible} braked "
            f"(infeasible or no answer), {report.stale_pose_steps} braked for a stale own pose, "
            f"{report.decode_errors} bad messages dropped{_reasons(report)}, "
            f"{len(report.agents_lost)} agents "
            f"lost; {report.pose_messages} pose messages received "
            f"({messages_per_s:.1f} per s, {bytes_per_s / 1024:.1f} KiB/s while running); "
            f"own pose prediction error up to {1e3 * report.prediction_error_max_m:.2f} mm",
            flush=True,
        )

    asyncio.run(main())
    return 0
