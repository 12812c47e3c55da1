"""Live goals, --timeout, --hold and the protocol doc's example client against real
launches (every process real, on loopback)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from cbfswarm import wire
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.wire.session import open_session
from tests.support.launching import (
    CLI,
    assert_all_stopped,
    endpoint_of,
    kill_everything,
    launch_argv,
)
from tests.support.waiting import wait_until

pytestmark = pytest.mark.realtime_swarm  # realtime launches, goto and client timeouts

ROOT = Path(__file__).resolve().parents[2]
CLIENT = ROOT / "docs" / "examples" / "client.py"


class Lines:
    """The launcher's stdout, read on a thread (after the endpoint line)."""

    def __init__(self, launcher: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(launcher,), daemon=True)
        self._thread.start()

    def _read(self, launcher: subprocess.Popen[str]) -> None:
        assert launcher.stdout is not None
        for line in launcher.stdout:
            self.lines.append(line)

    def has(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))


@contextmanager
def launched(out: Path, *flags: str) -> Iterator[tuple[subprocess.Popen[str], str, Lines]]:
    """A realtime launch of 4 agents in the background: (launcher, endpoint, stdout)."""
    argv = launch_argv(out, "--no-plots", "--no-gif", "--agents", "4", "--clock", "realtime")
    launcher = subprocess.Popen(
        [*argv, *flags], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        endpoint = endpoint_of(launcher)
        yield launcher, endpoint, Lines(launcher)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
            kill_everything(out)


def other_acks(endpoint: str, stop: threading.Event) -> None:
    """Rejections of another issuer's goals on r1's goal_ack key, 20 a second."""
    session = open_session(connect=[endpoint])
    try:
        while not stop.wait(0.05):
            ack = wire.GoalAck("r1", False, "not yours", time.time(), "coordinator", 1.0)
            session.put(wire.goal_ack_key("swarm", "r1"), ack.encode())
    finally:
        session.close()


def goto(endpoint: str, *argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CLI, "goto", *argv, "--connect", endpoint],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_live_goals_last_for_the_run_and_the_launch_ends_at_them(tmp_path: Path) -> None:
    # Issue 15: a goto sent right after the endpoint line was replaced by the scenario's
    # goal; a later one stuck but the launch then waited for the scenario's goals (to
    # --max-steps, "all goals reached False"), trajectory.npz kept the old goals; goto
    # r99 blamed the endpoint; the 100 m goto arena let a 50 m goal through.
    # A 2 m circle (not the default 1 m): r0 and r3 cross 4 m, so they are still on their
    # way while this test's goto processes start and r2 reaches its live goal; with 2 m
    # less to go, a loaded machine let the launch end at the last goal before `later`
    # could be sent, or before `nobody` and `far` were answered.
    out = tmp_path / "live"
    with launched(out, "--max-steps", "4000", "--radius", "2") as (launcher, endpoint, lines):
        early = goto(endpoint, "r1", "0.3", "0.3", "--timeout", "60", "--wait")
        assert early.returncode == 0, early.stderr
        assert "r1 accepted goal (0.30, 0.30)" in early.stdout
        assert "r1 reached (0.30, 0.30)" in early.stdout
        wait_until(lambda: lines.has("ready"), 60, "the ready line")
        later = goto(endpoint, "r2", "-0.3", "-0.3", "--timeout", "30", "--wait")
        assert later.returncode == 0, later.stderr
        nobody = goto(endpoint, "r99", "0.3", "0.3", "--timeout", "3")
        assert nobody.returncode == 2
        assert "no robot 'r99' in swarm 'swarm': its robots are r0, r1, r2, r3" in nobody.stderr
        far = goto(endpoint, "r0", "50", "0", "--timeout", "30")
        assert far.returncode == 1
        assert "outside the arena (+/-4" in far.stderr  # twice the circle's extent
        launcher.wait(timeout=300)
        assert launcher.returncode == 0, launcher.stderr.read() if launcher.stderr else ""
    assert_all_stopped(out)
    report = json.loads((out / "sim_report.json").read_text())
    assert report["end_reason"] == "reached" and report["goal_changes"] == 2
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["reached_all"] is True and metrics["agents_at_goal"] == 4
    trajectory = Trajectory.load(out / "trajectory.npz")
    np.testing.assert_allclose(trajectory.goals[1], (0.3, 0.3))
    np.testing.assert_allclose(trajectory.goals[2], (-0.3, -0.3))
    changed = {(c.robot_index, c.x_m, c.y_m) for c in trajectory.goal_changes}
    assert changed == {(1, 0.3, 0.3), (2, -0.3, -0.3)}
    assert trajectory.start_goals is not None
    assert np.linalg.norm(trajectory.positions[-1, 1] - (0.3, 0.3)) <= 0.05
    assert trajectory.steps < 4000


def test_a_timeout_stops_the_launch_with_its_outputs(tmp_path: Path) -> None:
    # Issue 15: with --timeout the launch exited 1 and wrote no metrics or plots.
    out = tmp_path / "timeout"
    argv = launch_argv(
        out, "--no-gif", "--agents", "4", "--radius", "3", "--clock", "realtime", "--timeout", "25"
    )
    finished = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert finished.returncode == 1
    assert "timed out after 25.0 s; outputs so far written to" in finished.stderr
    assert_all_stopped(out)
    for name in ("metrics.json", "trajectory.npz", "trajectories.png", "min_distance.png"):
        assert (out / name).exists(), name
    assert json.loads((out / "sim_report.json").read_text())["end_reason"] == "stopped"
    assert json.loads((out / "metrics.json").read_text())["reached_all"] is False


def test_the_documented_client_works_against_a_held_launch(tmp_path: Path) -> None:
    # Issue 15: the doc's example defaulted to the wrong swarm, sent its goal before the
    # agents were up and took the coordinator's ack for its own. This is the script the
    # doc shows (tests/wire/test_protocol_doc.py), run as a user would.
    out = tmp_path / "held"
    with launched(out, "--hold") as (launcher, endpoint, lines):
        # Meanwhile someone else's answers travel on r1's goal_ack key: rejections for
        # the coordinator. The client must take only its own.
        stop = threading.Event()
        others = threading.Thread(target=other_acks, args=(endpoint, stop), daemon=True)
        others.start()
        argv = [sys.executable, str(CLIENT), "--connect", endpoint, "--robot", "r1"]
        try:
            client = subprocess.run(
                [*argv, "--goal", "0.3", "0.3", "--timeout", "120"],
                capture_output=True,
                text=True,
                timeout=600,
                env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},  # no cbfswarm
            )
        finally:
            stop.set()
            others.join(10.0)
        assert client.returncode == 0, client.stdout + client.stderr
        said = client.stdout.splitlines()
        assert said[0] == "swarm 'swarm' is ready"
        assert {line.split()[1] for line in said if line.startswith("pose")} >= {"r1"}
        assert "sent goal (0.30, 0.30) to r1 as 'client'" in said
        assert "r1 accepted the goal" in said
        assert said[-1].startswith("r1 arrived at (")
        # Held: every robot is at its goal and the swarm still runs, until stopped.
        wait_until(
            lambda: launcher.poll() is None and (out / "processes.json").exists(), 10, "held"
        )
        launcher.send_signal(signal.SIGTERM)
        launcher.wait(timeout=120)
        assert launcher.returncode == 0
        assert launcher.stderr is not None
        assert "held swarm stopped; outputs written to" in launcher.stderr.read()
        assert lines.has("ready")
    assert_all_stopped(out)
    report = json.loads((out / "sim_report.json").read_text())
    assert report["end_reason"] == "stopped" and report["goal_changes"] == 1
    trajectory = Trajectory.load(out / "trajectory.npz")
    assert [(c.robot_index, c.x_m, c.y_m) for c in trajectory.goal_changes] == [(1, 0.3, 0.3)]
