"""``cbfswarm launch``: a whole swarm on one machine, one process per robot.

Starts the simulator, the coordinator and one agent per robot as separate processes on
loopback. The launcher's own Zenoh session listens on a free 127.0.0.1 port and every
child connects to it (and listens itself, so that the peers form a mesh); no router is
needed. It collects the agents' telemetry, writes the same outputs as ``cbfswarm sim``,
and stops every process it started: at the end, on Ctrl-C, and when any child fails.

The run ends when every robot is at its *current* goal (the simulator follows live goal
changes), or, with ``--hold``, only when stopped (Ctrl-C / SIGTERM); a ``--timeout``
also stops it with its outputs written. The agents' arena is the scenario's extent plus
:data:`ARENA_MARGIN_M` unless ``--arena`` says otherwise. Once the simulator's
``cbfswarm/<swarm>/sim/ready`` token appears, a line says the swarm is ready.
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
import zenoh

from cbfswarm import wire
from cbfswarm.errors import CbfSwarmError
from cbfswarm.experiments.reporting import print_summary, progress_bar, write_run_outputs
from cbfswarm.sim.runner import SimConfig, metrics_from_trajectory
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.wire.receive import Receiver
from cbfswarm.wire.session import free_tcp_port, open_session

__all__ = ["ARENA_MARGIN_M", "ChildFlags", "ChildProcess", "LaunchError", "arena_of", "launch"]

STOP_GRACE_S = 5.0  # SIGTERM first (agents brake), SIGKILL after this
SIMULATOR_WRITE_S = 60.0  # a stopped simulator writes its outputs within this
MAX_RESTARTS = 3  # per agent with --restart-agents: more means a crash loop, give up

ARENA_MARGIN_M = 1.0
"""The default arena reaches this far beyond every start and goal of the scenario (m)."""


def arena_of(scenario: Scenario) -> float:
    """Half size of the arena a launched swarm's agents accept goals in (m): the
    scenario's extent plus :data:`ARENA_MARGIN_M`."""
    extent = float(
        np.max(np.abs(np.concatenate([scenario.start_positions, scenario.goals])), initial=0.0)
    )
    return extent + ARENA_MARGIN_M


class _TimedOutError(Exception):
    """The launch's --timeout passed."""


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
    hold = bool(getattr(args, "hold", False))
    arena_m = getattr(args, "arena", None) or arena_of(scenario)
    # The scenario's goals were decided now: a live goal sent from now on is newer.
    issued_at = f"{time.time():.6f}"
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
                *(["--hold"] if hold else []),
                *flags.world,
                *faults,
            ],
            logs / "simulator.log",
        ),
        ChildProcess(
            "coordinator",
            [*python, "coordinator", *common, "--quiet", "--issued-at", issued_at, *flags.world],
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
                "--arena",
                repr(arena_m),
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
    timed_out = False
    terminated: list[bool] = []
    previous_sigterm = _sigterm_interrupts(terminated)
    failure: str | None = None
    started = time.monotonic()
    began_s = time.time()
    declared: list[Any] = []
    try:
        declared.append(
            session.declare_subscriber(wire.status_key(swarm, "*"), telemetry.on_status)
        )
        declared.append(
            session.liveliness().declare_subscriber(
                wire.sim_ready_key(swarm), _ReadyLine(swarm, scenario.count), history=True
            )
        )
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
    except _TimedOutError:
        timed_out = True
    finally:
        _write_pids(out, children)  # also when interrupted while starting them
        # Stopped on purpose (--hold, --timeout): the simulator writes its outputs first.
        graceful = (hold and interrupted) or timed_out
        written = graceful and _stop_simulator(children) and _fresh(out / "trajectory.npz", began_s)
        _stop_all(children)
        for entity in declared:
            with contextlib.suppress(Exception):
                entity.undeclare()
        session.close()
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)
    if interrupted and not (hold and written):
        what = "terminated" if terminated else "interrupted"
        print(f"cbfswarm launch: {what}; every process stopped", file=sys.stderr)
        return 128 + signal.SIGTERM if terminated else 130
    if timed_out and not written:
        failure = f"timed out after {args.timeout} s, before the swarm started: no outputs"
    if failure is not None:
        print(f"cbfswarm launch: {failure}; every process stopped", file=sys.stderr)
        return 1
    code = _write_results(args, out, children, telemetry, scenario, config, started)
    if timed_out:
        print(
            f"cbfswarm launch: timed out after {args.timeout} s; outputs written to {out}; "
            "every process stopped",
            file=sys.stderr,
        )
        return 1
    if interrupted:
        print(f"cbfswarm launch: held swarm stopped; outputs written to {out}", file=sys.stderr)
    return code


class _ReadyLine:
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


def _fresh(path: Path, since_s: float) -> bool:
    """Whether ``path`` was written since ``since_s`` (wall clock): by this run."""
    try:
        return path.stat().st_mtime >= since_s - 1.0
    except OSError:
        return False


def _stop_simulator(children: list[ChildProcess]) -> bool:
    """SIGTERM the simulator and wait for it to write its outputs; whether it did."""
    simulator = children[0]
    if simulator.process is None:
        return False
    if simulator.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            simulator.process.send_signal(signal.SIGTERM)
        try:
            simulator.process.wait(timeout=SIMULATOR_WRITE_S)
        except subprocess.TimeoutExpired:
            return False
    return simulator.poll() == 0


def _write_results(
    args: argparse.Namespace,
    out: Path,
    children: list[ChildProcess],
    telemetry: _Telemetry,
    scenario: Scenario,
    config: SimConfig,
    started: float,
) -> int:
    """metrics.json, plots and the summary from what the simulator wrote."""
    trajectory = Trajectory.load(out / "trajectory.npz")
    sim_report = json.loads((out / "sim_report.json").read_text())
    with telemetry.lock:
        infeasible = sum(s.infeasible_count for s in telemetry.latest.values())
        deadlock_events = sum(s.deadlock_events for s in telemetry.latest.values())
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
                raise _TimedOutError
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
