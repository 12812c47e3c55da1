"""What ``cbfswarm launch`` (:mod:`cbfswarm.experiments.launch`) gathers and writes: the
agents' statuses (:class:`Telemetry`), ``progress.json`` while it runs, the ready line,
the recording (``--record``), and at the end ``metrics.json``, the plots and the summary
from what the simulator wrote.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from cbfswarm import wire
from cbfswarm.experiments.launch_children import ChildProcess, agent_report_path
from cbfswarm.experiments.launch_network import Network
from cbfswarm.experiments.observe import status_totals
from cbfswarm.experiments.reporting import print_summary, write_run_outputs
from cbfswarm.sim.runner import SimConfig, metrics_from_trajectory
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.wire.receive import Receiver

__all__ = [
    "ReadyLine",
    "Telemetry",
    "make_recorder",
    "robots_at_goal",
    "write_atomically",
    "write_progress",
    "write_results",
    "written_since",
]


@dataclass
class _StatusCounts:
    """What one robot's statuses said, as they arrived at the launcher."""

    statuses: int = 0
    stale_pose: int = 0
    """Statuses ``stale_pose``: the robot braked, its own pose too old."""
    stale_neighbors: int = 0
    """Statuses with ``stale_neighbors > 0``: it kept a stale neighbour farther away."""
    uncooperative: int = 0
    """Statuses with ``uncooperative_neighbors > 0``: it took a lost or silent
    neighbour's whole row."""
    last_s: float | None = None
    max_gap_s: float = 0.0
    """Longest time without a status from it (its link or the router was down)."""

    def add(self, status: wire.AgentStatus, now_s: float) -> None:
        self.statuses += 1
        self.stale_pose += status.filter_status == "stale_pose"
        self.stale_neighbors += status.stale_neighbors > 0
        self.uncooperative += status.uncooperative_neighbors > 0
        if self.last_s is not None:
            self.max_gap_s = max(self.max_gap_s, now_s - self.last_s)
        self.last_s = now_s


@dataclass
class Telemetry:
    """Agents' status reports, gathered by the launcher's session."""

    roster: tuple[str, ...]
    lock: threading.Lock = field(default_factory=threading.Lock)
    latest: dict[str, wire.AgentStatus] = field(default_factory=dict)
    solve_times_s: list[float] = field(default_factory=list)
    counts: dict[str, _StatusCounts] = field(default_factory=dict)
    receiver: Receiver = field(init=False)

    def __post_init__(self) -> None:
        self.receiver = Receiver("launcher", logging.getLogger("cbfswarm.launch"), self.roster)

    @property
    def decode_errors(self) -> int:
        return self.receiver.dropped

    def on_status(self, sample: Any) -> None:
        status = self.receiver.decode(sample, wire.AgentStatus, robot_key=True)
        if status is None:
            return
        now_s = time.monotonic()
        with self.lock:
            self.latest[status.robot] = status
            self.counts.setdefault(status.robot, _StatusCounts()).add(status, now_s)
            if status.filter_status != "idle":
                self.solve_times_s.append(status.solve_time_s)

    def summary(self) -> dict[str, Any]:
        """Totals and per-robot counts of the statuses received (``metrics.json``)."""
        with self.lock:
            counts = {robot: self.counts.get(robot, _StatusCounts()) for robot in self.roster}
        per_robot = {
            robot: {
                "statuses": c.statuses,
                "stale_pose": c.stale_pose,
                "stale_neighbors": c.stale_neighbors,
                "uncooperative": c.uncooperative,
                "max_gap_s": round(c.max_gap_s, 3),
            }
            for robot, c in counts.items()
        }
        return {
            "statuses": sum(c.statuses for c in counts.values()),
            "stale_pose_reports": sum(c.stale_pose for c in counts.values()),
            "stale_neighbor_reports": sum(c.stale_neighbors for c in counts.values()),
            "uncooperative_reports": sum(c.uncooperative for c in counts.values()),
            "max_status_gap_s": round(max((c.max_gap_s for c in counts.values()), default=0), 3),
            "robots": per_robot,
        }


class ReadyLine:
    """Prints one line when the simulator's ready token appears (Zenoh thread)."""

    def __init__(self, swarm: str, count: int) -> None:
        self.swarm = swarm
        self.count = count
        self.printed = False

    def __call__(self, sample: Any) -> None:
        if self.printed or sample.kind != zenoh.SampleKind.PUT:
            return
        self.printed = True
        print(
            f"cbfswarm launch: swarm '{self.swarm}' ready: all {self.count} agents up with a "
            f"goal (token {wire.sim_ready_key(self.swarm)})",
            flush=True,
        )


def written_since(path: Path, since_s: float) -> bool:
    """Whether ``path`` was written since ``since_s`` (wall clock): by this run."""
    try:
        return path.stat().st_mtime >= since_s - 1.0
    except OSError:
        return False


def write_results(
    args: argparse.Namespace,
    out: Path,
    children: list[ChildProcess],
    telemetry: Telemetry,
    scenario: Scenario,
    config: SimConfig,
    started: float,
    network: Network,
    stopped: str | None = None,
) -> int:
    """metrics.json, plots and the summary from what the simulator wrote; ``stopped``:
    why the run was cut short (``interrupted``, ``terminated``, ``timeout``,
    ``child_failed``), recorded as ``metrics.json``'s ``stopped`` (null: it ran to its
    end)."""
    remote = bool(getattr(args, "remote_agents", False))
    trajectory = Trajectory.load(out / "trajectory.npz")
    sim_report = json.loads((out / "sim_report.json").read_text())
    with telemetry.lock:
        totals = status_totals(telemetry.latest.values())
    infeasible, deadlock_events = totals["infeasible_count"], totals["deadlock_events"]
    share_totals = {k: totals[k] for k in ("share_messages", "share_fallbacks", "share_stale")}
    metrics = replace(
        metrics_from_trajectory(
            trajectory,
            config,
            telemetry.solve_times_s,
            infeasible_count=infeasible,
            scenario=scenario,
        ),
        deadlock_events=deadlock_events,
    )
    agents_rss = [c.max_rss_kib / 1024 for c in children if c.name.startswith("agent-")]
    result = {
        **metrics.to_dict(),
        "clock": args.clock,
        "stopped": stopped,
        "wall_time_s": time.monotonic() - started,
        "network": {
            "kind": network.kind,
            "endpoint": network.endpoint,
            "secured": network.profile is not None,
            "remote_agents": remote,
        },
        "simulator": sim_report,
        # Started elsewhere (--remote-agents): their memory is not known here.
        "agent_max_rss_mib": max(agents_rss) if agents_rss else None,
        "agent_mean_rss_mib": float(np.mean(agents_rss)) if agents_rss else None,
        "telemetry": telemetry.summary(),
        "telemetry_decode_errors": telemetry.decode_errors,
        "agent_decode_errors": sum(s.decode_errors for s in telemetry.latest.values()),
        **share_totals,
        "agent_restarts": {c.name: c.restarts for c in children if c.restarts},
        "agent_cpu": agent_cpu(out, scenario.robot_ids) if not remote else None,
        # Each agent keeps its deadlock rule's state to itself; only detections are
        # reported (in its status), so episode figures are unknown here.
        "deadlock_episodes": None,
        "deadlock_resolved": None,
        "deadlock_unresolved": None,
        "deadlock_blocked_s": None,
        "deadlock_robots": None,
    }
    write_run_outputs(
        trajectory, result, out, plots=not args.no_plots, gif=not args.no_gif, quiet=args.quiet
    )
    if not args.quiet:
        if stopped is not None:
            print(f"stopped early        {stopped}: the figures below are of the run so far")
        print_summary(result, out)
        print(
            f"simulator            {sim_report.get('ticks')} ticks at "
            f"{sim_report.get('tick_rate_hz', 0):.1f} Hz, timeouts {sim_report.get('timeouts')}, "
            f"missed {sim_report.get('missed_ticks')}"
        )
        if sim_report.get("latency_median_s") is not None:
            print(
                f"pose->command        median {1e3 * sim_report['latency_median_s']:.2f} ms, "
                f"p99 {1e3 * sim_report['latency_p99_s']:.2f} ms"
            )
        summary = result["telemetry"]
        print(
            f"stale data           {summary['stale_neighbor_reports']} statuses with a stale "
            f"neighbour, {summary['uncooperative_reports']} with a lost one, "
            f"{summary['stale_pose_reports']} braked on a stale own pose"
        )
        if agents_rss:
            print(f"agent RSS            max {result['agent_max_rss_mib']:.1f} MiB")
        cpu = result["agent_cpu"]
        if cpu and cpu["cpu_ms_per_step_median"] is not None:
            print(
                f"agent CPU per step   median {cpu['cpu_ms_per_step_median']:.2f} ms, "
                f"p99 {cpu['cpu_ms_per_step_p99']:.2f} ms (whole process), "
                f"{cpu['threads_max']} threads"
            )
    return 0


def agent_cpu(out: Path, robots: tuple[str, ...]) -> dict[str, Any] | None:
    """What the agents' ``--report`` files say of their CPU: per step (ms; the median of
    their medians and the largest p99), in all (s), and their largest thread count;
    ``None`` when no agent wrote one."""
    reports = []
    for robot in robots:
        try:
            reports.append(json.loads(agent_report_path(out, robot).read_text()))
        except (OSError, ValueError):
            continue  # killed before it could write (a crash, SIGKILL)
    if not reports:
        return None
    medians = [r["cpu_ms_per_step_median"] for r in reports if r.get("cpu_ms_per_step_median")]
    p99s = [r["cpu_ms_per_step_p99"] for r in reports if r.get("cpu_ms_per_step_p99")]
    return {
        "reports": len(reports),
        "cpu_ms_per_step_median": float(np.median(medians)) if medians else None,
        "cpu_ms_per_step_p99": max(p99s) if p99s else None,
        "cpu_s_mean": float(np.mean([r["cpu_s"] for r in reports])),
        "steps_mean": float(np.mean([r["steps"] for r in reports])),
        "threads_max": max(r["threads"] for r in reports),
    }


def make_recorder(
    session: Any,
    args: argparse.Namespace,
    scenario: Scenario,
    config: SimConfig,
    network: Network,
) -> Any:
    """A recorder of this run, with what the report needs to know of it (every value a
    string: MCAP metadata has no null)."""
    from cbfswarm.experiments.record import SwarmRecorder, parse_topics

    run_info = {
        "source": "cbfswarm launch",
        "clock": args.clock,
        "scenario": scenario.name,
        "robot_ids": json.dumps(list(scenario.robot_ids)),
        "config": json.dumps(asdict(config)),
        "topology": network.kind,
        "pose_source": getattr(args, "pose_source", None) or "frames",
    }
    topics = parse_topics(getattr(args, "record_topics", None))
    return SwarmRecorder(session, args.record, args.swarm, run_info, topics=topics)


def write_progress(out: Path, telemetry: Telemetry, tolerance_m: float, started: float) -> None:
    """``progress.json``, rewritten every second: who reports, who moves, who arrived (for
    watching a run whose agents are elsewhere)."""
    with telemetry.lock:
        statuses = dict(telemetry.latest)
        total = sum(c.statuses for c in telemetry.counts.values())
    progress = {
        "elapsed_s": round(time.monotonic() - started, 2),
        "statuses": total,
        "reporting": sorted(statuses),
        "moving": sorted(
            r for r, s in statuses.items() if s.goal_x_m is not None and s.filter_status != "idle"
        ),
        "at_goal": robots_at_goal(telemetry, tolerance_m),
    }
    write_atomically(out / "progress.json", json.dumps(progress) + "\n")


def write_atomically(path: Path, text: str) -> None:
    """Write ``text`` so that a reader never sees a partial file (others poll these)."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text, encoding="utf-8")
    temporary.replace(path)


def robots_at_goal(telemetry: Telemetry, tolerance_m: float) -> int:
    with telemetry.lock:
        statuses = list(telemetry.latest.values())
    count = 0
    for s in statuses:
        if s.x_m is None or s.y_m is None or s.goal_x_m is None or s.goal_y_m is None:
            continue
        count += int(np.hypot(s.x_m - s.goal_x_m, s.y_m - s.goal_y_m) <= tolerance_m)
    return count
