"""The processes ``cbfswarm launch`` starts (:mod:`cbfswarm.experiments.launch`): their
command lines, starting them without losing one to a signal, and stopping them.

:func:`child_processes` builds the router (``--secure``), the simulator, the coordinator
and one agent per robot (none with ``--remote-agents``), in that order, from the
:class:`ChildFlags` the command line gave; :func:`stop_all` stops them (SIGTERM, then
SIGKILL after :data:`STOP_GRACE_S`), the router last. ``processes.json`` lists every PID
ever started (:func:`write_pids`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cbfswarm.errors import CbfSwarmError
from cbfswarm.experiments.launch_network import Network
from cbfswarm.sim.scenarios import Scenario

__all__ = [
    "ARENA_MARGIN_M",
    "ROUTER_START_S",
    "SIMULATOR_WRITE_S",
    "STOP_GRACE_S",
    "ChildFlags",
    "ChildProcess",
    "LaunchError",
    "arena_of",
    "await_router",
    "child_processes",
    "stop_all",
    "stop_simulator",
    "write_pids",
]

STOP_GRACE_S = 5.0  # SIGTERM first (agents brake), SIGKILL after this
SIMULATOR_WRITE_S = 60.0  # a stopped simulator writes its outputs within this
ROUTER_START_S = 60.0  # --secure: how long the router may take to listen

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


def child_processes(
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
    if getattr(args, "ignore_expiry", False):
        simulator_flags.append("--ignore-expiry")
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
            ChildProcess(
                f"agent-{robot}",
                # Its counters at exit (CPU per step among them), for metrics.json.
                [*python, *argv, "--report", str(agent_report_path(out, robot))],
                logs / f"agent-{robot}.log",
            )
            for robot, argv in commands.items()
        ]
    return children, commands


def agent_report_path(out: Path, robot: str) -> Path:
    """Where a launched agent writes its ``--report`` (its counters at exit)."""
    return out / "logs" / f"agent-{robot}.report.json"


def stop_simulator(children: list[ChildProcess]) -> bool:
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


def await_router(router: ChildProcess) -> str | None:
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


def write_pids(out: Path, children: list[ChildProcess]) -> None:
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


def stop_all(children: list[ChildProcess]) -> None:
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
