"""Realtime timing faults against a real multi-process swarm (issue 22): frozen agents,
a frozen simulator and a frozen coordinator cannot drive robots together, because no
command acts past its deadline (``WheelCommand.valid_until_s``). CPU overload is
measured in ``benchmarks/overload.py`` rather than here: busy processes beside the
suite starve its other worker's tests (two realtime shutdown tests missed their
deadlines in CI while they ran).

The runs use gamma = 3/s: a command held one second at the filter's allowed approach
rate then crosses h = 0 (``h(t) >= (1 - gamma t) h(0)`` only for ``gamma t <= 1``), so
with ``--ignore-expiry`` (the simulator applying a frozen agent's last command until its
1 s watchdog) these tests go red: checked by hand, see docs/testing.md.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cbfswarm import wire
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.wire.session import open_session
from tests.support.launching import (
    DS,
    assert_all_stopped,
    endpoint_of_running,
    running_swarm,
)

pytestmark = pytest.mark.realtime_swarm

BELOW_M = 1e-4
"""Ds - 0.1 mm: the issue's bound on what counts as below Ds."""
FREEZE_AT_M = 0.30
"""Freeze once a pair is this close (m): the filter lets it approach fast there."""
FLAGS = ("--scenario", "circle", "--radius", "0.6", "--gamma", "3", "--dt", "0.033")


class _Closest:
    """The closest pair of the simulator's latest tick, as a subscriber sees it."""

    def __init__(self) -> None:
        self.close = threading.Event()

    def __call__(self, sample: object) -> None:
        tick = wire.SimTick.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        points = np.array([[p.x_m, p.y_m] for p in tick.poses])
        if len(points) >= 2:
            gaps = np.linalg.norm(points[:, None] - points[None, :], axis=-1)
            if gaps[np.triu_indices(len(points), 1)].min() < FREEZE_AT_M:
                self.close.set()


def _freeze(pids: list[int], seconds: float) -> None:
    """SIGSTOP ``pids`` for ``seconds``, then SIGCONT (also when interrupted)."""
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        for pid in pids:
            os.kill(pid, signal.SIGCONT)


def _freeze_when_close(out: Path, targets: list[int], seconds: float) -> None:
    endpoint = endpoint_of_running(out)
    closest = _Closest()
    session = open_session(listen=[], connect=[endpoint])
    try:
        subscriber = session.declare_subscriber(wire.sim_tick_key("swarm"), closest)
        assert closest.close.wait(120), "no pair came within the freeze distance"
        subscriber.undeclare()
    finally:
        session.close()
    _freeze(targets, seconds)


def _min_distance(out: Path) -> float:
    return float(Trajectory.load(out / "trajectory.npz").min_pair_distance_per_step().min())


def _finish(launcher: subprocess.Popen[str]) -> str:
    _, stderr = launcher.communicate(timeout=300)
    return stderr


@pytest.mark.parametrize(("frozen", "seconds"), [("agents", 3.0), ("simulator", 2.0)])
def test_a_frozen_process_cannot_drive_robots_together(
    tmp_path: Path, frozen: str, seconds: float
) -> None:
    """Every agent frozen (SIGSTOP) mid-approach, or the simulator: each robot stops at
    its last command's deadline, not a second later."""
    out = tmp_path / frozen
    with running_swarm(out, 8, *FLAGS) as (launcher, pids):
        targets = (
            [pid for name, pid in pids.items() if name.startswith("agent-")]
            if frozen == "agents"
            else [pids["simulator"]]
        )
        _freeze_when_close(out, targets, seconds)
        stderr = _finish(launcher)
    assert launcher.returncode == 0, stderr
    assert_all_stopped(out)
    assert _min_distance(out) >= DS - BELOW_M


def test_a_frozen_coordinator_leaves_central_agents_safe(tmp_path: Path) -> None:
    """--filter central: the coordinator frozen mid-approach; agents brake without a
    valid answer (its deadline passed) and certify the one they use against their own
    rows."""
    out = tmp_path / "central"
    with running_swarm(out, 8, *FLAGS, "--filter", "central") as (launcher, pids):
        _freeze_when_close(out, [pids["coordinator"]], 2.0)
        stderr = _finish(launcher)
    assert launcher.returncode == 0, stderr
    assert_all_stopped(out)
    assert _min_distance(out) >= DS - BELOW_M
