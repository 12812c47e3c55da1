"""Clean shutdown: SIGINT / SIGTERM on every kind of process, started as real subprocesses.

Each process connects to this test's Zenoh session on loopback. A signalled agent must
brake (its last wheel command is zero) and exit 0; a signalled simulator must stop and
still write its outputs; a signalled coordinator must exit at once with a clear status;
a signalled launcher must stop every child. No process outlives its test: each is
killed by PID in a ``finally``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from cbfswarm import wire
from cbfswarm.sim.scenarios import head_on
from cbfswarm.wire.session import free_tcp_port, open_session
from tests.support.agents import FakeAgents
from tests.support.launching import (
    CLI,
    alive,
    assert_all_stopped,
    endpoint_of_running,
    running_swarm,
)
from tests.support.waiting import wait_until
from tests.support.zenoh import Inbox

SIGNALS = [signal.SIGINT, signal.SIGTERM]
EXIT_TIMEOUT_S = 20.0


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    """This test's session; children connect to its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(listen=[endpoint])
    try:
        yield session, endpoint
    finally:
        session.close()


@contextmanager
def child(argv: list[str], log: Path) -> Iterator[subprocess.Popen[bytes]]:
    """A subprocess writing to ``log``; killed by PID afterwards if still running."""
    with log.open("wb") as out:
        process = subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(10)
        assert not alive(process.pid)


def stop_with(process: subprocess.Popen[bytes], signum: signal.Signals, log: Path) -> str:
    """Send ``signum``; the process must exit in time. Returns its output."""
    process.send_signal(signum)
    try:
        process.wait(EXIT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"still running {EXIT_TIMEOUT_S} s after {signum.name}") from None
    assert not alive(process.pid)
    output = log.read_text(errors="replace")
    assert "Traceback" not in output, output
    return output


# --------------------------------------------------------------------------------------
# Agent: brakes, then exits
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("signum", SIGNALS, ids=lambda s: s.name)
def test_signalled_agent_brakes_and_exits(
    hub: tuple[zenoh.Session, str],
    tmp_path: Path,
    signum: signal.Signals,
    make_pose: Callable[..., wire.Pose],
) -> None:
    session, endpoint = hub
    swarm = f"sd{signum.value}"
    wheels = Inbox(wire.WheelCommand.decode)
    acks = Inbox(wire.GoalAck.decode)
    statuses = Inbox(wire.AgentStatus.decode)
    subs = [
        session.declare_subscriber(wire.wheels_key(swarm, "r0"), wheels),
        session.declare_subscriber(wire.goal_ack_key(swarm, "r0"), acks),
        session.declare_subscriber(wire.status_key(swarm, "r0"), statuses),
    ]
    log = tmp_path / "agent.log"
    argv = [*CLI, "agent", "--id", "r0", "--swarm", swarm, "--connect", endpoint]
    try:
        with child([*argv, "--clock", "lockstep"], log) as agent:
            statuses.wait_for(lambda s: True, timeout_s=60)  # up and connected
            goal = wire.Goal("r0", 1.0, 0.0, None, 1.0, "test").encode()

            def acknowledged() -> bool:
                session.put(wire.goal_key(swarm, "r0"), goal)
                time.sleep(0.1)
                return bool(acks.items)

            wait_until(acknowledged, 10, "goal acknowledged")
            # Drive: answer ticks until a (non-zero) command comes back.
            k = 0

            def driving() -> bool:
                nonlocal k
                k += 1
                stamp = time.time()
                tick = wire.SimTick(k, 0.0, stamp, (make_pose("r0", 0.0, 0.0, k, stamp),))
                session.put(wire.sim_tick_key(swarm), tick.encode())
                time.sleep(0.1)
                return any(c.tick is not None and c.vx_mps != 0.0 for c in wheels.items)

            wait_until(driving, 10, "a driving command")
            assert wheels.items[-1].vx_mps != 0.0
            output = stop_with(agent, signum, log)
            assert agent.returncode == 0, output
        # The brake is the last command it sent.
        wheels.wait_for(lambda c: c.tick is None and c.vx_mps == 0.0, timeout_s=5)
        last = wheels.items[-1]
        assert (last.left, last.right, last.v_mps, last.omega_radps) == (0.0, 0.0, 0.0, 0.0)
        assert (last.vx_mps, last.vy_mps, last.tick) == (0.0, 0.0, None)
    finally:
        for sub in subs:
            sub.undeclare()


# --------------------------------------------------------------------------------------
# Simulator: stops the world, still writes its outputs
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("signum", SIGNALS, ids=lambda s: s.name)
def test_signalled_simulator_stops_and_writes_its_outputs(
    hub: tuple[zenoh.Session, str], tmp_path: Path, signum: signal.Signals
) -> None:
    session, endpoint = hub
    swarm = f"ss{signum.value}"
    ticks = Inbox(wire.SimTick.decode)
    sub = session.declare_subscriber(wire.sim_tick_key(swarm), ticks)
    # What the simulator waits for before tick 0 (a token and a status with a goal from
    # each robot of `head_on`); commands are not needed, the robots brake.
    agents = FakeAgents(session, head_on(2.0), lambda tick: {}, realtime=True, swarm=swarm)
    out = tmp_path / "sim"
    log = tmp_path / "simulator.log"
    argv = [*CLI, "simulator", "--swarm", swarm, "--connect", endpoint, "--clock", "realtime"]
    argv += ["--scenario", "head_on", "--max-steps", "100000", "--out", str(out)]
    try:
        with child(argv, log) as simulator:
            ticks.wait_for(lambda t: t.tick >= 3, timeout_s=60)  # running
            output = stop_with(simulator, signum, log)
            assert simulator.returncode == 0, output
            assert "ticks (stopped)" in output, output
        report = json.loads((out / "sim_report.json").read_text())
        assert report["end_reason"] == "stopped" and report["ticks"] >= 3
        assert (out / "trajectory.npz").stat().st_size > 0
    finally:
        agents.close()
        sub.undeclare()


# --------------------------------------------------------------------------------------
# Coordinator: exits at once
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("filter_name", ["local", "central"])
@pytest.mark.parametrize("signum", SIGNALS, ids=lambda s: s.name)
def test_signalled_coordinator_exits(
    hub: tuple[zenoh.Session, str], tmp_path: Path, signum: signal.Signals, filter_name: str
) -> None:
    session, endpoint = hub
    swarm = f"sc{signum.value}{filter_name}"
    goals = Inbox(wire.Goal.decode)
    sub = session.declare_subscriber(wire.goal_key(swarm, "*"), goals)
    log = tmp_path / "coordinator.log"
    argv = [*CLI, "coordinator", "--swarm", swarm, "--connect", endpoint, "--clock", "realtime"]
    argv += ["--scenario", "head_on", "--filter", filter_name]
    try:
        with child(argv, log) as coordinator:
            goals.wait_for(lambda g: True, timeout_s=60)  # issuing goals: running
            output = stop_with(coordinator, signum, log)
            # Interrupted before the robots arrived: not a success, and it says so.
            expected = (0,) if filter_name == "central" else (130,)
            assert coordinator.returncode in expected, output
    finally:
        sub.undeclare()


# --------------------------------------------------------------------------------------
# Started with SIGINT ignored (`cbfswarm ... &` from a script): SIGINT still stops it
# --------------------------------------------------------------------------------------

SIGINT_IGNORED = ["sh", "-c", 'trap "" INT; exec "$@"', "sh"]
"""Prefix that runs a command with SIGINT ignored, as a script's ``cmd &`` does (ignored
stays ignored across exec). Not ``preexec_fn``: it runs Python between fork and exec,
which can deadlock with the Zenoh threads of this process."""


def ignores_sigint(pid: int) -> bool:
    """Whether the process ignores SIGINT (its SigIgn mask in /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigIgn:"):
            return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))
    raise AssertionError(f"no SigIgn line for {pid}")


def test_a_process_started_with_sigint_ignored_would_not_stop(tmp_path: Path) -> None:
    """The control: a Python process that does not restore SIGINT keeps running."""
    code = "import time; print('up', flush=True); time.sleep(120)"
    log = tmp_path / "plain.log"
    with child([*SIGINT_IGNORED, sys.executable, "-c", code], log) as plain:
        wait_until(lambda: "up" in log.read_text(), 60, "the plain process up")
        assert ignores_sigint(plain.pid)
        plain.send_signal(signal.SIGINT)
        with pytest.raises(subprocess.TimeoutExpired):
            plain.wait(1.0)  # a window for an exit that must not come


def test_cli_started_with_sigint_ignored_still_stops_on_sigint(
    hub: tuple[zenoh.Session, str], tmp_path: Path
) -> None:
    """``cbfswarm.cli.main`` restores SIGINT's default: the coordinator (which relies on
    KeyboardInterrupt) stops on SIGINT exactly as when started normally."""
    session, endpoint = hub
    swarm = "sigign"
    goals = Inbox(wire.Goal.decode)
    sub = session.declare_subscriber(wire.goal_key(swarm, "*"), goals)
    log = tmp_path / "coordinator.log"
    argv = [*CLI, "coordinator", "--swarm", swarm, "--connect", endpoint, "--clock", "realtime"]
    argv += ["--scenario", "head_on", "--filter", "local"]
    try:
        with child([*SIGINT_IGNORED, *argv], log) as coordinator:
            goals.wait_for(lambda g: True, timeout_s=60)  # issuing goals: running
            assert not ignores_sigint(coordinator.pid)  # main() restored it
            output = stop_with(coordinator, signal.SIGINT, log)
            assert coordinator.returncode == 130, output
    finally:
        sub.undeclare()


# --------------------------------------------------------------------------------------
# Launcher: SIGTERM stops every child, like Ctrl-C
# --------------------------------------------------------------------------------------


def test_sigterm_on_the_launcher_stops_everything(tmp_path: Path) -> None:
    out = tmp_path / "terminate"
    pids: dict[str, int] = {}
    try:
        with running_swarm(out, agents=2, plots=True) as (launcher, pids):
            # The agents move before tick 0 (startup poses): wait for ticks to be stepped.
            ticked = threading.Event()
            session = open_session(listen=[], connect=[endpoint_of_running(out)])
            try:
                subscriber = session.declare_subscriber(
                    wire.sim_tick_key("swarm"),
                    lambda sample: (
                        ticked.set()
                        if wire.SimTick.decode(sample.payload.to_bytes()).tick >= 10
                        else None
                    ),
                )
                assert ticked.wait(60), "no simulator tick 10"
                subscriber.undeclare()
            finally:
                session.close()
            launcher.send_signal(signal.SIGTERM)
            _, stderr = launcher.communicate(timeout=60)
        assert launcher.returncode == 143, stderr
        assert "terminated; outputs so far written to" in stderr, stderr
        assert "every process stopped" in stderr, stderr
        assert_all_stopped(out)
        assert len(pids) == 4
        # Issue 22: a run stopped by SIGTERM still writes its outputs, marked as such.
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["stopped"] == "terminated"
        assert metrics["steps"] > 0 and metrics["simulator"]["end_reason"] == "stopped"
        for name in ("trajectory.npz", "trajectories.png", "min_distance.png"):
            assert (out / name).stat().st_size > 0, name
    finally:
        for pid in pids.values():  # orphans of a launcher that did not stop them
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
