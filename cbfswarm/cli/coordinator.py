"""``cbfswarm coordinator``: goals for a live swarm (and, optionally, the centralized
filter)."""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cbfswarm.cli import options

if TYPE_CHECKING:
    from cbfswarm.coordinator.process import Plan, Progress
    from cbfswarm.sim.scenarios import Scenario

HELP = "issue goals to a live swarm (scenario or waypoint file) and report progress"
DESCRIPTION = (
    "Sends every robot its goal (from the scenario, or a TOML waypoint list), re-sending "
    "until acknowledged, and follows progress until all arrive. With --filter central it "
    "also serves the centralized QP: agents send their desired velocities, it answers "
    "each robot with its safe velocity."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.coordinator.process import DEFAULT_TOLERANCE_M
    from cbfswarm.sim.runner import SimConfig

    group = parser.add_argument_group("coordinator")
    options.add_swarm_option(group)
    group.add_argument(
        "--waypoints",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML file with [[robot]] tables (id, waypoints = [[x, y], ...]) and an optional "
        "top-level tolerance; replaces the scenario's goals",
    )
    group.add_argument(
        "--tolerance",
        type=options.positive_float,
        default=None,
        metavar="M",
        help="a robot this close to its waypoint has reached it [default: --goal-tolerance, "
        f"else the file's tolerance, else {DEFAULT_TOLERANCE_M:g}]",
    )
    group.add_argument(
        "--timeout",
        type=options.positive_float,
        default=None,
        metavar="S",
        help="give up after this many seconds [default: no limit]",
    )
    group.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="realtime",
        help="with --filter central: serve the simulator's ticks (lockstep) or solve on a "
        "timer of period dt (realtime) [default: realtime]",
    )
    group.add_argument(
        "--issued-at",
        type=options.non_negative_float,
        default=None,
        metavar="S",
        help="stamp of the first goals (wall-clock s since the epoch): agents follow the goal "
        "with the largest stamp, so a live goal sent after this time wins over the plan "
        "(cbfswarm launch passes its start) [default: when they are sent]",
    )
    group.add_argument("--quiet", action="store_true", help="no progress lines, no summary")
    options.add_scenario_options(parser)
    options.add_config_options(parser, SimConfig)
    options.add_zenoh_options(parser)


def plan_from_scenario(scenario: Scenario) -> dict[str, list[tuple[float, float]]]:
    """One waypoint per robot: its scenario goal."""
    return {
        robot: [(float(scenario.goals[i, 0]), float(scenario.goals[i, 1]))]
        for i, robot in enumerate(scenario.robot_ids)
    }


def tolerance_of(args: argparse.Namespace, file_tolerance: float | None) -> float:
    """--tolerance, else --goal-tolerance (the agents stop within it, so a tighter one here
    would never be met), else the file's, else the default."""
    from cbfswarm.coordinator.process import DEFAULT_TOLERANCE_M

    for value in (args.tolerance, getattr(args, "goal_tolerance_m", None), file_tolerance):
        if value is not None:
            return float(value)
    return DEFAULT_TOLERANCE_M


def run(args: argparse.Namespace) -> int:
    import signal

    from cbfswarm.sim.runner import SimConfig

    scenario, config = options.scenario_and_config(args, SimConfig)
    # SIGTERM (the launcher's stop) unwinds like Ctrl-C, so subscribers get closed.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    if config.filter != "central":
        return options.in_session(args, lambda session: coordinate(args, scenario, session))
    return options.in_session(
        args, lambda session: _coordinate_with_central_filter(args, scenario, config, session)
    )


def _coordinate_with_central_filter(
    args: argparse.Namespace, scenario: Scenario, config: Any, session: Any
) -> int:
    """Issue goals and serve the centralized QP; keep serving after the goals are reached
    (robots parked at their goals still need answers) until interrupted."""
    from cbfswarm.coordinator.central_service import CentralService

    service = CentralService(session, args.swarm, scenario.robot_ids, config, args.clock)
    service.warm_up()
    stop = threading.Event()
    serving = threading.Thread(target=service.run, args=(stop,), name="central-filter", daemon=True)
    serving.start()
    code = 0
    try:
        code = coordinate(args, scenario, session)
        while serving.is_alive():
            serving.join(0.5)
        return code
    except KeyboardInterrupt:
        return 0
    finally:
        stop.set()
        _join_or_exit(serving, code)


SERVICE_STOP_S = 30.0
"""How long a stopped solver thread may take to finish its solve and undeclare."""


def _join_or_exit(serving: threading.Thread, code: int) -> None:
    """Wait for the solver thread to end. The interpreter must not finalize while it
    runs native code (a solve, a compile): that aborted the process ("FATAL: exception
    not rethrown", seen once under load). If it never ends, leave at once instead."""
    import os

    serving.join(SERVICE_STOP_S)
    if serving.is_alive():
        print(
            f"coordinator: the centralized filter did not stop within {SERVICE_STOP_S:g} s; "
            "exiting without waiting for it",
            file=sys.stderr,
            flush=True,
        )
        sys.stdout.flush()
        os._exit(code)


def coordinate(args: argparse.Namespace, scenario: Scenario | None, session: Any) -> int:
    """Walk the robots through ``--waypoints`` (else the scenario's goals).

    Prints ``robots at goal 5/8, t=12.3 s`` at most every second and a summary unless
    ``--quiet``; rejections and timeouts go to stderr regardless.

    Returns:
        0 when every robot reached its last waypoint, 1 on timeout or rejected goals.
    """
    from cbfswarm.coordinator.process import PROGRESS_PERIOD_S, Coordinator
    from cbfswarm.coordinator.waypoints import load_waypoints
    from cbfswarm.errors import ConfigError

    plan: Plan
    if args.waypoints is not None:
        waypoints = load_waypoints(args.waypoints)
        plan, tolerance_m = waypoints.plan, tolerance_of(args, waypoints.tolerance_m)
    elif scenario is not None:
        plan, tolerance_m = plan_from_scenario(scenario), tolerance_of(args, None)
    else:
        raise ConfigError("the coordinator needs a scenario or a --waypoints file")
    quiet = bool(getattr(args, "quiet", False))
    last_print_s = -math.inf

    def on_progress(progress: Progress) -> None:
        nonlocal last_print_s
        now_s = time.monotonic()
        if now_s - last_print_s >= PROGRESS_PERIOD_S:
            print(progress.describe(), flush=True)
            last_print_s = now_s

    issued_at_s = getattr(args, "issued_at", None)
    with Coordinator(
        session, args.swarm, plan, tolerance_m, issued_at_s=issued_at_s
    ) as coordinator:
        report = coordinator.run(timeout_s=args.timeout, on_progress=None if quiet else on_progress)
    for rejected in report.rejected:
        reason = rejected.reason or "no reason given"
        print(
            f"{rejected.robot} rejected waypoint {rejected.waypoint_index + 1}/"
            f"{report.waypoint_count[rejected.robot]} ({rejected.x_m:.2f}, {rejected.y_m:.2f}):"
            f" {reason}",
            file=sys.stderr,
        )
    if report.outcome == "completed":
        if not quiet:
            handed = (
                f" ({len(report.handed_over)} follow live goals: {', '.join(report.handed_over)})"
                if report.handed_over
                else ""
            )
            print(
                f"all {report.robot_count} robots reached their last waypoint "
                f"in {report.elapsed_s:.1f} s{handed}"
            )
        return 0
    if report.outcome in ("timeout", "stopped"):
        late = [
            f"{robot} at waypoint {report.waypoint_index[robot] + 1}/{count}"
            for robot, count in report.waypoint_count.items()
            if robot not in report.at_goal and robot not in {r.robot for r in report.rejected}
        ]
        what = "timeout" if report.outcome == "timeout" else "stopped"
        print(
            f"{what} after {report.elapsed_s:.1f} s: robots at goal "
            f"{report.n_at_goal}/{report.robot_count}"
            + (f"; still moving: {', '.join(late)}" if late else ""),
            file=sys.stderr,
        )
    elif not quiet:
        print(f"robots at goal {report.n_at_goal}/{report.robot_count}, some goals rejected")
    return 1
