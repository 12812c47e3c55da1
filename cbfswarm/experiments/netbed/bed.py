"""The bed itself: one network namespace per host, veth links to a bridge in a switch
namespace, link faults (down/up, and loss/delay/jitter/reordering through
:mod:`.linkem`), processes started inside hosts and stopped by PID, and the removal of
everything, leftovers of crashed beds included."""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

from cbfswarm.errors import CbfSwarmError
from cbfswarm.experiments.netbed.linkem import LinkFaults

__all__ = [
    "BASE",
    "PREFIX",
    "SUBNET",
    "Bed",
    "BedError",
    "Host",
    "bed_unavailable",
    "remove_leftovers",
]

PREFIX = "cbfbed"
"""Every namespace of a bed is named ``PREFIX-<pid>x<n>-<host>``."""
SUBNET = "198.51.100"
"""The bed's /24 (inside its namespaces only)."""
BASE = "base"
"""Name of the base-station host."""
BASE_OCTET = 10
FIRST_ROBOT_OCTET = 21
SWITCH = "sw"
BRIDGE = "br0"
STOP_GRACE_S = 5.0
LINKEM = [
    sys.executable,
    "-c",
    "import sys; from cbfswarm.experiments.netbed.linkem import main; sys.exit(main())",
]

_beds = itertools.count()
_HOST_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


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


def _run(argv: Sequence[str], *, check: bool = True) -> str:
    """Run a setup command; BedError with its stderr when it fails."""
    done = subprocess.run(list(argv), capture_output=True, text=True, timeout=30, check=False)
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
    except PermissionError:  # someone else's process: alive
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
        bad = [n for n in names if not _HOST_NAME.fullmatch(n) or n == SWITCH]
        if bad:
            raise BedError(
                f"host names must match [A-Za-z0-9_-]{{1,64}} and not be {SWITCH!r}: {bad}"
            )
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
        self, host: str, argv: Sequence[str], timeout_s: float = 60, cwd: Path | None = None
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` in ``host`` to its end (output captured; killed after
        ``timeout_s``)."""
        return subprocess.run(
            self.argv(host, argv),
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
            cwd=cwd,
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

    @staticmethod
    def stop_many(processes: Sequence[subprocess.Popen[Any]]) -> list[int]:
        """:meth:`stop` for several at once (SIGTERM all, then SIGKILL whoever is left
        after the grace); their exit statuses."""
        for process in processes:
            if process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for process in processes:
            try:
                process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    process.kill()
                process.wait()
        return [int(process.returncode) for process in processes]

    def stop_all(self) -> None:
        """Stop every process :meth:`start` started (SIGTERM all, then SIGKILL)."""
        self.stop_many([p for p in self._processes if p.poll() is None])
        self._processes = [p for p in self._processes if p.poll() is None]

    def processes_inside(self) -> dict[str, list[int]]:
        """Host -> the PIDs running in its namespace (hosts with none left out)."""
        found = {}
        for host in self.hosts.values():
            out = _run(["ip", "netns", "pids", host.netns], check=False)
            pids = [int(token) for token in out.split() if token.isdigit()]
            if pids:
                found[host.name] = pids
        return found

    def netns_of(self, pid: int) -> str | None:
        """The host whose namespace process ``pid`` runs in (``None``: none of the bed's)."""
        try:
            inode = os.stat(f"/proc/{pid}/ns/net").st_ino
        except OSError:
            return None
        for host in self.hosts.values():
            with contextlib.suppress(OSError):
                if os.stat(f"/run/netns/{host.netns}").st_ino == inode:
                    return host.name
        return None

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
                    LINKEM,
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
