"""``scripts/netbed`` (``python -m cbfswarm.experiments.netbed``): rehearse a deployment
on a namespace bed, hold a bed for your own commands, or clean up crashed beds."""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from cbfswarm.experiments.netbed.bed import Bed, BedError, bed_unavailable, remove_leftovers
from cbfswarm.experiments.netbed.linkem import LinkFaults
from cbfswarm.experiments.netbed.rehearsal import Rehearsal


def _robot_ids(args: Any) -> list[str]:
    from cbfswarm import wire

    if args.robot_ids:
        return [wire.validate_id("robot", r.strip()) for r in args.robot_ids.split(",") if r]
    return [f"r{i}" for i in range(args.robots)]


def _faults_of(args: Any) -> LinkFaults:
    return LinkFaults(args.loss, args.delay_ms, args.jitter_ms, args.reorder, args.seed)


def _outage(text: str) -> tuple[str, float, float]:
    """``ROBOT@AT+FOR``: robot, seconds after the run started moving, seconds down."""
    import argparse

    try:
        robot, when = text.split("@", 1)
        at, length = when.split("+", 1)
        return robot, float(at), float(length)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected ROBOT@AT+FOR, e.g. r3@5+3, got {text!r}"
        ) from None


def _parser() -> Any:
    import argparse

    parser = argparse.ArgumentParser(
        prog="scripts/netbed",
        description="Rehearse a deployment on network namespaces: a base station (router, "
        "simulator, coordinator) and one host per robot (its agent) on a bridge, with real "
        "link faults. Needs root, iproute2 and iptables.",
    )
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    def common(sub: Any) -> None:
        sub.add_argument("--robots", type=int, default=8, help="robot hosts r0.. [default: 8]")
        sub.add_argument("--robot-ids", default=None, metavar="ID,ID", help="robot ids instead")
        faults = sub.add_argument_group("faults on every robot link, each direction (netem's)")
        faults.add_argument("--loss", type=float, default=0.0, metavar="P", help="[default: 0]")
        faults.add_argument(
            "--delay-ms", type=float, default=0.0, metavar="MS", help="[default: 0]"
        )
        faults.add_argument(
            "--jitter-ms", type=float, default=0.0, metavar="MS", help="+- MS on each delay [0]"
        )
        faults.add_argument("--reorder", type=float, default=0.0, metavar="P", help="[default: 0]")
        faults.add_argument("--seed", type=int, default=None, help="seed of the fault draws")

    rehearse = actions.add_parser(
        "rehearse",
        help="run a swarm on the bed and print the figures",
        description="Router and `cbfswarm launch --remote-agents` on the base host, one "
        "agent per robot host; arguments after -- go to `cbfswarm launch` (--clock "
        "realtime unless given). Writes the launcher's outputs, logs/, agents/ (each "
        "agent's report) and rehearsal.json (the figures) to --out.",
    )
    common(rehearse)
    rehearse.add_argument("--out", type=Path, default=Path("results/netbed"), help="output folder")
    rehearse.add_argument("--secure", action="store_true", help="TLS + passwords + ACL")
    rehearse.add_argument("--lease-ms", type=int, default=None, help="Zenoh lease everywhere")
    rehearse.add_argument(
        "--down",
        type=_outage,
        action="append",
        default=[],
        metavar="ROBOT@AT+FOR",
        help="take ROBOT's link down AT s after every agent moves, for FOR s (repeatable)",
    )
    rehearse.add_argument(
        "--restart-router",
        type=float,
        default=None,
        metavar="AT",
        help="stop the router AT s after every agent moves, start it 2 s later",
    )
    rehearse.add_argument("--timeout", type=float, default=900.0, help="give up after S s")
    rehearse.add_argument("launch", nargs="*", help="flags for cbfswarm launch (after --)")
    hold = actions.add_parser(
        "hold",
        help="build the bed and keep it until Ctrl-C (run your own commands in it)",
        description="Prints each host's namespace and address; run commands there with "
        "`ip netns exec NAMESPACE ...`. Ctrl-C removes everything.",
    )
    common(hold)
    actions.add_parser("clean", help="remove the namespaces of beds whose creator is gone")
    return parser


def _rehearse(args: Any) -> int:
    robots = _robot_ids(args)
    faults = _faults_of(args)
    out: Path = args.out
    launch_flags = list(args.launch)
    if "--clock" not in launch_flags:
        launch_flags = ["--clock", "realtime", *launch_flags]
    if "--no-plots" not in launch_flags:
        launch_flags.append("--no-gif")
    events = sorted(
        [(at, "down", robot, length) for robot, at, length in args.down]
        + ([(args.restart_router, "router", "", 2.0)] if args.restart_router is not None else [])
    )
    with Bed(robots) as created:
        if faults.active:
            for i, robot in enumerate(robots):
                seed = None if faults.seed is None else faults.seed + i
                created.shape(robot, LinkFaults(**{**asdict(faults), "seed": seed}))
        rehearsal = Rehearsal(
            created, out, launch_flags, secure=args.secure, lease_ms=args.lease_ms
        )
        print(
            f"netbed: base {created.base.address}, robots {', '.join(robots)}; faults "
            f"{faults.describe()} each way; output in {out}",
            flush=True,
        )
        rehearsal.start()
        if events:
            rehearsal.wait_moving()
            began = time.monotonic()
            for at, kind, robot, length in events:
                time.sleep(max(0.0, began + at - time.monotonic()))
                if kind == "down":
                    print(f"netbed: {robot}'s link down for {length:g} s", flush=True)
                    created.link_down(robot)
                    threading.Timer(length, created.link_up, (robot,)).start()
                else:
                    print("netbed: router stopped for 2 s", flush=True)
                    rehearsal.stop_router()
                    time.sleep(length)
                    rehearsal.start_router()
        result = rehearsal.wait(args.timeout)
        rehearsal.stop_router()
    summary = {
        "returncode": result.returncode,
        "robots": robots,
        "faults_each_way": faults.describe(),
        "secure": args.secure,
        "events": [list(e) for e in events],
        "reached_all": (result.metrics or {}).get("reached_all"),
        "collision_steps": (result.metrics or {}).get("collision_steps"),
        "min_pair_distance_m": (result.metrics or {}).get("min_pair_distance_m"),
        "reach_time_s": (result.metrics or {}).get("reach_time_s"),
        "simulator": (result.metrics or {}).get("simulator"),
        "telemetry": {
            k: v
            for k, v in ((result.metrics or {}).get("telemetry") or {}).items()
            if k != "robots"
        },
        "agents": {
            key: sum(int(a.get(key) or 0) for a in result.agents.values())
            for key in ("steps", "stale_pose_steps", "stale_neighbor_steps", "uncooperative_steps")
        },
        "links": result.links,
        "wall_s": round(result.wall_s, 1),
        "load_average": [round(v, 2) for v in os.getloadavg()],
    }
    (out / "rehearsal.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    sim = summary["simulator"] or {}
    if result.returncode != 0:
        print(
            f"netbed: the run failed (launcher exit {result.returncode}):\n{result.launcher_log}",
            file=sys.stderr,
        )
        return 1
    reach = summary["reach_time_s"]
    telemetry = summary["telemetry"]
    print(
        f"netbed: reached all {summary['reached_all']}, collisions "
        f"{summary['collision_steps']}, min distance {summary['min_pair_distance_m']:.4f} m, "
        f"reach {'n/a' if reach is None else f'{reach:.1f} s'}; "
        f"{sim.get('tick_rate_hz', 0):.1f} Hz, pose->command median "
        f"{1e3 * (sim.get('latency_median_s') or 0):.0f} ms p99 "
        f"{1e3 * (sim.get('latency_p99_s') or 0):.0f} ms; of {telemetry.get('statuses')} "
        f"statuses, {telemetry.get('stale_neighbor_reports')} with a stale neighbour, "
        f"{telemetry.get('uncooperative_reports')} with a lost one, "
        f"{telemetry.get('stale_pose_reports')} braked on a stale own pose; details in "
        f"{out / 'rehearsal.json'}"
    )
    return 0


def _hold(args: Any) -> int:
    robots = _robot_ids(args)
    faults = _faults_of(args)
    with Bed(robots) as created:
        if faults.active:
            for robot in robots:
                created.shape(robot, faults)
        for host in created.hosts.values():
            print(f"{host.name:<10} {host.address:<14} ip netns exec {host.netns} ...")
        print(
            f"faults on every robot link: {faults.describe()}; Ctrl-C removes the bed", flush=True
        )
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            print("netbed: removing the bed")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``scripts/netbed``: rehearse, hold, clean."""
    args = _parser().parse_args(argv)
    if args.action == "clean":
        removed = remove_leftovers()
        print(
            f"netbed: removed {len(removed)} namespace(s)"
            + (f": {', '.join(removed)}" if removed else "")
        )
        return 0
    reason = bed_unavailable(faults=True)
    if reason is not None:
        print(f"netbed: cannot build a bed here: {reason}", file=sys.stderr)
        return 2
    try:
        return _rehearse(args) if args.action == "rehearse" else _hold(args)
    except (BedError, ValueError) as error:
        print(f"netbed: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("netbed: interrupted; the bed is removed", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
