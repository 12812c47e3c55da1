"""``cbfswarm launch``: a whole swarm on one machine, one process per robot.

Starts the simulator, the coordinator and one agent per robot as separate processes. It
collects the agents' telemetry, writes the same outputs as ``cbfswarm sim``, and stops
every process it started: at the end, on Ctrl-C, and when any child fails.

The run ends when every robot is at its *current* goal (the simulator follows live goal
changes), or, with ``--hold``, only when stopped (Ctrl-C / SIGTERM); a ``--timeout``
also stops it with its outputs written. The agents' arena is twice the scenario's
extent (at least its extent plus :data:`ARENA_MARGIN_M`) unless ``--arena`` says
otherwise. Once the simulator's ``cbfswarm/<swarm>/sim/ready`` token appears, a line says
the swarm is ready.

How the processes reach each other (:class:`Network`):

``mesh`` (default)
    The launcher's session listens on a free 127.0.0.1 port and every child connects to
    it (and listens itself, so that the peers form a mesh).
``router`` (``--topology router``)
    The launcher's session is a router on that port; every child is its client.
``external`` (``--router ENDPOINT``)
    Someone else's router (``cbfswarm router`` on a base station): the launcher and
    every child are its clients.
``secured`` (``--secure``, ``--profile DIR``)
    A secured profile (TLS, passwords, access control; :mod:`cbfswarm.wire.security`):
    every process is a client of the profile's router with its own role's config.
    ``--secure`` generates a throw-away profile in a temporary folder (removed at the
    end) and runs its router as one more child; ``--profile`` uses an existing one whose
    router runs elsewhere (``cbfswarm security router``).

With ``--remote-agents`` the launcher starts no agent: it writes the command line of
each robot's agent to ``agent_commands.json`` and waits for them to join from other
machines (or network namespaces: :mod:`cbfswarm.experiments.netbed`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from cbfswarm import wire
from cbfswarm.errors import CbfSwarmError
from cbfswarm.experiments.observe import status_totals
from cbfswarm.experiments.reporting import print_summary, progress_bar, write_run_outputs
from cbfswarm.experiments.signals import sigterm_interrupts
from cbfswarm.sim.runner import SimConfig, metrics_from_trajectory
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.wire.receive import Receiver
from cbfswarm.wire.session import free_tcp_port, open_session

__all__ = [
    "ARENA_MARGIN_M",
    "ChildFlags",
    "ChildProcess",
    "LaunchError",
    "Network",
    "arena_of",
    "launch",
]

STOP_GRACE_S = 5.0  # SIGTERM first (agents brake), SIGKILL after this
SIMULATOR_WRITE_S = 60.0  # a stopped simulator writes its outputs within this
MAX_RESTARTS = 3  # per agent with --restart-agents: more means a crash loop, give up
ROUTER_START_S = 60.0  # --secure: how long the router may take to listen
AGENT_COMMANDS = "agent_commands.json"

ARENA_MARGIN_M = 1.0
"""The default arena reaches at least this far beyond every start and goal of the
scenario (m), and at least as far again as the scenario's extent: poses outside the arena
are dropped as corrupt, and robots detouring around a crowd (a 16-robot circle swap over a
lossy link) were measured 1.04 m beyond the starts, where a 1 m margin froze them."""


def arena_of(scenario: Scenario) -> float:
    """Half size of the arena a launched swarm's agents accept goals in (m): the
    scenario's extent plus the larger of :data:`ARENA_MARGIN_M` and that extent."""
    extent = float(
        np.max(np.abs(np.concatenate([scenario.start_positions, scenario.goals])), initial=0.0)
    )
    return extent + max(ARENA_MARGIN_M, extent)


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
            # A Ctrl-C or SIGTERM between the fork and Popen's return would unwind the
            # launcher with the new child unrecorded: never stopped, never listed.
            with _interrupts_deferred():
                self.process = subprocess.Popen(
                    self.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
                )
                self.pids.append(self.process.pid)
        finally:
            log.close()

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


@contextlib.contextmanager
def _interrupts_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM that arrive inside the block take effect at its end (raised
    again once the previous handlers are back), so the block is never cut short. Only on
    the main thread (elsewhere signals are not delivered to Python code anyway)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {
        sig: signal.signal(sig, lambda signum, _: pending.append(signum)) for sig in signals
    }
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        for signum in dict.fromkeys(pending):
            signal.raise_signal(signum)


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
class _Telemetry:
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


@dataclass(frozen=True)
class Network:
    """How the launcher and its children reach each other (see the module doc).

    Attributes:
        kind: ``mesh``, ``router`` (the launcher routes), ``external`` (someone else's
            router at ``endpoint``) or ``secured`` (the clients of ``profile``'s router).
        endpoint: What the children connect to (for ``secured``: the profile's).
        profile: The secured profile, for ``secured``.
        own_router: ``secured`` only: the launcher runs the profile's router as a child.
    """

    kind: str
    endpoint: str
    profile: Any = None
    own_router: bool = False

    def flags(self, role: str) -> list[str]:
        """The Zenoh flags of a child of ``role`` (``simulator``, ``coordinator`` or a
        robot id)."""
        if self.profile is not None:
            return ["--zenoh-config", str(self.config_of(role))]
        if self.kind == "mesh":
            return ["--connect", self.endpoint]
        return ["--connect", self.endpoint, "--mode", "client"]

    def config_of(self, role: str) -> Path:
        profile = self.profile
        assert profile is not None
        if role == "simulator":
            return Path(profile.simulator_config)
        if role == "coordinator":
            return Path(profile.coordinator_config)
        return Path(profile.agent_config(role))

    def open_launcher_session(self, lease_ms: int | None) -> Any:
        """The launcher's own session (telemetry; for mesh and router, the hub)."""
        if self.profile is not None:
            # Reading statuses is every role's right; the coordinator's is the operator's.
            return open_session((), (), self.profile.coordinator_config, lease_ms)
        if self.kind == "external":
            return open_session([], [self.endpoint], None, lease_ms, "client")
        mode = "router" if self.kind == "router" else "peer"
        return open_session([self.endpoint], (), None, lease_ms, mode)

    def attach_hint(self) -> str:
        if self.profile is not None:
            return f"attach with --zenoh-config {self.profile.coordinator_config}"
        if self.kind == "mesh":
            return f"attach with --connect {self.endpoint}"
        return f"attach with --connect {self.endpoint} --mode client"


@contextlib.contextmanager
def _network(args: argparse.Namespace, swarm: str, robots: tuple[str, ...]) -> Iterator[Network]:
    """The :class:`Network` the flags ask for; a ``--secure`` profile's folder is removed
    afterwards."""
    from cbfswarm.wire.security import init_profile, load_profile

    if getattr(args, "secure", False):
        folder = Path(tempfile.mkdtemp(prefix="cbfswarm-secure-"))
        try:
            endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
            profile = init_profile(folder, robots, swarm=swarm, endpoint=endpoint, days=1)
            yield Network("secured", endpoint, profile, own_router=True)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        return
    profile_dir = getattr(args, "profile", None)
    if profile_dir is not None:
        # Absolute: the agents' command lines (agent_commands.json) name their files.
        profile = load_profile(Path(profile_dir).resolve())
        if profile.swarm != swarm:
            raise CbfSwarmError(
                f"--profile {profile_dir} is for swarm {profile.swarm!r}, not {swarm!r}"
            )
        missing = [robot for robot in robots if robot not in profile.robots]
        if missing:
            raise CbfSwarmError(
                f"--profile {profile_dir} has no identity for {', '.join(missing)}: run "
                "`cbfswarm security init` with every robot"
            )
        yield Network("secured", profile.endpoint, profile)
        return
    router = getattr(args, "router", None)
    if router is not None:
        yield Network("external", router)
        return
    kind = "router" if getattr(args, "topology", None) == "router" else "mesh"
    yield Network(kind, f"tcp/127.0.0.1:{free_tcp_port()}")


def launch(
    args: argparse.Namespace, scenario: Scenario, config: SimConfig, flags: ChildFlags
) -> int:
    """Run the multi-process swarm described by ``args``; returns the exit status."""
    out: Path = args.out
    (out / "logs").mkdir(parents=True, exist_ok=True)
    swarm = wire.validate_id("swarm", args.swarm)
    with _network(args, swarm, scenario.robot_ids) as network:
        return _launch(args, scenario, config, flags, network)


def _children(
    args: argparse.Namespace,
    scenario: Scenario,
    flags: ChildFlags,
    network: Network,
    swarm: str,
) -> tuple[list[ChildProcess], dict[str, list[str]]]:
    """The processes to start (router first, simulator, coordinator, agents) and every
    agent's command line after ``cbfswarm``."""
    out: Path = args.out
    logs = out / "logs"
    faults = flags.faults
    pose_source = getattr(args, "pose_source", "frames")
    cell_flags = ["--cell-frames"] if pose_source == "cells" else []
    python = [sys.executable, "-m", "cbfswarm"]
    common = ["--swarm", swarm, "--clock", args.clock]
    simulator_flags: list[str] = []
    for flag, name in (("--start-timeout", "start_timeout"), ("--lost-timeout", "lost_timeout")):
        value = getattr(args, name, None)
        if value is not None:
            simulator_flags += [flag, str(value)]
    hold = bool(getattr(args, "hold", False))
    arena_m = getattr(args, "arena", None) or arena_of(scenario)
    # The scenario's goals were decided now: a live goal sent from now on is newer.
    issued_at = f"{time.time():.6f}"
    children: list[ChildProcess] = []
    if network.own_router:
        children.append(
            ChildProcess(
                "router",
                [
                    *python,
                    "security",
                    "router",
                    "--zenoh-config",
                    str(network.profile.router_config),
                ],
                logs / "router.log",
            )
        )
    children.append(
        ChildProcess(
            "simulator",
            [
                *python,
                "simulator",
                *common,
                *network.flags("simulator"),
                "--out",
                str(out),
                *cell_flags,
                *simulator_flags,
                *(["--hold"] if hold else []),
                *flags.world,
                *faults,
            ],
            logs / "simulator.log",
        )
    )
    children.append(
        ChildProcess(
            "coordinator",
            [
                *python,
                "coordinator",
                *common,
                *network.flags("coordinator"),
                "--quiet",
                "--issued-at",
                issued_at,
                *flags.world,
            ],
            logs / "coordinator.log",
        )
    )
    commands = {
        # The simulator publishes frames (every pose in one tick message): one delivery
        # per agent per tick instead of one per robot.
        robot: [
            "agent",
            "--id",
            robot,
            "--pose-source",
            pose_source,
            *common,
            *network.flags(robot),
            *flags.agent,
            *faults,
            "--arena",
            repr(arena_m),
            "--known-robots",
            ",".join(scenario.robot_ids),
        ]
        for robot in scenario.robot_ids
    }
    if not getattr(args, "remote_agents", False):
        children += [
            ChildProcess(f"agent-{robot}", [*python, *argv], logs / f"agent-{robot}.log")
            for robot, argv in commands.items()
        ]
    return children, commands


def _launch(
    args: argparse.Namespace,
    scenario: Scenario,
    config: SimConfig,
    flags: ChildFlags,
    network: Network,
) -> int:
    out: Path = args.out
    swarm = wire.validate_id("swarm", args.swarm)
    remote = bool(getattr(args, "remote_agents", False))
    hold = bool(getattr(args, "hold", False))
    children, commands = _children(args, scenario, flags, network, swarm)
    if remote:
        _write_atomically(out / AGENT_COMMANDS, json.dumps(commands, indent=2) + "\n")
    telemetry = _Telemetry(scenario.robot_ids)
    lease_ms = getattr(args, "lease_ms", None)
    interrupted = False
    timed_out = False
    terminated: list[bool] = []
    previous_sigterm = sigterm_interrupts(terminated)
    failure: str | None = None
    started = time.monotonic()
    began_s = time.time()
    session = None
    declared: list[Any] = []
    recorder = None
    try:
        if network.own_router:
            router = children[0]
            router.start()
            _write_pids(out, children)
            failure = _await_router(router)
        if failure is None:
            session = network.open_launcher_session(lease_ms)
            declared.append(
                session.declare_subscriber(wire.status_key(swarm, "*"), telemetry.on_status)
            )
            declared.append(
                session.liveliness().declare_subscriber(
                    wire.sim_ready_key(swarm), _ReadyLine(swarm, scenario.count), history=True
                )
            )
            if getattr(args, "record", None) is not None:
                # Subscribed before any child starts: the recording misses nothing.
                recorder = _recorder(session, args, scenario, config, network).start()
            secured = " (secured: TLS, passwords, access control)" if network.profile else ""
            print(
                f"cbfswarm launch: swarm '{swarm}', {scenario.count} agents, clock "
                f"{args.clock}; Zenoh endpoint {network.endpoint}{secured} "
                f"({network.attach_hint()})",
                flush=True,
            )
            if remote:
                example = " ".join(["cbfswarm", *commands[scenario.robot_ids[0]]])
                print(
                    f"cbfswarm launch: waiting for {scenario.count} agents started elsewhere; "
                    f"their command lines are in {out / AGENT_COMMANDS}, e.g. {example}",
                    flush=True,
                )
            for child in children:
                if child.process is None:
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
        if recorder is not None:
            record_report = recorder.stop()
            if not args.quiet or record_report.error or record_report.dropped:
                print(f"cbfswarm launch: {record_report.summary()}", file=sys.stderr)
        for entity in declared:
            with contextlib.suppress(Exception):
                entity.undeclare()
        if session is not None:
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
    code = _write_results(args, out, children, telemetry, scenario, config, started, network)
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
    simulator = next(child for child in children if child.name == "simulator")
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
    network: Network,
) -> int:
    """metrics.json, plots and the summary from what the simulator wrote."""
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
        summary = result["telemetry"]
        print(
            f"stale data           {summary['stale_neighbor_reports']} statuses with a stale "
            f"neighbour, {summary['uncooperative_reports']} with a lost one, "
            f"{summary['stale_pose_reports']} braked on a stale own pose"
        )
        if agents_rss:
            print(f"agent RSS            max {result['agent_max_rss_mib']:.1f} MiB")
    return 0


def _recorder(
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


def _await_router(router: ChildProcess) -> str | None:
    """Wait until the router child says it runs; a failure message if it does not."""
    deadline = time.monotonic() + ROUTER_START_S
    while time.monotonic() < deadline:
        try:
            if "running" in router.log_path.read_text(errors="replace"):
                return None
        except OSError:
            pass
        code = router.poll()
        if code is not None:
            return f"the router exited with status {code}:\n{router.log_tail()}"
        time.sleep(0.05)
    return f"the router did not start within {ROUTER_START_S:g} s:\n{router.log_tail()}"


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
    simulator = next(c for c in children if c.name == "simulator")
    started = time.monotonic()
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
            for child in children:
                if child is simulator:
                    continue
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
                _write_progress(out, telemetry, config.goal_tolerance_m, started)
            if update is not None:
                update(_robots_at_goal(telemetry, config.goal_tolerance_m))
            time.sleep(0.1)
    finally:
        for child in children:
            child.sample_rss()
        close()


def _write_progress(out: Path, telemetry: _Telemetry, tolerance_m: float, started: float) -> None:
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
        "at_goal": _robots_at_goal(telemetry, tolerance_m),
    }
    _write_atomically(out / "progress.json", json.dumps(progress) + "\n")


def _write_atomically(path: Path, text: str) -> None:
    """Write ``text`` so that a reader never sees a partial file (others poll these)."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text, encoding="utf-8")
    temporary.replace(path)


def _robots_at_goal(telemetry: _Telemetry, tolerance_m: float) -> int:
    with telemetry.lock:
        statuses = list(telemetry.latest.values())
    count = 0
    for s in statuses:
        if s.x_m is None or s.y_m is None or s.goal_x_m is None or s.goal_y_m is None:
            continue
        count += int(np.hypot(s.x_m - s.goal_x_m, s.y_m - s.goal_y_m) <= tolerance_m)
    return count


def _stop_all(children: list[ChildProcess]) -> None:
    """SIGTERM every running child (agents brake on it), then SIGKILL stragglers; the
    router last, so that the others' last words (zero wheels) still get through."""
    _stop(c for c in children if c.name != "router")
    _stop(c for c in children if c.name == "router")


def _stop(children: Iterator[ChildProcess]) -> None:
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
