"""Faults injected into real multi-process swarms: lossy links, dead and frozen agents."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from cbfswarm import wire
from cbfswarm.wire.session import open_session
from tests.support.launching import DS, assert_all_stopped, kill_everything, launch, launch_argv

pytestmark = pytest.mark.realtime_swarm  # 16, 8 and 6 agents on the wall clock


def test_a_lossy_late_link_keeps_the_swarm_safe_and_it_still_finishes(tmp_path: Path) -> None:
    """Issue 5: circle swap of 16 agents, 20 % of messages lost and every one 100 ms
    late, both ways (poses and frames from the simulator, wheel commands from agents)."""
    out = tmp_path / "lossy"
    done = launch(
        out,
        "--agents",
        "16",
        "--clock",
        "realtime",
        "--no-plots",
        "--drop",
        "0.2",
        "--delay-ms",
        "100",
        "--fault-seed",
        "1",
        "--max-steps",
        "20000",
        timeout_s=600,
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    metrics = json.loads((out / "metrics.json").read_text())
    faults = metrics["simulator"]["faults"]
    assert faults["dropped"] > 0.1 * faults["offered"] and faults["delayed"] > 0
    # Single integrators: no mapper tolerance needed, Ds itself must hold.
    assert metrics["collision_steps"] == 0
    assert metrics["min_pair_distance_m"] >= DS - 1e-9
    assert metrics["reached_all"]


def test_per_robot_poses_with_jitter_keep_unicycles_apart(tmp_path: Path) -> None:
    """Issue 5, the mocap-like variant: one message per robot (a robot's pose can be
    lost while its neighbours' arrive), 20 % loss, 100 ms delay plus up to 30 ms jitter
    (messages overtake each other), unicycle robots through Algorithm 1, their executed
    motion certified: Ds holds for them as for single integrators."""
    out = tmp_path / "jitter"
    done = launch(
        out,
        "--agents",
        "8",
        "--clock",
        "realtime",
        "--pose-source",
        "poses",
        "--dynamics",
        "unicycle",
        "--no-plots",
        "--drop",
        "0.2",
        "--delay-ms",
        "100",
        "--jitter-ms",
        "30",
        "--fault-seed",
        "2",
        "--max-steps",
        "20000",
        timeout_s=600,
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    metrics = json.loads((out / "metrics.json").read_text())
    faults = metrics["simulator"]["faults"]
    assert faults["dropped"] > 0 and faults["reordered"] > 0
    assert metrics["collision_steps"] == 0
    assert metrics["min_pair_distance_m"] >= DS - 1e-9
    assert metrics["reached_all"]


LEASE_MS = 3000
"""Zenoh lease of the faults run: how long a frozen agent goes unnoticed."""


class StatusWatch:
    """Agents' statuses as they arrive, with the wall time of arrival."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[float, wire.AgentStatus]] = []

    def __call__(self, sample) -> None:
        status = wire.AgentStatus.decode(sample.payload.to_bytes())
        with self.lock:
            self.items.append((time.time(), status))

    def first(self, predicate, timeout_s: float = 30.0) -> tuple[float, wire.AgentStatus]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                for item in self.items:
                    if predicate(*item):
                        return item
            time.sleep(0.02)
        raise AssertionError("no such status in time")


def test_dead_and_frozen_agents_are_detected_avoided_and_rejoin(tmp_path: Path) -> None:
    """Issue 5: kill -9 one agent, freeze another (SIGSTOP: only the lease tells);
    the others switch them to full responsibility, the launcher restarts them, the
    coordinator sends them their goals again, and the swarm finishes safely."""
    out = tmp_path / "restart"
    argv = launch_argv(
        out,
        "--no-plots",
        "--agents",
        "6",
        "--clock",
        "realtime",
        "--restart-agents",
        "--lease-ms",
        str(LEASE_MS),
        "--max-steps",
        "20000",
    )
    launcher = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert launcher.stdout is not None
        endpoint = re.search(r"--connect (\S+)\)", launcher.stdout.readline())
        assert endpoint, "the launcher did not print its endpoint"
        session = open_session(listen=[], connect=[endpoint.group(1)])
        watch = StatusWatch()
        subscriber = session.declare_subscriber(wire.status_key("swarm", "*"), watch)
        try:
            watch.first(lambda _, s: s.robot != "r1" and s.filter_status == "optimal")
            pids = json.loads((out / "processes.json").read_text())["current"]

            killed_at = time.time()
            os.kill(pids["agent-r1"], signal.SIGKILL)
            seen_at, _ = watch.first(
                lambda at, s: at > killed_at and s.robot != "r1" and s.uncooperative_neighbors
            )
            kill_detection_s = seen_at - killed_at

            restarted_at, _ = watch.first(lambda at, s: at > seen_at and s.robot == "r1")
            # Every other agent has taken r1 back (no lost neighbour any more) before r3
            # freezes: else a late status about r1 reads as r3's detection.
            for robot in ("r0", "r2", "r4", "r5"):
                watch.first(
                    lambda at, s, robot=robot: (
                        at > restarted_at and s.robot == robot and not s.uncooperative_neighbors
                    )
                )
            frozen_at = time.time()
            os.kill(pids["agent-r3"], signal.SIGSTOP)
            seen_at, _ = watch.first(
                lambda at, s: (
                    at > frozen_at and s.robot not in ("r1", "r3") and s.uncooperative_neighbors
                )
            )
            freeze_detection_s = seen_at - frozen_at
            os.kill(pids["agent-r3"], signal.SIGKILL)  # the launcher restarts it too
        finally:
            subscriber.undeclare()
            session.close()
        _, stderr = launcher.communicate(timeout=300)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
            kill_everything(out)
    print(f"detection: kill -9 {kill_detection_s:.3f} s, SIGSTOP {freeze_detection_s:.3f} s")
    assert launcher.returncode == 0, stderr
    assert "restarting it" in stderr
    assert_all_stopped(out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["agent_restarts"] == {"agent-r1": 1, "agent-r3": 1}
    assert metrics["reached_all"] and metrics["collision_steps"] == 0
    assert metrics["min_pair_distance_m"] >= DS - 1e-9
    # A crash closes the TCP link at once; a freeze waits for the lease (between 3/4 of
    # it and all of it: keep-alives go every quarter). Both measures include the same
    # path (liveliness, an agent's step, its status, this test's session), which a
    # loaded machine slows: with a 3 s lease each bound keeps a wide margin and still
    # tells the mechanisms apart (with a 1 s lease they were kill < 1 s, freeze in
    # (0.5, 5) s). Zenoh's default 10 s lease would take at least 7.5 s.
    lease_s = LEASE_MS / 1000.0
    assert kill_detection_s < lease_s / 2
    assert lease_s / 2 < freeze_detection_s < 7.0
