"""``cbfswarm launch``: a whole swarm on one machine, one process per robot.

Starts the simulator, the coordinator and one agent per robot as separate processes on
loopback. The launcher's own Zenoh session listens on a free 127.0.0.1 port and every
child connects to it (and listens itself, so that the peers form a mesh); no router is
needed. It collects the agents' telemetry, writes the same outputs as ``cbfswarm sim``,
and stops every process it started: at the end, on Ctrl-C, and when any child fails.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cbfswarm import wire
from cbfswarm.errors import CbfSwarmError
from cbfswarm.experiments.reporting import print_summary, progress_bar, write_run_outputs
from cbfswarm.sim.runner import SimConfig, metrics_from_trajectory
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.wire.receive import Receiver
from cbfswarm.wire.session import free_tcp_port, open_session

__all__ = ["ChildFlags", "ChildProcess", "LaunchError", "launch"]

STOP_GRACE_S = 5.0  # SIGTERM first (agents brake), SIGKILL after this
MAX_RESTARTS = 3  # per agent with --restart-agents: more means a crash loop, give up


class LaunchError(CbfSwarmError, RuntimeError):
    """A child process failed; the launcher stopped the others."""


@dataclass
class ChildProcess:
    """One process the launcher started."""

    name: str
    argv: list[str]
    log_path: Path
    process: subprocess.Popen[bytes] | None = None
    max_rss_kib: int = 0
    pids: list[int] = field(default_factory=list)
    """Every PID this child had (a restarted agent gets a new one)."""
    restarts: int = 0

    def start(self) -> None:
        # Append: a restarted child keeps the log of its previous life.
        log = self.log_path.open("ab")
        try:
            self.process = subprocess.Popen(
                self.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
            )
        finally:
            log.close()
        self.pids.append(self.process.pid)

    @property
    def pid(self) -> int:
        assert self.process is not None
        return self.process.pid

    def poll(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def sample_rss(self) -> None:
        """Record the peak resident memory seen so far (from /proc, KiB)."""
        try:
            with open(f"/proc/{self.pid}/status", encoding="ascii") as status:
                for line in status:
                    if line.startswith("VmRSS:"):
                        self.max_rss_kib = max(self.max_rss_kib, int(line.split()[1]))
        except (OSError, ValueError):
            pass

    def log_tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


@dataclass
class _Telemetry:
    """Agents' status reports, gathered by the launcher's session."""

    roster: tuple[str, ...]
    lock: threading.Lock = field(default_factory=threading.Lock)
    latest: dict[str, wire.AgentStatus] = field(default_factory=dict)
    solve_times_s: list[float] = field(default_factory=list)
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
        with self.lock:
            self.latest[status.robot] = status
            if status.filter_status != "idle":
                self.solve_times_s.append(status.solve_time_s)


@dataclass(frozen=True)
class ChildFlags:
    """Flags the launcher hands its children.

    Attributes:
        world: To the simulator and the coordinator (scenario, configuration, network).
        agent: To every agent (configuration, network, agent options).
        faults: Fault injection, to the simulator and the agents.
    """

    world: list[str]
    agent: list[str]
    faults: list[str] = field(default_factory=list)


def launch(
    args: argparse.Namespace, scenario: Scenario, config: SimConfig, flags: ChildFlags
) -> int:
    """Run the multi-process swarm described by ``args``; returns the exit status."""
    faults = flags.faults
    pose_source = getattr(args, "pose_source", "frames")
    cell_flags = ["--cell-frames"] if pose_source == "cells" else []

    out: Path = args.out
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    swarm = wire.validate_id("swarm", args.swarm)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    python = [sys.executable, "-m", "cbfswarm"]
    common = ["--swarm", swarm, "--connect", endpoint, "--clock", args.clock]
    children = [
        ChildProcess(
            "simulator",
            [
                *python,
                "simulator",
                *common,
                "--out",
                str(out),
                *cell_flags,
                *flags.world,
                *faults,
            ],
            logs / "simulator.log",
        ),
        ChildProcess(
            "coordinator",
            [*python, "coordinator", *common, "--quiet", *flags.world],
            logs / "coordinator.log",
        ),
    ]
    children += [
        ChildProcess(
            f"agent-{robot}",
            # The simulator publishes frames (every pose in one tick message): one
            # delivery per agent per tick instead of one per robot.
            [
                *python,
                "agent",
                "--id",
                robot,
                "--pose-source",
                pose_source,
                *common,
                *flags.agent,
                *faults,
                "--known-robots",
                ",".join(scenario.robot_ids),
            ],
            logs / f"agent-{robot}.log",
        )
        for robot in scenario.robot_ids
    ]
    telemetry = _Telemetry(scenario.robot_ids)
    # Mesh: the launcher is one more peer (the others find each other through it);
    # router: it routes for every child, each a client with one link.
    router = getattr(args, "topology", "mesh") == "router"
    session = open_session(
        listen=[endpoint],
        lease_ms=getattr(args, "lease_ms", None),
        mode="router" if router else "peer",
    )
    interrupted = False
    terminated: list[bool] = []
    previous_sigterm = _sigterm_interrupts(terminated)
    failure: str | None = None
    started = time.monotonic()
    subscriber = None
    try:
        subscriber = session.declare_subscriber(wire.status_key(swarm, "*"), telemetry.on_status)
        print(
            f"cbfswarm launch: swarm '{swarm}', {scenario.count} agents, clock {args.clock}; "
            f"Zenoh endpoint {endpoint} (attach with --connect {endpoint})",
            flush=True,
        )
        for child in children:
            child.start()
        _write_pids(out, children)
        failure = _supervise(children, telemetry, scenario, config, args, out)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        _write_pids(out, children)  # also when interrupted while starting them
        _stop_all(children)
        if subscriber is not None:
            subscriber.undeclare()
        session.close()
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)
    if interrupted:
        what = "terminated" if terminated else "interrupted"
        print(f"cbfswarm launch: {what}; every process stopped", file=sys.stderr)
        return 128 + signal.SIGTERM if terminated else 130
    if failure is not None:
        print(f"cbfswarm launch: {failure}; every process stopped", file=sys.stderr)
        return 1
    trajectory = Trajectory.load(out / "trajectory.npz")
    sim_report = json.loads((out / "sim_report.json").read_text())
    with telemetry.lock:
        infeasible = sum(s.infeasible_count for s in telemetry.latest.values())
        deadlock_events = sum(s.deadlock_events for s in telemetry.latest.values())
        share_totals = {
            name: sum(getattr(s, name) for s in telemetry.latest.values())
            for name in ("share_messages", "share_fallbacks", "share_stale")
        }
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
    result = {
        **metrics.to_dict(),
        "clock": args.clock,
        "wall_time_s": time.monotonic() - started,
        "simulator": sim_report,
        "agent_max_rss_mib": max(
            (c.max_rss_kib for c in children if c.name.startswith("agent-")), default=0
        )
        / 1024,
        "agent_mean_rss_mib": float(
            np.mean([c.max_rss_kib for c in children if c.name.startswith("agent-")])
        )
        / 1024,
        "telemetry_decode_errors": telemetry.decode_errors,
        "agent_decode_errors": sum(s.decode_errors for s in telemetry.latest.values()),
        **share_totals,
        "agent_restarts": {c.name: c.restarts for c in children if c.restarts},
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
        print(f"agent RSS            max {result['agent_max_rss_mib']:.1f} MiB")
    return 0


def _write_pids(out: Path, children: list[ChildProcess]) -> None:
    """``processes.json``: name -> current PID, and every PID ever started (restarts)."""
    (out / "processes.json").write_text(
        json.dumps(
            {
                "current": {c.name: c.pid for c in children if c.process is not None},
                "all": [pid for c in children for pid in c.pids],
            },
            indent=2,
        )
        + "\n",
        encoding="utf-8",
    )


def _supervise(
    children: list[ChildProcess],
    telemetry: _Telemetry,
    scenario: Any,
    config: Any,
    args: argparse.Namespace,
    out: Path,
) -> str | None:
    """Wait for the simulator to finish; return a failure message if a child dies first
    (with ``--restart-agents``, a dead agent is started again instead, up to
    ``MAX_RESTARTS`` times)."""
    simulator = children[0]
    update, close = progress_bar(scenario.count, "robots at goal", args.quiet, unit="robot")
    last_rss = 0.0
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    try:
        while True:
            code = simulator.poll()
            if code is not None:
                return (
                    None
                    if code == 0
                    else f"the simulator exited with status {code}:\n{simulator.log_tail()}"
                )
            for child in children[1:]:
                code = child.poll()
                is_agent = child.name.startswith("agent-")
                if (
                    code is not None
                    and is_agent
                    and getattr(args, "restart_agents", False)
                    and child.restarts < MAX_RESTARTS
                ):
                    child.restarts += 1
                    print(
                        f"cbfswarm launch: {child.name} (pid {child.pid}) exited with status "
                        f"{code}; restarting it ({child.restarts}/{MAX_RESTARTS})",
                        file=sys.stderr,
                        flush=True,
                    )
                    child.start()
                    _write_pids(out, children)
                    continue
                if code is not None and (code != 0 or is_agent):
                    return (
                        f"{child.name} (pid {child.pid}) exited with status {code}:\n"
                        f"{child.log_tail()}"
                    )
            if deadline is not None and time.monotonic() > deadline:
                return f"timed out after {args.timeout} s"
            if time.monotonic() - last_rss > 1.0:
                for child in children:
                    child.sample_rss()
                last_rss = time.monotonic()
            if update is not None:
                update(_robots_at_goal(telemetry, config.goal_tolerance_m))
            time.sleep(0.1)
    finally:
        for child in children:
            child.sample_rss()
        close()


def _robots_at_goal(telemetry: _Telemetry, tolerance_m: float) -> int:
    with telemetry.lock:
        statuses = list(telemetry.latest.values())
    count = 0
    for s in statuses:
        if s.x_m is None or s.y_m is None or s.goal_x_m is None or s.goal_y_m is None:
            continue
        count += int(np.hypot(s.x_m - s.goal_x_m, s.y_m - s.goal_y_m) <= tolerance_m)
    return count


def _sigterm_interrupts(terminated: list[bool]) -> Any:
    """Make SIGTERM unwind like Ctrl-C, so the launcher stops every child instead of
    dying and orphaning them; ``terminated`` records that it came. Only the first
    SIGTERM interrupts (a second one must not cut the stopping short). Returns the
    previous handler, or None off the main thread (handlers cannot be set there)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def on_sigterm(signum: int, frame: Any) -> None:
        if not terminated:
            terminated.append(True)
            raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, on_sigterm)


def _stop_all(children: list[ChildProcess]) -> None:
    """SIGTERM every running child (agents brake on it), then SIGKILL stragglers."""
    running = [c for c in children if c.process is not None and c.poll() is None]
    for child in running:
        with contextlib.suppress(ProcessLookupError):
            child.process.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
    deadline = time.monotonic() + STOP_GRACE_S
    for child in running:
        try:
            child.process.wait(timeout=max(0.0, deadline - time.monotonic()))  # type: ignore[union-attr]
        except subprocess.TimeoutExpired:
            os.kill(child.pid, signal.SIGKILL)
            child.process.wait()  # type: ignore[union-attr]
