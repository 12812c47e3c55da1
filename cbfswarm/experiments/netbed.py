"""A multi-host test bed on one Linux machine: network namespaces, veth links, a bridge,
and real link faults.

Each host is a network namespace with one interface ``eth0`` on a private subnet
(``192.0.2.0/24``, the documentation range the guides' examples use: the base station
is ``192.0.2.10``, robot *i* is ``192.0.2.(21 + i)``). Every ``eth0`` is one end of a veth
pair whose other end is a port of a bridge, and the bridge lives in a namespace of its
own (the "switch"), so nothing of the bed appears in the machine's own network stack:
no address, route or interface of it is visible outside, and no packet can leave.

Faults are real, in the kernel's packet path of a robot's link:

- **down / up**: the switch port of the robot goes down (its ``eth0`` loses carrier,
  as when a robot leaves the Wi-Fi) and comes back;
- **loss, delay, jitter, reordering**: each direction of the link goes through an
  iptables NFQUEUE rule in the robot's namespace (``OUTPUT``: uplink, ``INPUT``:
  downlink) served by :mod:`cbfswarm.experiments.linkem`, which drops or holds each
  packet (netem's semantics; ``sch_netem`` is not built into every kernel, NFQUEUE is
  part of netfilter).

Everything the bed creates is named ``cbfbed-<pid>x<n>-<host>`` (the creating process's
PID): :func:`remove_leftovers` deletes the namespaces of beds whose creator is gone (a
crashed run), and :meth:`Bed.destroy` removes a bed's own, whatever state it is in.
Processes started with :meth:`Bed.start` are stopped by PID before the namespaces go.

Needs root, ``ip`` (iproute2) and, for loss/delay, ``iptables``. :func:`bed_unavailable`
says why a machine cannot run it (tests skip with that reason).

Command line (``scripts/netbed``): ``python -m cbfswarm.experiments.netbed --help``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

from cbfswarm.errors import CbfSwarmError
from cbfswarm.experiments.linkem import LinkFaults

__all__ = [
    "BASE",
    "PREFIX",
    "ROUTER_PORT",
    "SUBNET",
    "Bed",
    "BedError",
    "Host",
    "LinkFaults",
    "Rehearsal",
    "RehearsalResult",
    "bed_unavailable",
    "remove_leftovers",
]

PREFIX = "cbfbed"
"""Every namespace of a bed is named ``PREFIX-<pid>x<n>-<host>``."""
SUBNET = "192.0.2"
"""The bed's /24 (inside its namespaces only)."""
BASE = "base"
"""Name of the base-station host."""
BASE_OCTET = 10
FIRST_ROBOT_OCTET = 21
SWITCH = "sw"
BRIDGE = "br0"
STOP_GRACE_S = 5.0
ROUTER_PORT = 7447
CLI = [sys.executable, "-m", "cbfswarm"]

_beds = itertools.count()


class BedError(CbfSwarmError, RuntimeError):
    """The bed could not be built or changed (the command and its error in one line)."""


@dataclass(frozen=True)
class Host:
    """One machine of the bed.

    Attributes:
        name: Its name in the bed (``base``, a robot id, or an extra host).
        netns: Its network namespace.
        address: Its IPv4 address on the bed's subnet.
        port: Its port on the switch's bridge (the other end of its ``eth0``).
    """

    name: str
    netns: str
    address: str
    port: str


def _run(argv: Sequence[str], *, check: bool = True, stdin: str | None = None) -> str:
    """Run a setup command; BedError with its stderr when it fails."""
    done = subprocess.run(
        list(argv), input=stdin, capture_output=True, text=True, timeout=30, check=False
    )
    if check and done.returncode != 0:
        reason = (done.stderr or done.stdout).strip().splitlines()
        raise BedError(f"{' '.join(argv)}: {reason[-1] if reason else f'exit {done.returncode}'}")
    return done.stdout


def _in(netns: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", netns, *argv]


def _queue(number: int) -> list[str]:
    """The iptables target that hands packets to link-emulator queue ``number``."""
    return ["-j", "NFQUEUE", "--queue-num", str(number)]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _namespaces() -> list[str]:
    try:
        return sorted(os.listdir("/run/netns"))
    except FileNotFoundError:
        return []


def _kill_namespace(netns: str) -> None:
    """SIGKILL whatever still runs in ``netns`` (by PID), then delete it."""
    out = _run(["ip", "netns", "pids", netns], check=False)
    for token in out.split():
        with contextlib.suppress(ValueError, ProcessLookupError):
            os.kill(int(token), signal.SIGKILL)
    _run(["ip", "netns", "delete", netns], check=False)


def remove_leftovers(prefix: str = PREFIX) -> list[str]:
    """Delete the namespaces of beds whose creating process is gone (a crashed or
    killed run), with whatever still runs in them. Returns what was removed."""
    removed = []
    for netns in _namespaces():
        if not netns.startswith(prefix + "-"):
            continue
        owner = netns[len(prefix) + 1 :].split("x", 1)[0]
        if owner.isdigit() and int(owner) != os.getpid() and _alive(int(owner)):
            continue  # another live bed (another test run): not ours to touch
        if owner.isdigit() and int(owner) == os.getpid():
            continue  # this process's beds are removed by Bed.destroy
        _kill_namespace(netns)
        removed.append(netns)
    return removed


def bed_unavailable(*, faults: bool = True) -> str | None:
    """Why this machine cannot run a bed (``None`` when it can): not Linux, not root,
    a missing command, or namespaces / NFQUEUE not permitted."""
    if sys.platform != "linux":
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "network namespaces need root (run as root, as CI does)"
    needed = ["ip"] + (["iptables"] if faults else [])
    missing = [tool for tool in needed if shutil.which(tool) is None]
    if missing:
        return f"{', '.join(missing)} not installed (apt-get install iproute2 iptables)"
    probe = f"{PREFIX}-{os.getpid()}xprobe-{next(_beds)}"
    try:
        _run(["ip", "netns", "add", probe])
        try:
            _run(["ip", "-n", probe, "link", "add", "v0", "type", "veth", "peer", "name", "v1"])
            if faults:
                _run(_in(probe, "iptables", "-w", "-A", "OUTPUT", "-o", "v0", *_queue(0)))
        finally:
            _run(["ip", "netns", "delete", probe], check=False)
    except BedError as error:
        return f"network namespaces are not permitted here: {error}"
    return None


class Bed:
    """Namespaces for a base station, the robots and extra hosts, on one bridge.

    Args:
        robots: Robot ids; each gets a host of that name.
        extra: Further hosts (e.g. ``intruder``), after the robots on the subnet.

    Use as a context manager (or call :meth:`create` and :meth:`destroy`).
    """

    def __init__(self, robots: Sequence[str], extra: Sequence[str] = ()) -> None:
        names = [BASE, *robots, *extra]
        if len(set(names)) != len(names):
            raise BedError(f"host names must be unique, got {names}")
        if len(robots) + len(extra) > 200:
            raise BedError("at most 200 robot and extra hosts fit the bed's /24")
        self.tag = f"{PREFIX}-{os.getpid()}x{next(_beds)}"
        self.switch = f"{self.tag}-{SWITCH}"
        self.robots = tuple(robots)
        self.hosts: dict[str, Host] = {}
        for index, name in enumerate(names):
            octet = BASE_OCTET if name == BASE else FIRST_ROBOT_OCTET + index - 1
            self.hosts[name] = Host(name, f"{self.tag}-{name}", f"{SUBNET}.{octet}", f"p{index}")
        self._processes: list[subprocess.Popen[Any]] = []
        self._emulator: subprocess.Popen[str] | None = None
        self._emulator_lock = threading.Lock()
        self._shaped: dict[str, tuple[LinkFaults, LinkFaults]] = {}
        self._created = False

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Bed:
        self.create()
        return self

    def __exit__(self, *_: object) -> None:
        self.destroy()

    def create(self) -> None:
        """Build the namespaces, links and bridge (leftovers of crashed beds first)."""
        remove_leftovers()
        self._created = True
        try:
            self._add_namespace(self.switch)
            _run(["ip", "-n", self.switch, "link", "add", BRIDGE, "type", "bridge"])
            _run(["ip", "-n", self.switch, "link", "set", BRIDGE, "up"])
            for host in self.hosts.values():
                self._add_namespace(host.netns)
                peer = ["peer", "name", "eth0", "netns", host.netns]
                _run(["ip", "-n", self.switch, "link", "add", host.port, "type", "veth", *peer])
                _run(["ip", "-n", self.switch, "link", "set", host.port, "master", BRIDGE])
                _run(["ip", "-n", self.switch, "link", "set", host.port, "up"])
                _run(["ip", "-n", host.netns, "addr", "add", f"{host.address}/24", "dev", "eth0"])
                _run(["ip", "-n", host.netns, "link", "set", "eth0", "up"])
        except BaseException:
            self.destroy()
            raise

    def _add_namespace(self, netns: str) -> None:
        _run(["ip", "netns", "add", netns])
        _run(["ip", "-n", netns, "link", "set", "lo", "up"])

    def destroy(self) -> None:
        """Stop every process started here (by PID), the link emulator, and delete every
        namespace of this bed (the links and the bridge go with them). Safe to call
        more than once and after a failed :meth:`create`."""
        try:
            self.stop_all()
        finally:
            self._stop_emulator()
            for netns in _namespaces():
                if netns.startswith(self.tag + "-"):
                    _kill_namespace(netns)
            self._created = False

    # ------------------------------------------------------------------ hosts
    def host(self, name: str) -> Host:
        try:
            return self.hosts[name]
        except KeyError:
            raise BedError(f"no host {name!r} in the bed ({', '.join(self.hosts)})") from None

    @property
    def base(self) -> Host:
        return self.hosts[BASE]

    def argv(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside ``host``'s namespace."""
        return ["ip", "netns", "exec", self.host(host).netns, *argv]

    def run(
        self, host: str, argv: Sequence[str], timeout_s: float = 60
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` in ``host`` to its end (output captured)."""
        return subprocess.run(
            self.argv(host, argv), capture_output=True, text=True, timeout=timeout_s, check=False
        )

    def start(
        self,
        host: str,
        argv: Sequence[str],
        log: Path | None = None,
        *,
        stdout: int | IO[Any] | None = None,
        env: dict[str, str] | None = None,
    ) -> subprocess.Popen[Any]:
        """Start ``argv`` in ``host`` (output to ``log``, appended); :meth:`destroy`
        stops it if it is still running."""
        handle = None if log is None else log.open("ab")
        try:
            process = subprocess.Popen(
                self.argv(host, argv),
                stdout=handle if handle is not None else stdout,
                stderr=subprocess.STDOUT if handle is not None else None,
                stdin=subprocess.DEVNULL,
                env=env,
            )
        finally:
            if handle is not None:
                handle.close()
        self._processes.append(process)
        return process

    @staticmethod
    def stop(process: subprocess.Popen[Any], grace_s: float = STOP_GRACE_S) -> int:
        """SIGTERM, then SIGKILL after ``grace_s``; the exit status."""
        if process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    process.kill()
                process.wait()
        return int(process.returncode)

    def stop_all(self) -> None:
        """Stop every process :meth:`start` started (SIGTERM all, then SIGKILL)."""
        running = [p for p in self._processes if p.poll() is None]
        for process in running:
            with contextlib.suppress(ProcessLookupError):
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for process in running:
            try:
                process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    process.kill()
                process.wait()
        self._processes = [p for p in self._processes if p.poll() is None]

    @property
    def pids(self) -> list[int]:
        """Every process :meth:`start` started (running or not)."""
        return [p.pid for p in self._processes]

    # ------------------------------------------------------------------ faults
    def link_down(self, host: str) -> None:
        """Take ``host``'s switch port down: its link loses carrier."""
        _run(["ip", "-n", self.switch, "link", "set", self.host(host).port, "down"])

    def link_up(self, host: str) -> None:
        """Bring ``host``'s switch port back."""
        _run(["ip", "-n", self.switch, "link", "set", self.host(host).port, "up"])

    def shape(self, host: str, up: LinkFaults, down: LinkFaults | None = None) -> None:
        """Loss, delay, jitter and reordering on ``host``'s link: ``up`` for what it
        sends, ``down`` for what it receives (default: the same as ``up``). An inactive
        :class:`LinkFaults` in both directions removes the shaping."""
        down = up if down is None else down
        netns = self.host(host).netns
        if not (up.active or down.active):
            if host in self._shaped:
                self._iptables(netns, "-D")
                self._control({"op": "shape", "netns": netns, "up": {}, "down": {}}, "shaped")
                del self._shaped[host]
            return
        if host not in self._shaped:
            self._control({"op": "attach", "netns": netns}, "attached")
        self._control(
            {"op": "shape", "netns": netns, "up": asdict(up), "down": asdict(down)}, "shaped"
        )
        if host not in self._shaped:
            self._iptables(netns, "-A")
        self._shaped[host] = (up, down)

    def link_stats(self) -> dict[str, dict[str, dict[str, int]]]:
        """Per shaped host: ``up``/``down`` packet counters (offered, dropped, delayed,
        reordered)."""
        if self._emulator is None:
            return {}
        answer = self._control({"op": "stats"}, "stats")
        by_netns = json.loads(answer.split(" ", 1)[1])
        names = {h.netns: h.name for h in self.hosts.values()}
        return {names.get(k, k): v for k, v in by_netns.items()}

    def _iptables(self, netns: str, action: str) -> None:
        for chain, direction, queue in (("OUTPUT", "-o", 0), ("INPUT", "-i", 1)):
            _run(_in(netns, "iptables", "-w", action, chain, direction, "eth0", *_queue(queue)))

    def _control(self, request: dict[str, Any], expect: str) -> str:
        with self._emulator_lock:
            if self._emulator is None or self._emulator.poll() is not None:
                self._emulator = subprocess.Popen(
                    [sys.executable, "-m", "cbfswarm.experiments.linkem"],
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    text=True,
                    bufsize=1,
                )
            emulator = self._emulator
            assert emulator.stdin is not None and emulator.stdout is not None
            emulator.stdin.write(json.dumps(request) + "\n")
            emulator.stdin.flush()
            answer = emulator.stdout.readline().strip()
        if not answer.startswith(expect):
            raise BedError(f"link emulator, {request['op']}: {answer or 'no answer (it exited)'}")
        return answer

    def _stop_emulator(self) -> None:
        with self._emulator_lock:
            emulator, self._emulator = self._emulator, None
        self._shaped.clear()
        if emulator is None:
            return
        with contextlib.suppress(OSError):
            assert emulator.stdin is not None
            emulator.stdin.close()
        try:
            emulator.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            emulator.kill()
            emulator.wait()
        if emulator.stdout is not None:
            emulator.stdout.close()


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
        (they brake and write their reports) and the router, and collect the results."""
        assert self.launcher is not None
        try:
            returncode = self.launcher.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            Bed.stop(self.launcher)
            raise BedError(f"the run did not end within {timeout_s:g} s") from None
        wall_s = time.monotonic() - self._started_s
        links = self.bed.link_stats()
        codes = {robot: Bed.stop(process) for robot, process in self.agents.items()}
        if self.router is not None:
            Bed.stop(self.router)
        metrics_path = self.out / "metrics.json"
        metrics = (
            json.loads(metrics_path.read_text())
            if returncode == 0 and metrics_path.exists()
            else None
        )
        reports = {}
        for robot in self.agents:
            with contextlib.suppress(OSError, ValueError):
                reports[robot] = json.loads((self.out / "agents" / f"{robot}.json").read_text())
        return RehearsalResult(
            returncode,
            metrics,
            reports,
            codes,
            links,
            wall_s,
            _tail(self.logs / "launcher.log", 2000),
        )


def _tail(path: Path, chars: int = 600) -> str:
    try:
        return path.read_text(errors="replace")[-chars:].strip()
    except OSError:
        return ""


@contextlib.contextmanager
def bed(robots: Sequence[str], extra: Sequence[str] = ()) -> Iterator[Bed]:
    """A :class:`Bed`, destroyed afterwards whatever happens."""
    with Bed(robots, extra) as created:
        yield created
