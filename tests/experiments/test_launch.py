"""The multi-process swarm: real agent, simulator and coordinator processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbfswarm.experiments.launch import ChildProcess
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
    ("filter_name", "topology", "dynamics", "mapper", "responsibility", "agents"),
    [
        ("local", "mesh", "single", "algorithm1", "adaptive", 4),
        ("local", "mesh", "single", "algorithm1", "half", 4),
        ("central", "secure", "single", "algorithm1", "adaptive", 4),
        ("local", "router", "single", "algorithm1", "adaptive", 8),
        # Adaptive unicycles (issue 24): shares over Zenoh, chords certified against them.
        ("local", "mesh", "unicycle", "algorithm1", "adaptive", 4),
        ("local", "mesh", "unicycle", "near_identity", "adaptive", 4),
        ("central", "mesh", "unicycle", "algorithm1", "adaptive", 4),
        ("central", "mesh", "unicycle", "near_identity", "adaptive", 4),
    ],
)
def test_lockstep_swarm_equals_the_in_process_run(
    tmp_path: Path,
    filter_name: str,
    topology: str,
    dynamics: str,
    mapper: str,
    responsibility: str,
    agents: int,
) -> None:
    """Lockstep reproduces the in-process run, with every process a peer of a mesh, a
    client of the launcher's router, or (``--secure``) a client of a secured profile's
    router with its own role's TLS certificate, password and access rules; adaptive
    responsibility's messages go over Zenoh (anchored range: lockstep without faults);
    unicycles too (each agent certifies its own wheels' motion: local half rows, or its
    shares of the coordinator's solve)."""
    out = tmp_path / "lockstep"
    network = ["--secure"] if topology == "secure" else ["--topology", topology]
    done = launch(
        out,
        *network,
        "--filter",
        filter_name,
        "--dynamics",
        dynamics,
        "--mapper",
        mapper,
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
        SimConfig(
            filter=filter_name,  # type: ignore[arg-type]
            gamma_per_s=1.0,
            dynamics=dynamics,  # type: ignore[arg-type]
            mapper=mapper,  # type: ignore[arg-type]
            responsibility=responsibility,  # type: ignore[arg-type]
        ),
        lone_baseline=False,
    ).trajectory
    assert multi.positions.shape == single.positions.shape
    np.testing.assert_allclose(multi.positions, single.positions, atol=1e-9, rtol=0)
    np.testing.assert_allclose(multi.headings_rad, single.headings_rad, atol=1e-9, rtol=0)
    assert metrics["network"]["secured"] == (topology == "secure")


def test_launch_secure_runs_every_process_as_its_role_and_removes_the_profile(
    tmp_path: Path,
) -> None:
    """``--secure``: a throw-away profile, its router as one more child, every process a
    TLS client with its role's config; afterwards nothing is left running and the
    profile (private keys, passwords) is gone."""
    out = tmp_path / "secure"
    done = launch(
        out, "--secure", "--agents", "3", "--radius", "0.5", "--clock", "realtime", "--no-plots"
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    first = done.stdout.splitlines()[0]
    assert "tls/127.0.0.1:" in first and "secured: TLS, passwords, access control" in first
    profile = Path(first.split("--zenoh-config ", 1)[1].split(")", 1)[0]).parent
    assert profile.name.startswith("cbfswarm-secure-")
    assert not profile.exists(), "the throw-away profile outlived the run"
    processes = json.loads((out / "processes.json").read_text())["current"]
    assert sorted(processes) == [
        "agent-r0",
        "agent-r1",
        "agent-r2",
        "coordinator",
        "router",
        "simulator",
    ]
    assert "cbfswarm security router: running" in (out / "logs" / "router.log").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["reached_all"] and metrics["collision_steps"] == 0
    assert metrics["network"]["secured"] and metrics["network"]["endpoint"].startswith("tls/")
    # The agents' statuses came through the router to the launcher, under the rules.
    assert metrics["telemetry"]["statuses"] > 0 and metrics["telemetry_decode_errors"] == 0


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (
            ["--secure", "--router", "tcp/127.0.0.1:7447"],
            "--router and --secure exclude each other",
        ),
        (["--secure", "--topology", "mesh"], "--secure runs every process as a router's client"),
        (["--remote-agents"], "--remote-agents needs --router ENDPOINT or --profile DIR"),
        (["--router", "garbage"], "Endpoints must be of the form"),
        (["--profile", "/nonexistent"], "no security profile in /nonexistent"),
    ],
)
def test_launch_network_flags_that_contradict_are_one_line_errors(
    tmp_path: Path, flags: list[str], needle: str
) -> None:
    done = launch(tmp_path / "bad", "--agents", "2", *flags, timeout_s=60)
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("cbfswarm launch: error: "), done.stderr
    assert needle in lines[0]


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


@pytest.mark.realtime_swarm
@pytest.mark.parametrize(("dynamics", "agents"), [("single", 8), ("unicycle", 4)])
def test_realtime_agreed_splits_survive_lost_and_late_share_messages(
    tmp_path: Path, dynamics: str, agents: int
) -> None:
    """Issue 22: realtime agents with adaptive responsibility split their rows by
    agreement; 30 % of the share messages lost and the rest up to 200 ms late: the
    agreements stand most of the time (neighbour-steps at the floor are the minority),
    every robot arrives and no pair gets closer than Ds. Issue 24: unicycles too, each
    certifying its wheels' chord against its agreed fractions."""
    out = tmp_path / "agreed"
    done = launch(
        out,
        "--dynamics",
        dynamics,
        "--agents",
        str(agents),
        "--scenario",
        "circle",
        "--clock",
        "realtime",
        "--responsibility",
        "adaptive",
        "--no-plots",
        "--max-steps",
        "6000",
        "--share-drop",
        "0.3",
        "--share-jitter-ms",
        "200",
        "--fault-seed",
        "4",
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["reached_all"]
    assert metrics["min_pair_distance_m"] >= DS - 1e-4
    # share_messages: entries sent (one per cooperating neighbour per step);
    # share_fallbacks: neighbour-steps without an agreement (the floor).
    assert metrics["share_messages"] > 0
    assert metrics["share_fallbacks"] < 0.5 * metrics["share_messages"], metrics


@pytest.mark.realtime_swarm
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
    # Every agent wrote its report at exit; the launch gathers their CPU figures.
    cpu = metrics["agent_cpu"]
    assert cpu["reports"] == 8 and cpu["steps_mean"] > 100
    assert 0 < cpu["cpu_ms_per_step_median"] <= cpu["cpu_ms_per_step_p99"]
    assert cpu["threads_max"] >= 2


def test_a_crashing_agent_stops_the_whole_swarm(tmp_path: Path) -> None:
    out = tmp_path / "crash"
    with running_swarm(out, agents=3) as (launcher, pids):
        os.kill(pids["agent-r1"], signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=60)
    assert launcher.returncode == 1
    assert "agent-r1" in stderr and "every process stopped" in stderr
    assert_all_stopped(out)
    # Issue 22: a child failing still leaves the outputs of the run so far.
    assert "outputs so far written to" in stderr, stderr
    assert json.loads((out / "metrics.json").read_text())["stopped"] == "child_failed"


def test_an_interrupt_while_a_child_starts_still_records_the_child(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C landing between the fork and Popen's return: the launcher still unwinds
    (KeyboardInterrupt), but only after the child is recorded, so it gets stopped (an
    unrecorded one outlived a launcher interrupted while starting its swarm)."""
    real_popen = subprocess.Popen
    started: list[subprocess.Popen[bytes]] = []

    def interrupted(*args: Any, **kwargs: Any) -> subprocess.Popen[bytes]:
        process = real_popen(*args, **kwargs)
        started.append(process)
        signal.raise_signal(signal.SIGINT)  # before Popen has returned
        return process

    monkeypatch.setattr(subprocess, "Popen", interrupted)
    # Ctrl-C's default, also when pytest itself was started in the background (SIGINT
    # ignored); the conftest guard restores the handler afterwards.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    child = ChildProcess(
        "sleeper", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "log"
    )
    try:
        with pytest.raises(KeyboardInterrupt):
            child.start()
        assert child.process is started[0] and child.pids == [started[0].pid]
    finally:
        for process in started:
            process.kill()
            process.wait()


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
