"""The multi-process swarm: real agent, simulator and coordinator processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap
from cbfswarm.sim.trajectory import Trajectory
from tests.support.launching import (
    DS,
    assert_all_stopped,
    launch,
    running_swarm,
)


@pytest.mark.parametrize(
    ("filter_name", "topology", "responsibility", "agents"),
    [
        ("local", "mesh", "adaptive", 4),
        ("local", "mesh", "half", 4),
        ("central", "mesh", "adaptive", 4),
        ("local", "router", "adaptive", 8),
    ],
)
def test_lockstep_swarm_equals_the_in_process_run(
    tmp_path: Path, filter_name: str, topology: str, responsibility: str, agents: int
) -> None:
    """Lockstep reproduces the in-process run, with every process a peer of a mesh or
    a client of the launcher's router; adaptive responsibility's messages go over Zenoh
    (anchored range: lockstep without faults)."""
    out = tmp_path / "lockstep"
    done = launch(
        out,
        "--topology",
        topology,
        "--filter",
        filter_name,
        "--responsibility",
        responsibility,
        "--agents",
        str(agents),
        "--scenario",
        "circle",
        "--clock",
        "lockstep",
        "--seed",
        "0",
        "--gamma",
        "1.0",
        "--no-plots",
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["collision_steps"] == 0 and metrics["reached_all"]
    assert metrics["min_pair_distance_m"] >= DS - 1e-9
    assert metrics["simulator"]["timeouts"] == 0
    sharing = filter_name == "local" and responsibility == "adaptive"
    assert (metrics["share_messages"] > 0) is sharing
    assert metrics["share_fallbacks"] == 0 and metrics["agent_decode_errors"] == 0
    multi = Trajectory.load(out / "trajectory.npz")
    single = simulate(
        circle_swap(agents, noise_m=0.001, seed=0),
        SimConfig(filter=filter_name, gamma_per_s=1.0, responsibility=responsibility),  # type: ignore[arg-type]
        lone_baseline=False,
    ).trajectory
    assert multi.positions.shape == single.positions.shape
    np.testing.assert_allclose(multi.positions, single.positions, atol=1e-9, rtol=0)


def test_lockstep_adaptive_swarm_with_lost_and_late_share_messages(tmp_path: Path) -> None:
    """Share messages dropped (20 %) and delayed past the agents' wait (jitter up to
    300 ms, wait 50 ms) over real Zenoh: the lost and late ones are counted, the robots
    fall back to their lower ends, and no pair gets closer than Ds."""
    out = tmp_path / "share-faults"
    done = launch(
        out,
        "--agents",
        "8",
        "--scenario",
        "circle",
        "--clock",
        "lockstep",
        "--seed",
        "1",
        "--no-plots",
        "--max-steps",
        "700",
        "--share-drop",
        "0.2",
        "--share-jitter-ms",
        "300",
        "--share-wait",
        "0.05",
        "--fault-seed",
        "3",
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["collision_steps"] == 0
    assert metrics["min_pair_distance_m"] >= DS - 1e-9
    assert metrics["share_fallbacks"] > 0 and metrics["share_stale"] > 0
    assert metrics["simulator"]["timeouts"] == 0


def test_realtime_swarm_is_safe_and_arrives(tmp_path: Path) -> None:
    out = tmp_path / "realtime"
    done = launch(
        out,
        "--agents",
        "8",
        "--scenario",
        "circle",
        "--clock",
        "realtime",
        "--gamma",
        "1.0",
        "--max-steps",
        "2400",
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    metrics = json.loads((out / "metrics.json").read_text())
    # Realtime: commands come from poses up to a tick old, so the discrete-time proof
    # does not hold exactly; the violation stays at rounding level with the margin here.
    assert metrics["min_pair_distance_m"] >= DS - 1e-3
    assert metrics["reached_all"]
    assert metrics["reach_time_s"] <= 3.0 * metrics["lone_reach_time_s"] + 30.0
    for name in ("trajectories.png", "min_distance.png", "trajectory.npz"):
        assert (out / name).stat().st_size > 0
    assert metrics["simulator"]["latency_p99_s"] is not None


def test_a_crashing_agent_stops_the_whole_swarm(tmp_path: Path) -> None:
    out = tmp_path / "crash"
    with running_swarm(out, agents=3) as (launcher, pids):
        os.kill(pids["agent-r1"], signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=60)
    assert launcher.returncode == 1
    assert "agent-r1" in stderr and "every process stopped" in stderr
    assert_all_stopped(out)


def test_ctrl_c_on_the_launcher_stops_everything(tmp_path: Path) -> None:
    out = tmp_path / "interrupt"
    with running_swarm(out, agents=2) as (launcher, _):
        launcher.send_signal(signal.SIGINT)
        _, stderr = launcher.communicate(timeout=60)
    assert launcher.returncode == 130
    assert "interrupted" in stderr
    assert_all_stopped(out)


@pytest.mark.parametrize("flag", ["--clock"])
def test_launch_help_explains(flag: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "cbfswarm", "launch", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert flag in done.stdout and "lockstep" in done.stdout
