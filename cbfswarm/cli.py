"""The ``cbfswarm`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from cbfswarm.errors import CbfSwarmError
from cbfswarm.faults import add_fault_arguments, faults_from_args

__all__ = ["main"]

# CLI flag -> SimConfig field, with the help text (units included).
_SIM_OPTIONS: list[tuple[str, str, type, str]] = [
    (
        "--filter",
        "filter",
        str,
        "safety filter: none, central (one QP for all robots) or local "
        "(each robot its own half-shared QP) [default: local]",
    ),
    (
        "--dynamics",
        "dynamics",
        str,
        "robot model: single (single integrator) or unicycle "
        "(Duckiebot, through the motion mapper) [default: single]",
    ),
    (
        "--gamma",
        "gamma_per_s",
        float,
        "CBF gain gamma in 1/s; h stays >= 0 for single integrators "
        "when gamma*dt <= 1; the seed paper's per-step gamma is gamma*dt [default: 1.0]",
    ),
    (
        "--safety-distance",
        "safety_distance_m",
        float,
        "Ds, centre-to-centre distance every pair keeps, in m [default: 0.17]",
    ),
    (
        "--max-speed",
        "max_speed_mps",
        float,
        "alpha, bound on each velocity component, in m/s [default: 0.2]",
    ),
    (
        "--class-k",
        "class_k",
        str,
        "class-K function: linear (kappa(h)=h) or cubic (h^3, the Robotarium's) [default: linear]",
    ),
    (
        "--sensing-radius",
        "sensing_radius_m",
        float,
        "local filter: neighbours beyond this "
        "distance in m are ignored [default: the no-bind radius, where it changes nothing]",
    ),
    ("--dt", "dt_s", float, "control and integration step in s [default: 0.033]"),
    ("--max-steps", "max_steps", int, "stop after this many steps [default: 6000]"),
    ("--controller", "controller", str, "velocity commander: p or pd [default: p]"),
    ("--gain-p", "gain_p_per_s", float, "proportional gain of the commander in 1/s [default: 1.0]"),
    ("--gain-d", "gain_d", float, "derivative gain of the pd commander [default: 0]"),
    (
        "--goal-tolerance",
        "goal_tolerance_m",
        float,
        "a robot this close to its goal (m) has reached it [default: 0.05]",
    ),
    (
        "--mapper",
        "mapper",
        str,
        "unicycle motion mapper: algorithm1 (seed) or near_identity "
        "(Robotarium) [default: algorithm1]",
    ),
    (
        "--theta-max",
        "theta_max_rad",
        float,
        "Algorithm 1: heading errors beyond this (rad) rotate in place [default: pi/2]",
    ),
    ("--gain-v", "gain_v", float, "Algorithm 1: P_v, forward-speed gain [default: 1.0]"),
    (
        "--gain-theta",
        "gain_theta_per_s",
        float,
        "Algorithm 1: P_theta, turn gain in 1/s [default: 4.0]",
    ),
    (
        "--deadlock",
        "deadlock",
        str,
        "deadlock handling: right_hand (blocked robots keep right) or "
        "none (the plain formulation) [default: right_hand]",
    ),
]


def _add_scenario_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("scenario")
    group.add_argument(
        "--scenario",
        default="circle",
        help="circle (swap to antipodes, the seed's experiment), swaps (random "
        "pairwise swaps), crossing (two groups at right angles) or head_on "
        "(two robots on a line) [default: circle]",
    )
    group.add_argument(
        "--scenario-file",
        type=Path,
        default=None,
        help="TOML file with [[robot]] start/goal entries and an optional "
        "[options] table of these flags (flags given here win); replaces --scenario",
    )
    group.add_argument("--agents", type=int, default=8, help="number of robots [default: 8]")
    group.add_argument(
        "--radius",
        type=float,
        default=1.0,
        help="circle radius in m (head_on: half the distance) [default: 1.0]",
    )
    group.add_argument(
        "--noise",
        type=float,
        default=0.001,
        help="std of the start perturbation in m; 0 keeps perfect symmetry [default: 0.001]",
    )
    group.add_argument("--seed", type=int, default=0, help="random seed [default: 0]")


def _add_sim_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("filter, robots and controller")
    for flag, dest, kind, text in _SIM_OPTIONS:
        group.add_argument(flag, dest=dest, type=kind, default=None, help=text)


def _sim_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "sim",
        help="simulate a swarm in-process and write metrics, trajectory and plots",
        description="Simulate a swarm in one process: P commander -> CBF filter -> "
        "(unicycle: motion mapper) -> exact dynamics. Writes metrics.json, trajectory.npz and, "
        "with matplotlib installed, trajectories.png, min_distance.png and run.gif.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_scenario_options(parser)
    _add_sim_options(parser)
    out = parser.add_argument_group("output")
    out.add_argument("--out", type=Path, default=Path("results/sim"), help="output directory")
    out.add_argument("--no-plots", action="store_true", help="skip the PNG plots and the GIF")
    out.add_argument("--no-gif", action="store_true", help="skip the animated GIF")
    out.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    parser.set_defaults(handler=_run_sim)


def build_scenario_and_config(args: argparse.Namespace) -> tuple[Any, Any]:
    """Scenario and SimConfig from parsed flags (file options < explicit flags)."""
    from cbfswarm.sim.runner import SimConfig
    from cbfswarm.sim.scenarios import build_scenario, load_scenario_file

    if args.scenario_file is not None:
        scenario = load_scenario_file(args.scenario_file)
    else:
        scenario = build_scenario(
            args.scenario, args.agents, seed=args.seed, noise_m=args.noise, radius_m=args.radius
        )
    known = {f.name for f in fields(SimConfig)}
    options: dict[str, Any] = {}
    for key, value in scenario.options.items():
        if key not in known:
            from cbfswarm.errors import ConfigError

            raise ConfigError(
                f"unknown option {key!r} in the scenario file; known: {sorted(known)}"
            )
        options[key] = value
    for _, dest, _, _ in _SIM_OPTIONS:
        value = getattr(args, dest, None)
        if value is not None:
            options[dest] = value
    return scenario, SimConfig(**options)


def _run_sim(args: argparse.Namespace) -> int:
    from cbfswarm.sim.runner import simulate

    scenario, config = build_scenario_and_config(args)
    args.out.mkdir(parents=True, exist_ok=True)
    progress, close = progress_bar(config.max_steps, "sim", args.quiet)
    try:
        result = simulate(scenario, config, progress=progress)
    finally:
        close()
    write_run_outputs(
        result.trajectory,
        result.metrics.to_dict(),
        args.out,
        plots=not args.no_plots,
        gif=not args.no_gif,
        quiet=args.quiet,
    )
    if not args.quiet:
        print_summary(result.metrics.to_dict(), args.out)
    return 0


def write_run_outputs(
    trajectory: Any, metrics: dict[str, Any], out: Path, *, plots: bool, gif: bool, quiet: bool
) -> None:
    """metrics.json, trajectory.npz and (if matplotlib is installed) the plots."""
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    trajectory.save(out / "trajectory.npz")
    if plots:
        try:
            from cbfswarm.sim.plots import write_run_plots

            write_run_plots(trajectory, out, gif=gif)
        except ModuleNotFoundError as error:
            if not quiet:
                print(f"plots skipped: {error}", file=sys.stderr)


def print_summary(metrics: dict[str, Any], out: Path) -> None:
    def fmt(value: Any, unit: str = "", digits: int = 3) -> str:
        if value is None:
            return "-"
        if isinstance(value, float):
            return f"{value:.{digits}f}{unit}"
        return f"{value}{unit}"

    ratio = metrics.get("reach_time_ratio")
    lines = [
        f"agents               {metrics['agents']}",
        f"steps                {metrics['steps']}",
        f"min pair distance    {fmt(metrics['min_pair_distance_m'], ' m', 4)}",
        f"collisions           {metrics['collision_steps']} steps, "
        f"{metrics['collision_pairs']} pairs",
        f"all goals reached    {metrics['reached_all']} "
        f"({metrics['agents_at_goal']}/{metrics['agents']} at goal)",
        f"reach time           {fmt(metrics['reach_time_s'], ' s', 2)}"
        + (f" ({ratio:.2f}x a lone robot)" if ratio else ""),
        f"filter intervened    {100 * metrics['intervention_fraction']:.1f} % of robot-steps",
        f"solve time / step    median {1e3 * metrics['solve_time_median_s']:.3f} ms, "
        f"p99 {1e3 * metrics['solve_time_p99_s']:.3f} ms",
        f"infeasible           {metrics['infeasible_count']}",
        f"deadlock events      {metrics['deadlock_events']}",
    ]
    if metrics.get("deadlock_episodes") is not None:  # not tracked across processes
        lines.append(
            f"deadlock episodes    {metrics['deadlock_episodes']}: "
            f"{metrics.get('deadlock_resolved', 0)} resolved, "
            f"{metrics.get('deadlock_unresolved', 0)} unresolved"
        )
    lines += [
        f"written to           {out}",
    ]
    print("\n".join(lines))


def progress_bar(total: int, label: str, quiet: bool, unit: str = "step") -> tuple[Any, Any]:
    """A tqdm bar that only appears for runs longer than a second."""
    if quiet:
        return None, lambda: None
    from tqdm import tqdm

    # disable=None: no bar when stderr is not a terminal (logs, CI).
    bar = tqdm(
        total=total, desc=label, unit=unit, delay=1.0, leave=False, file=sys.stderr, disable=None
    )
    state = {"done": 0}

    def update(done: int) -> None:
        bar.update(done - state["done"])
        state["done"] = done

    return update, bar.close


def _add_zenoh_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable) [default: tcp/127.0.0.1:0, "
        "any free loopback port]",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config file (multi-machine, router, TLS); --connect "
        "and --listen still apply on top of it",
    )
    group.add_argument(
        "--lease-ms",
        type=int,
        default=None,
        help="Zenoh transport lease in ms: how soon a frozen peer counts as gone "
        "[default: Zenoh's 10000]",
    )
    group.add_argument(
        "--mode",
        choices=("peer", "client"),
        default="peer",
        help="peer: join a mesh (every process links to every other); client: link only "
        "to the router given with --connect (scales to many processes) [default: peer]",
    )


def _session(args: argparse.Namespace) -> Any:
    from cbfswarm.transport import LOOPBACK_LISTEN, open_session

    mode = getattr(args, "mode", "peer")
    default_listen = [] if args.zenoh_config or mode == "client" else [LOOPBACK_LISTEN]
    listen = args.listen if args.listen is not None else default_listen
    return open_session(listen, args.connect, args.zenoh_config, args.lease_ms, mode)


def _agent_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "agent",
        help="run one robot's agent: Zenoh poses -> local CBF -> wheels",
        description="One robot's agent process. Subscribes to the swarm's poses and its own "
        "goal, runs P commander -> deadlock rule -> local CBF (half-shared rows) -> motion "
        "mapper, publishes wheel commands and status. SIGINT/SIGTERM brake and exit.",
    )
    parser.add_argument("--id", dest="robot", required=True, help="this robot's id")
    parser.add_argument("--swarm", default="swarm", help="swarm namespace [default: swarm]")
    parser.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="realtime",
        help="lockstep: answer the simulator's ticks; realtime: own timer [default: realtime]",
    )
    parser.add_argument(
        "--rate", type=float, default=None, help="realtime control rate in Hz [default: 1/dt]"
    )
    parser.add_argument(
        "--pose-source",
        choices=("poses", "frames", "cells"),
        default="poses",
        help="poses: one message per robot on its pose key (as a mocap relay sends them); "
        "frames: the simulator's tick message with every pose, one message per tick "
        "(cheaper with many robots); cells (realtime): its own pose plus the frame of the "
        "grid cell it is in, so what it receives does not grow with the swarm (the "
        "simulator needs --cell-frames) [default: poses]",
    )
    parser.add_argument(
        "--cell-size",
        type=float,
        default=None,
        metavar="M",
        help="grid cell size for --pose-source cells, m; must match the simulator's "
        "[default: sensing radius + 0.2]",
    )
    parser.add_argument(
        "--status-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="realtime: publish status at most this often [default: after every step]",
    )
    parser.add_argument(
        "--compiled-kernels",
        action="store_true",
        help="solve with the numba kernels: a few us per step instead of ~100 us, but "
        "~140 MB more memory [default: numpy]",
    )
    parser.add_argument(
        "--known-robots",
        default=None,
        metavar="ID,ID,...",
        help="the swarm's roster: poses of any other robot id are dropped and counted "
        "as bad input [default: accept every valid id]",
    )
    parser.add_argument(
        "--trigger",
        choices=("timer", "pose"),
        default=None,
        help="realtime: step every period (timer) or as soon as a new pose/frame "
        "arrives (pose) [default: pose with frames or cells, timer with poses]",
    )
    safety = parser.add_argument_group("stale data and lost agents (see cbfswarm.agent.staleness)")
    safety.add_argument(
        "--stale-after",
        type=float,
        default=0.1,
        metavar="S",
        help="a neighbour is reported stale (status stale_neighbors) when its pose and "
        "this robot's are together older than this; the distance kept from it grows by "
        "sqrt(2)*alpha*age whatever the age [default: 0.1]",
    )
    safety.add_argument(
        "--static-after",
        type=float,
        default=1.0,
        metavar="S",
        help="a neighbour pose older than this makes this robot take the pair's whole "
        "row, robust to the neighbour's motion (see docs/faults.md) [default: 1.0]",
    )
    safety.add_argument(
        "--own-pose-timeout",
        type=float,
        default=0.5,
        metavar="S",
        help="realtime: brake and report stale_pose when this robot's own pose is older "
        "[default: 0.5]",
    )
    _add_scenario_options(parser)
    _add_sim_options(parser)
    _add_zenoh_options(parser)
    add_fault_arguments(parser)
    _add_driver_options(parser)
    parser.set_defaults(handler=_run_agent)


def _add_driver_options(parser: argparse.ArgumentParser) -> None:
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
        type=int,
        default=11911,
        metavar="PORT",
        help="duckiebot: DTPS port of the robot's switchboard [default: 11911]",
    )
    group.add_argument(
        "--calibration",
        type=Path,
        default=None,
        metavar="FILE",
        help="duckiebot: kinematics calibration YAML (gain, trim, baseline, radius, k, limit; "
        "on the robot /data/config/calibrations/kinematics/NAME.yaml) "
        "[default: Duckietown's default calibration]",
    )


def _agent_driver(args: argparse.Namespace, config: Any) -> Any:
    """The wheel driver the flags ask for (``None``: the agent's simulator driver)."""
    from cbfswarm.errors import ConfigError

    if args.driver == "sim":
        given = [
            flag
            for flag, value in (
                ("--robot-host", args.robot_host),
                ("--robot-name", args.robot_name),
                ("--calibration", args.calibration),
            )
            if value is not None
        ]
        if given:
            raise ConfigError(f"{', '.join(given)} only apply with --driver duckiebot")
        return None
    if config.dynamics != "unicycle":
        raise ConfigError(
            "--driver duckiebot needs --dynamics unicycle: a Duckiebot is a unicycle, and "
            "single-integrator commands carry no (v, omega) for its wheels"
        )
    from cbfswarm.agent.duckiebot import (
        DuckiebotConnection,
        DuckiebotWheelDriver,
        load_kinematics_calibration,
    )

    calibration = None
    if args.calibration is not None:
        calibration = load_kinematics_calibration(args.calibration)
    else:
        print(
            "cbfswarm agent: no --calibration: using Duckietown's default wheel calibration",
            file=sys.stderr,
        )
    name = args.robot_name or args.robot
    connection = DuckiebotConnection(
        args.robot_host or f"{name}.local", args.robot_port, vehicle=name
    )
    return DuckiebotWheelDriver(args.robot, connection, calibration)


def _run_agent(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from cbfswarm import protocol
    from cbfswarm.agent.runtime import Agent, AgentOptions

    _, config = build_scenario_and_config(args)
    options = AgentOptions(
        robot=args.robot,
        swarm=args.swarm,
        clock=args.clock,
        rate_hz=args.rate,
        pose_source=args.pose_source,
        stale_after_s=args.stale_after,
        static_after_s=args.static_after,
        own_pose_timeout_s=args.own_pose_timeout,
        faults=faults_from_args(args),
        cell_size_m=args.cell_size,
        trigger=args.trigger,
        status_period_s=None if not args.status_rate else 1.0 / args.status_rate,
        compiled_kernels=args.compiled_kernels,
        known_robots=(
            None
            if args.known_robots is None
            else frozenset(
                protocol.validate_id("robot", r.strip()) for r in args.known_robots.split(",")
            )
        ),
    )

    driver = _agent_driver(args, config)  # connects (with retries) before the loop starts

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            session = _session(args)
        except BaseException:
            if driver is not None:
                driver.close()
            raise
        agent = Agent(options, config, session, driver)
        try:
            report = await agent.run(stop)
        finally:
            _close_session(session)
        messages_per_s, bytes_per_s = report.pose_message_rate_per_s()
        print(
            f"agent {args.robot}: {report.steps} steps, {report.infeasible} braked "
            f"(infeasible or no answer), {report.stale_pose_steps} braked for a stale own pose, "
            f"{report.decode_errors} bad messages dropped, {len(report.agents_lost)} agents "
            f"lost; {report.pose_messages} pose messages received "
            f"({messages_per_s:.1f} per s, {bytes_per_s / 1024:.1f} KiB/s while running)",
            flush=True,
        )

    asyncio.run(main())
    return 0


def _simulator_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from cbfswarm.sim import process

    parser = sub.add_parser(
        "simulator",
        help="run the simulator process (world + motion-capture stand-in) for agents",
        description="The world of a multi-process swarm: integrates every robot's wheel "
        "command and publishes poses as a motion-capture rig would (lockstep or realtime).",
    )
    process.add_arguments(parser)
    _add_scenario_options(parser)
    _add_sim_options(parser)
    _add_zenoh_options(parser)
    add_fault_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("results/swarm"), help="output directory")
    parser.set_defaults(handler=_run_simulator)


def _in_session(args: argparse.Namespace, run: Callable[[Any], int]) -> int:
    """Run ``run(session)`` with a Zenoh session from the flags, closed afterwards
    (an open session keeps the process alive)."""
    session = _session(args)
    try:
        return int(run(session))
    finally:
        _close_session(session)


def _close_session(session: Any) -> None:
    """Close a session; a close that times out (an overloaded peer mesh) is reported,
    not turned into a failure of the work already done."""
    try:
        session.close()
    except Exception as error:  # zenoh.ZError: "close operation timed out"
        print(f"cbfswarm: closing the Zenoh session failed: {error}", file=sys.stderr)


def _run_simulator(args: argparse.Namespace) -> int:
    from cbfswarm.sim import process

    scenario, config = build_scenario_and_config(args)
    return _in_session(args, lambda session: process.run_from_args(args, scenario, config, session))


def _coordinator_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from cbfswarm.coordinator import process

    parser = sub.add_parser(
        "coordinator",
        help="issue goals to a live swarm (scenario or waypoint file) and report progress",
        description="Sends every robot its goal (from the scenario, or a TOML waypoint "
        "list), re-sending until acknowledged, and follows progress until all arrive.",
    )
    process.add_coordinator_arguments(parser)
    parser.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="realtime",
        help="with --filter central: serve the simulator's ticks (lockstep) or "
        "solve on a timer of period dt (realtime) [default: realtime]",
    )
    _add_scenario_options(parser)
    _add_sim_options(parser)
    _add_zenoh_options(parser)
    parser.set_defaults(handler=_run_coordinator)


def _run_coordinator(args: argparse.Namespace) -> int:
    import signal

    from cbfswarm.coordinator import process

    scenario, config = build_scenario_and_config(args)
    # SIGTERM (the launcher's stop) unwinds like Ctrl-C, so subscribers get closed.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    if config.filter != "central":
        return _in_session(args, lambda session: process.run_coordinator(args, scenario, session))
    return _in_session(
        args, lambda session: _coordinate_with_central_filter(args, scenario, config, session)
    )


def _coordinate_with_central_filter(
    args: argparse.Namespace, scenario: Any, config: Any, session: Any
) -> int:
    """Issue goals and serve the centralized QP; keep serving after the goals are reached
    (robots parked at their goals still need answers) until interrupted."""
    import threading

    from cbfswarm.coordinator import process
    from cbfswarm.coordinator.central_service import CentralService

    service = CentralService(session, args.swarm, scenario.robot_ids, config, args.clock)
    stop = threading.Event()
    serving = threading.Thread(target=service.run, args=(stop,), name="central-filter", daemon=True)
    serving.start()
    try:
        code = int(process.run_coordinator(args, scenario, session))
        while serving.is_alive():
            serving.join(0.5)
        return code
    except KeyboardInterrupt:
        return 0
    finally:
        stop.set()
        serving.join(5.0)


def _goto_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from cbfswarm.coordinator import process

    parser = sub.add_parser(
        "goto",
        help="send one robot of a live swarm to a point",
        description="Send ROBOT a goal (x, y in m, world frame) and wait for its answer.",
    )
    process.add_goto_arguments(parser)
    _add_zenoh_options(parser)
    parser.set_defaults(handler=_run_goto)


def _run_goto(args: argparse.Namespace) -> int:
    from cbfswarm.coordinator import process

    return _in_session(args, lambda session: process.run_goto(args, session))


_SCENARIO_FLAGS = [
    ("--scenario", "scenario"),
    ("--scenario-file", "scenario_file"),
    ("--agents", "agents"),
    ("--radius", "radius"),
    ("--noise", "noise"),
    ("--seed", "seed"),
]


def _launch_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "launch",
        help="run a multi-process swarm on this machine (simulator, coordinator, one agent "
        "per robot) and write metrics, trajectory and plots",
        description="Starts the simulator, the coordinator and one agent process per robot on "
        "loopback (Zenoh peers, no router), shows progress, collects telemetry, writes "
        "metrics.json, trajectory.npz and plots like `cbfswarm sim`, and stops every process "
        "it started, also on Ctrl-C or when a child fails.",
    )
    parser.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: the simulator waits for every agent each tick "
        "(reproducible); realtime: wall-clock stepping [default: lockstep]",
    )
    parser.add_argument("--swarm", default="swarm", help="swarm namespace [default: swarm]")
    parser.add_argument(
        "--timeout",
        type=float,
        default=None,
        help="give up after this many seconds of wall time [default: none]",
    )
    parser.add_argument(
        "--lease-ms",
        type=int,
        default=None,
        help="Zenoh transport lease of every process in ms: how soon a frozen agent "
        "counts as gone [default: Zenoh's 10000]",
    )
    parser.add_argument(
        "--topology",
        choices=("mesh", "router"),
        default="mesh",
        help="mesh: every process a Zenoh peer of every other; router: the launcher "
        "routes and every process is its client (N links instead of N^2/2: use it for "
        "large swarms) [default: mesh]",
    )
    parser.add_argument(
        "--pose-source",
        choices=("frames", "cells", "poses"),
        default="frames",
        help="how agents get poses: frames (one message per tick with every pose), "
        "cells (realtime; each agent hears only the grid cell it is in) or poses (one "
        "message per robot per tick, as from a mocap relay) [default: frames]",
    )
    parser.add_argument(
        "--trigger",
        choices=("timer", "pose"),
        default=None,
        help="agents' realtime stepping: own timer, or on each new frame "
        "[default: the agents' default]",
    )
    parser.add_argument(
        "--status-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="agents' realtime status rate [default: after every step]",
    )
    parser.add_argument(
        "--restart-agents",
        action="store_true",
        help="start an agent again when it dies (up to 3 times each) instead of stopping "
        "the swarm; the others avoid it alone meanwhile",
    )
    _add_scenario_options(parser)
    _add_sim_options(parser)
    add_fault_arguments(parser)
    out = parser.add_argument_group("output")
    out.add_argument("--out", type=Path, default=Path("results/swarm"), help="output directory")
    out.add_argument("--no-plots", action="store_true", help="skip the PNG plots and the GIF")
    out.add_argument("--no-gif", action="store_true", help="skip the animated GIF")
    out.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    parser.set_defaults(handler=_run_launch)


def _run_launch(args: argparse.Namespace) -> int:
    from cbfswarm.launch import launch

    scenario, config = build_scenario_and_config(args)
    passthrough: list[str] = []
    for flag, dest in _SCENARIO_FLAGS:
        value = getattr(args, dest)
        if value is not None:
            passthrough += [flag, str(value)]
    for flag, dest, _, _ in _SIM_OPTIONS:
        value = getattr(args, dest)
        if value is not None:
            passthrough += [flag, str(value)]
    if args.lease_ms is not None:
        passthrough += ["--lease-ms", str(args.lease_ms)]
    if args.topology == "router":
        passthrough += ["--mode", "client"]
    faults = faults_from_args(args)
    fault_flags: list[str] = []
    if faults is not None:
        fault_flags = [
            "--drop",
            str(faults.drop),
            "--delay-ms",
            str(faults.delay_ms),
            "--jitter-ms",
            str(faults.jitter_ms),
        ]
        if faults.seed is not None:
            fault_flags += ["--fault-seed", str(faults.seed)]
    agent_flags: list[str] = []
    if args.trigger is not None:
        agent_flags += ["--trigger", args.trigger]
    if args.status_rate is not None:
        agent_flags += ["--status-rate", str(args.status_rate)]
    return launch(args, scenario, config, passthrough, fault_flags, agent_flags)


def _compare_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from cbfswarm import compare

    parser = sub.add_parser(
        "compare",
        help="run a suite of scenarios under no filter, central, local and local "
        "multi-process, and write a table, JSON/CSV and a Markdown report with plots",
        description="Compare the decentralized filter against the centralized one on the "
        "same runs (see docs/compare.md for how to read the report).",
    )
    compare.add_arguments(parser)
    parser.set_defaults(handler=compare.run)


def _mocap_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from cbfswarm.coordinator import mocap

    parser = sub.add_parser(
        "mocap",
        help="relay a motion-capture rig (vicon, optitrack, qualisys, vrpn, mock) as robot poses",
        description=mocap.MOCAP_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    mocap.add_mocap_arguments(parser)
    _add_zenoh_options(parser)
    parser.set_defaults(handler=_run_mocap)


def _run_mocap(args: argparse.Namespace) -> int:
    from cbfswarm.coordinator import mocap

    return _in_session(args, lambda session: mocap.run_mocap(args, session))


def _security_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from cbfswarm import security

    security.add_parsers(sub, _add_zenoh_options, _session)


def _suite_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from cbfswarm.sim import suite

    parser = sub.add_parser(
        "suite",
        help="run a seeded randomized suite of scenarios and measure how many finish "
        "(deadlock target: >= 99 %% of 200)",
    )
    suite.add_arguments(parser)
    parser.set_defaults(handler=suite.run)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (exposed for documentation and tests)."""
    parser = argparse.ArgumentParser(
        prog="cbfswarm",
        description="Control-barrier-function safety layer for robot swarms: simulate, run "
        "agents over Zenoh, compare filters.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _sim_parser(sub)
    _launch_parser(sub)
    _agent_parser(sub)
    _simulator_parser(sub)
    _coordinator_parser(sub)
    _goto_parser(sub)
    _mocap_parser(sub)
    _compare_parser(sub)
    _suite_parser(sub)
    _security_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cbfswarm`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args))
    except CbfSwarmError as error:
        print(f"cbfswarm {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cbfswarm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
