"""Running ``cbfswarm launch`` from tests, and making sure nothing it started survives."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from cbfswarm import wire
from cbfswarm.wire.session import open_session
from tests.support.waiting import wait_until

DS = 0.17
CLI = [sys.executable, "-m", "cbfswarm"]


def launch_argv(out: Path, *flags: str) -> list[str]:
    """``cbfswarm launch`` writing to ``out``, quiet, with extra flags."""
    return [*CLI, "launch", "--out", str(out), "--quiet", *flags]


def launch(out: Path, *flags: str, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
    """Run a launch to its end (no GIF). On ``timeout_s`` the launcher is stopped as
    Ctrl-C would (it stops its children), then whatever is left is killed, and
    ``subprocess.TimeoutExpired`` is raised: no process outlives the test."""
    argv = launch_argv(out, "--no-gif", *flags)
    with subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    ) as launcher:
        try:
            stdout, stderr = launcher.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            launcher.send_signal(signal.SIGINT)
            try:
                launcher.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                launcher.kill()
                launcher.communicate()
            kill_everything(out)
            raise
    return subprocess.CompletedProcess(argv, launcher.returncode, stdout, stderr)


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as stat:
            return stat.read().split()[2] != "Z"
    except OSError:
        return False


def kill_everything(out: Path) -> None:
    """Last resort after a failed test: SIGKILL every process the launcher started
    (a SIGKILLed launcher cannot stop its children; a stopped one needs SIGCONT first)."""
    try:
        pids = json.loads((out / "processes.json").read_text())["all"]
    except (OSError, ValueError, KeyError):
        return
    for pid in pids:
        for signum in (signal.SIGCONT, signal.SIGKILL):
            try:
                os.kill(pid, signum)
            except ProcessLookupError:
                break


def processes_running(*words: str) -> list[int]:
    """PIDs of running processes whose command line has every one of ``words`` as an
    argument (finds children nobody recorded, e.g. by a unique ``--swarm`` id)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as cmdline:
                argv = cmdline.read().decode(errors="replace").split("\0")
        except OSError:
            continue
        if all(word in argv for word in words) and alive(int(entry)):
            found.append(int(entry))
    return found


def assert_all_stopped(out: Path) -> None:
    """Every process the launcher ever started (restarted agents included) is gone."""
    pids = json.loads((out / "processes.json").read_text())["all"]
    still = [pid for pid in pids if alive(pid)]
    assert not still, f"processes outlived the launcher: {still}"


def endpoint_of(launcher: subprocess.Popen[str], timeout_s: float = 60.0) -> str:
    """The Zenoh endpoint a running launcher printed on its first line."""
    assert launcher.stdout is not None
    line = launcher.stdout.readline()
    marker = "attach with --connect "
    assert marker in line, f"no endpoint line from the launcher: {line!r}"
    return line.split(marker, 1)[1].split(")", 1)[0].strip()


@contextmanager
def running_swarm(
    out: Path, agents: int, *flags: str, plots: bool = False
) -> Iterator[tuple[subprocess.Popen[str], dict[str, int]]]:
    """A realtime launcher in the background, once every agent is up and moving (each
    has reported a status with a goal); the launcher and everything it started are
    killed afterwards if the test left them running. ``plots``: let it draw its plots
    (no GIF) when it writes its outputs."""
    argv = launch_argv(
        out,
        *(("--no-gif",) if plots else ("--no-plots",)),
        "--agents",
        str(agents),
        "--clock",
        "realtime",
        "--max-steps",
        "100000",
        *flags,
    )
    launcher = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        endpoint = endpoint_of(launcher)
        moving: set[str] = set()
        session = open_session(listen=[], connect=[endpoint])
        try:

            def on_status(sample: object) -> None:
                status = wire.AgentStatus.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
                if status.goal_x_m is not None and status.filter_status != "idle":
                    moving.add(status.robot)

            subscriber = session.declare_subscriber(wire.status_key("swarm", "*"), on_status)
            wait_until(lambda: len(moving) >= agents, timeout_s=120, what="every agent moving")
            subscriber.undeclare()
        finally:
            session.close()
        processes = out / "processes.json"
        wait_until(processes.exists, timeout_s=10, what="processes.json")
        yield launcher, json.loads(processes.read_text())["current"]
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
            kill_everything(out)


def one_line_error(err: str, command: str) -> str:
    """The single error line a command printed (and no traceback)."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines, "no error printed"
    assert lines[-1].startswith(f"cbfswarm {command}: error: "), err
    return lines[-1]


def endpoint_of_running(out: Path) -> str:
    """The endpoint of the launcher started by ``running_swarm`` (its stdout is read
    there); taken from its processes' command lines."""
    processes = json.loads((out / "processes.json").read_text())["current"]
    argv = Path(f"/proc/{processes['simulator']}/cmdline").read_bytes().split(b"\0")
    return argv[argv.index(b"--connect") + 1].decode()
