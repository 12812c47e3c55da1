"""A swarm deployed on a :class:`~.bed.Bed` as on real machines: the router and the
launcher (simulator, coordinator, telemetry) on the base host, one agent per robot host."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cbfswarm.experiments.netbed.bed import BASE, Bed, BedError

__all__ = ["CLI", "ROUTER_PORT", "Rehearsal", "RehearsalResult"]

ROUTER_PORT = 7447
CLI = [sys.executable, "-m", "cbfswarm"]


@dataclass
class RehearsalResult:
    """How a rehearsal ended.

    Attributes:
        returncode: The launcher's exit status (0: the run completed).
        metrics: Its ``metrics.json`` (``None`` when it wrote none).
        agents: Robot -> the agent's ``--report`` (its counters at exit).
        agent_returncodes: Robot -> the agent's exit status.
        links: Per shaped host, the link emulator's packet counters.
        wall_s: From the launcher's start to its end.
        launcher_log: The tail of the launcher's output.
    """

    returncode: int
    metrics: dict[str, Any] | None
    agents: dict[str, dict[str, Any]]
    agent_returncodes: dict[str, int]
    links: dict[str, dict[str, dict[str, int]]]
    wall_s: float
    launcher_log: str


class Rehearsal:
    """A swarm deployed on a :class:`Bed` as it would be on real machines.

    The base host runs the router (``cbfswarm router``, or with ``secure`` the profile's
    ``cbfswarm security router``) and ``cbfswarm launch --remote-agents`` (simulator,
    coordinator, telemetry, metrics: the launcher's own code); each robot host runs its
    robot's agent, with the command line the launcher wrote, as a client of the router at
    the base's address. Every process is started through the bed, so
    :meth:`Bed.destroy` stops whatever is left.

    Args:
        bed: The bed (its robots are the swarm).
        out: Output folder: the launcher's outputs, ``logs/`` of every process,
            ``agents/<robot>.json`` (each agent's report) and, with ``secure``,
            ``profile/`` (the secured profile, generated for the base's address).
        launch_flags: More flags for ``cbfswarm launch`` (scenario, clock, ...); its
            ``--agents`` and ``--out`` are set here.
        secure: TLS, passwords and access control end to end (the profile's router).
        lease_ms: Zenoh lease of every process and of the router (how soon a robot off
            the network counts as gone); ``None``: Zenoh's 10 s.
    """

    def __init__(
        self,
        bed: Bed,
        out: Path,
        launch_flags: Sequence[str] = (),
        *,
        secure: bool = False,
        lease_ms: int | None = None,
        swarm: str = "swarm",
    ) -> None:
        self.bed = bed
        self.out = out
        self.launch_flags = list(launch_flags)
        self.secure = secure
        self.lease_ms = lease_ms
        self.swarm = swarm
        self.scheme = "tls" if secure else "tcp"
        self.endpoint = f"{self.scheme}/{bed.base.address}:{ROUTER_PORT}"
        self.logs = out / "logs"
        self.router: subprocess.Popen[Any] | None = None
        self.launcher: subprocess.Popen[Any] | None = None
        self.agents: dict[str, subprocess.Popen[Any]] = {}
        self.profile: Any = None
        self._started_s = 0.0
        self._router_starts = 0

    # ------------------------------------------------------------------ start
    def start(self, timeout_s: float = 120.0) -> None:
        """Router, launcher, then one agent per robot host."""
        self.logs.mkdir(parents=True, exist_ok=True)
        (self.out / "agents").mkdir(exist_ok=True)
        # A previous run's files must not be taken for this one's (they are polled).
        stale = ["agent_commands.json", "progress.json", "metrics.json", "processes.json"]
        for path in [*(self.out / name for name in stale), *(self.out / "agents").glob("*.json")]:
            path.unlink(missing_ok=True)
        if self.secure:
            from cbfswarm.wire.security import init_profile

            self.profile = init_profile(
                self.out / "profile",
                self.bed.robots,
                swarm=self.swarm,
                endpoint=self.endpoint,
                hosts=[self.bed.base.address],
                days=1,
                force=True,
            )
        self.start_router()
        lease = [] if self.lease_ms is None else ["--lease-ms", str(self.lease_ms)]
        network = (
            ["--profile", str(self.profile.directory)]
            if self.secure
            else ["--router", self.endpoint]
        )
        argv = [
            *CLI,
            "launch",
            "--swarm",
            self.swarm,
            "--agents",
            str(len(self.bed.robots)),
            *network,
            *lease,
            "--remote-agents",
            "--out",
            str(self.out),
            "--quiet",
            *self.launch_flags,
        ]
        self._started_s = time.monotonic()
        self.launcher = self.bed.start(BASE, argv, self.logs / "launcher.log")
        commands = self.out / "agent_commands.json"
        self._wait(commands.exists, timeout_s, "the launcher's agent_commands.json")
        for robot, command in json.loads(commands.read_text()).items():
            report = self.out / "agents" / f"{robot}.json"
            self.agents[robot] = self.bed.start(
                robot,
                [*CLI, *command, "--report", str(report)],
                self.logs / f"agent-{robot}.log",
            )

    def start_router(self) -> None:
        """Start the router on the base host and wait until it routes."""
        if self.secure:
            argv = [*CLI, "security", "router", "--zenoh-config", str(self.profile.router_config)]
        else:
            argv = [*CLI, "router", "--listen", f"tcp/0.0.0.0:{ROUTER_PORT}"]
            if self.lease_ms is not None:
                argv += ["--lease-ms", str(self.lease_ms)]
        self._router_starts += 1
        log = self.logs / f"router-{self._router_starts}.log"
        self.router = self.bed.start(BASE, argv, log)
        router = self.router

        def running() -> bool:
            if router.poll() is not None:
                raise BedError(f"the router exited with status {router.returncode}: {_tail(log)}")
            return log.exists() and "running" in log.read_text(errors="replace")

        self._wait(running, 60.0, "the router")

    def stop_router(self) -> int:
        """Stop the router (SIGTERM); its exit status."""
        assert self.router is not None
        return Bed.stop(self.router)

    def restart_router(self) -> None:
        """Stop the router and start it again (every client loses it meanwhile)."""
        self.stop_router()
        self.start_router()

    # ------------------------------------------------------------------ watch
    def progress(self) -> dict[str, Any]:
        """The launcher's ``progress.json`` (empty before the first one)."""
        try:
            return dict(json.loads((self.out / "progress.json").read_text()))
        except (OSError, ValueError):
            return {}

    def wait_moving(self, timeout_s: float = 180.0) -> None:
        """Until every agent reports a goal and steps (the run is on)."""
        count = len(self.bed.robots)
        self._wait(
            lambda: len(self.progress().get("moving", [])) >= count, timeout_s, "every agent moving"
        )

    def _wait(self, done: Any, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            if self.launcher is not None and self.launcher.poll() is not None:
                raise BedError(
                    f"the launcher exited with status {self.launcher.returncode} while "
                    f"waiting for {what}: {_tail(self.logs / 'launcher.log')}"
                )
            if time.monotonic() > deadline:
                raise BedError(f"{what} not there within {timeout_s:g} s")
            time.sleep(0.1)

    # ------------------------------------------------------------------ end
    def wait(self, timeout_s: float = 600.0) -> RehearsalResult:
        """Until the launcher ends (the run completed or failed); then stop the agents
        (they brake and write their reports) and collect the results. The router keeps
        running (:meth:`stop_router`, or the bed stops it)."""
        assert self.launcher is not None
        try:
            returncode = self.launcher.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            Bed.stop(self.launcher)
            raise BedError(f"the run did not end within {timeout_s:g} s") from None
        wall_s = time.monotonic() - self._started_s
        links = self.bed.link_stats()
        # All at once: an agent still running after the simulator ended brakes (no poses).
        codes = dict(zip(self.agents, Bed.stop_many(list(self.agents.values())), strict=True))
        metrics_path = self.out / "metrics.json"
        metrics = None
        if returncode == 0 and metrics_path.exists():
            metrics = json.loads(metrics_path.read_text())
        reports = {}
        for robot in self.agents:
            with contextlib.suppress(OSError, ValueError):
                reports[robot] = json.loads((self.out / "agents" / f"{robot}.json").read_text())
        log = _tail(self.logs / "launcher.log", 2000)
        return RehearsalResult(returncode, metrics, reports, codes, links, wall_s, log)


def _tail(path: Path, chars: int = 600) -> str:
    try:
        return path.read_text(errors="replace")[-chars:].strip()
    except OSError:
        return ""
