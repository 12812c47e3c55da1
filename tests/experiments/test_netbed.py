"""The swarm across hosts: network namespaces, real links, real faults (issue 17).

One namespace per machine (base station: router, simulator, coordinator, telemetry;
one per robot: its agent), each with its own address on 198.51.100.0/24, on one bridge.
Faults happen in the kernel's packet path (a switch port taken down; loss, delay and
jitter through NFQUEUE, :mod:`cbfswarm.experiments.netbed.linkem`), not in the application.
Every test builds its bed with ``make_bed`` (destroyed afterwards whatever happens) and
checks that nothing it started is left running.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cbfswarm.experiments.netbed import (
    PREFIX,
    SUBNET,
    Bed,
    BedError,
    LinkFaults,
    Rehearsal,
    RehearsalResult,
    remove_leftovers,
)
from tests.support.launching import DS
from tests.support.netbed import ROBOTS, netbed

pytestmark = netbed

REPO = Path(__file__).resolve().parents[2]
RUN_TIMEOUT_S = 900.0  # a loaded 2-core machine; a healthy run takes about a minute
FLAGS = ["--clock", "realtime", "--radius", "0.6", "--no-plots", "--max-steps", "20000"]
FLAGS += ["--start-timeout", "300"]
MakeBed = Callable[..., Bed]


def assert_safe_and_arrived(result: RehearsalResult) -> dict[str, Any]:
    """The run completed: every robot at its goal, no pair ever below Ds."""
    assert result.returncode == 0, result.launcher_log
    metrics = result.metrics
    assert metrics is not None
    assert metrics["reached_all"], metrics["simulator"]
    assert metrics["simulator"]["end_reason"] == "reached"
    assert metrics["collision_steps"] == 0
    assert metrics["min_pair_distance_m"] >= DS - 1e-9
    assert metrics["network"]["remote_agents"]
    # Every agent braked and exited cleanly when stopped, and wrote its report.
    assert result.agent_returncodes == dict.fromkeys(ROBOTS, 0)
    assert sorted(result.agents) == sorted(ROBOTS)
    return metrics


def figures(result: RehearsalResult) -> dict[str, Any]:
    """What the issue asks to record: tick rate, latency, stale-data events."""
    metrics = result.metrics or {}
    sim, telemetry = metrics.get("simulator", {}), metrics.get("telemetry", {})
    return {
        "tick_rate_hz": sim.get("tick_rate_hz"),
        "latency_median_ms": 1e3 * (sim.get("latency_median_s") or 0),
        "latency_p99_ms": 1e3 * (sim.get("latency_p99_s") or 0),
        "missed_ticks": sim.get("missed_ticks"),
        "watchdog_stops": sim.get("watchdog_stops"),
        "stale_neighbor_steps": sum(a["stale_neighbor_steps"] for a in result.agents.values()),
        "stale_pose_steps": sum(a["stale_pose_steps"] for a in result.agents.values()),
        "stale_pose_reports": telemetry.get("stale_pose_reports"),
        "stale_neighbor_reports": telemetry.get("stale_neighbor_reports"),
        "uncooperative_steps": sum(a["uncooperative_steps"] for a in result.agents.values()),
        "max_status_gap_s": telemetry.get("max_status_gap_s"),
        "min_pair_distance_m": metrics.get("min_pair_distance_m"),
        "reach_time_s": metrics.get("reach_time_s"),
        "wall_s": result.wall_s,
    }


def finish(rehearsal: Rehearsal, bed: Bed) -> None:
    """Stop the router; then nothing the rehearsal started may still run in the bed."""
    rehearsal.stop_router()
    assert bed.processes_inside() == {}, "processes outlived the run"


# ------------------------------------------------------------------ the bed itself
def test_bad_hosts_and_faults_are_refused_before_anything_is_built() -> None:
    for names in (["sw"], ["a b"], ["r0", "r0"], ["base"]):
        with pytest.raises(BedError):
            Bed(names)
    for bad in ({"loss": 1.0}, {"loss": -0.1}, {"delay_ms": float("nan")}, {"jitter_ms": -1}):
        with pytest.raises(ValueError):
            LinkFaults(**bad)
    assert LinkFaults(loss=0.2, delay_ms=100, jitter_ms=20).describe() == (
        "loss 20% delay 100ms 20ms"
    )
    assert not LinkFaults().active and LinkFaults().describe() == "none"


def _echo_server(bed: Bed) -> subprocess.Popen[bytes]:
    code = (
        "import socket\n"
        "s = socket.create_server(('0.0.0.0', 9000))\n"
        "print('listening', flush=True)\n"
        "while True:\n"
        "    c, _ = s.accept()\n"
        "    while (d := c.recv(4096)):\n"
        "        c.sendall(d)\n"
        "    c.close()\n"
    )
    server = bed.start("base", [sys.executable, "-c", code], stdout=subprocess.PIPE)
    assert server.stdout is not None and b"listening" in server.stdout.readline()
    return server


def _round_trips(bed: Bed, host: str, count: int) -> list[float] | str:
    """Round-trip times (s) of ``count`` 100-byte TCP echoes from ``host`` to the base,
    or the error text."""
    code = (
        "import socket, sys, time, json\n"
        f"s = socket.create_connection(({bed.base.address!r}, 9000), timeout=5)\n"
        "s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)\n"
        "out = []\n"
        f"for _ in range({count}):\n"
        "    t = time.monotonic(); s.sendall(b'x' * 100); got = b''\n"
        "    while len(got) < 100: got += s.recv(100)\n"
        "    out.append(time.monotonic() - t)\n"
        "print(json.dumps(out))\n"
    )
    done = bed.run(host, [sys.executable, "-c", code], timeout_s=120)
    if done.returncode != 0:
        return done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "failed"
    return list(json.loads(done.stdout))


def test_the_bed_isolates_its_hosts_and_its_faults_are_real(make_bed: MakeBed) -> None:
    """Addresses exist only inside the bed; delay and jitter show in TCP round trips,
    loss is counted, a link taken down cuts its host off and comes back; the bed's
    namespaces go when it is destroyed, and a crashed run's leftovers are removed."""
    bed = make_bed(["r0", "r1"])
    assert {h.address for h in bed.hosts.values()} == {
        f"{SUBNET}.10",
        f"{SUBNET}.21",
        f"{SUBNET}.22",
    }
    # Nothing of the bed in this (the machine's) network stack: no address, no route.
    for what in (["addr"], ["route"], ["link"]):
        mine = subprocess.run(["ip", "-o", *what], capture_output=True, text=True).stdout
        assert f"{SUBNET}." not in mine and bed.tag not in mine, what
    _echo_server(bed)
    clean = _round_trips(bed, "r0", 20)
    assert isinstance(clean, list), clean
    # 150 ms each way, +-10 ms: every round trip crosses the shaped link twice.
    bed.shape("r0", LinkFaults(delay_ms=150, jitter_ms=10, seed=1))
    shaped = _round_trips(bed, "r0", 20)
    assert isinstance(shaped, list), shaped
    assert min(shaped) >= 0.28, shaped  # >= 2 x (150 - 10) ms: the delay is real
    untouched = _round_trips(bed, "r1", 20)  # r1's link is not shaped
    # (Half the shaped minimum: a loaded machine slows the echo, not by 140 ms.)
    assert isinstance(untouched, list) and sorted(untouched)[10] < 0.14, untouched
    stats = bed.link_stats()["r0"]
    assert stats["up"]["delayed"] >= 20 and stats["down"]["delayed"] >= 20
    bed.shape("r0", LinkFaults(loss=0.3, seed=2))
    _round_trips(bed, "r0", 20)  # TCP retransmits what is lost
    stats = bed.link_stats()["r0"]
    assert stats["up"]["dropped"] > 0 and stats["down"]["dropped"] > 0
    bed.shape("r0", LinkFaults())  # unshaped again
    clean_again = _round_trips(bed, "r0", 20)
    assert isinstance(clean_again, list) and sorted(clean_again)[10] < 0.14, clean_again
    bed.link_down("r0")
    carrier = bed.run("r0", ["ip", "link", "show", "eth0"]).stdout
    assert "NO-CARRIER" in carrier
    cut = _round_trips(bed, "r0", 1)
    assert isinstance(cut, str), "a host whose link is down still reached the base"
    bed.link_up("r0")
    back = _round_trips(bed, "r0", 5)
    assert isinstance(back, list), back
    # A bed whose creator died (a crashed run) is removed by the next one.
    orphan = f"{PREFIX}-999999999x0-base"
    subprocess.run(["ip", "netns", "add", orphan], check=True)
    try:
        assert orphan in remove_leftovers()
    finally:
        subprocess.run(["ip", "netns", "delete", orphan], capture_output=True)
    tag = bed.tag
    bed.destroy()
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert tag not in left


# ------------------------------------------------------------------ the swarm
def test_eight_robots_through_the_router_arrive_and_keep_ds(
    make_bed: MakeBed, tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    bed = make_bed(ROBOTS)
    rehearsal = Rehearsal(bed, tmp_path / "run", FLAGS)
    rehearsal.start()
    rehearsal.wait_moving()
    # Each process runs on the host the deployment puts it on.
    assert rehearsal.launcher is not None and bed.netns_of(rehearsal.launcher.pid) == "base"
    assert rehearsal.router is not None and bed.netns_of(rehearsal.router.pid) == "base"
    for robot, agent in rehearsal.agents.items():
        assert bed.netns_of(agent.pid) == robot
    result = rehearsal.wait(RUN_TIMEOUT_S)
    metrics = assert_safe_and_arrived(result)
    assert metrics["network"] == {
        "kind": "external",
        "endpoint": f"tcp/{SUBNET}.10:7447",
        "secured": False,
        "remote_agents": True,
    }
    record_property("figures", figures(result))
    print("bed, 8 robots:", json.dumps(figures(result)))
    finish(rehearsal, bed)


def test_twenty_percent_loss_and_100ms_delay_on_every_robot_link(
    make_bed: MakeBed, tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    """netem's ``loss 20% delay 100ms 20ms`` on both directions of every robot's link,
    from before the agents start: nobody closer than Ds, everyone arrives."""
    bed = make_bed(ROBOTS)
    for i, robot in enumerate(ROBOTS):
        bed.shape(robot, LinkFaults(loss=0.2, delay_ms=100, jitter_ms=20, seed=i))
    rehearsal = Rehearsal(bed, tmp_path / "run", FLAGS)
    rehearsal.start()
    result = rehearsal.wait(RUN_TIMEOUT_S)
    metrics = assert_safe_and_arrived(result)
    # The faults were real: about a fifth of every link's packets lost each way, the
    # rest held for 80-120 ms (so some overtook others).
    for robot in ROBOTS:
        for direction in ("up", "down"):
            link = result.links[robot][direction]
            assert link["offered"] >= 500, (robot, direction, link)
            assert 0.12 <= link["dropped"] / link["offered"] <= 0.28, (robot, direction, link)
            assert link["delayed"] == link["offered"] - link["dropped"]
            assert link["reordered"] > 0
    # A command answers a pose that crossed a robot link twice (>= 2 x 80 ms).
    assert metrics["simulator"]["latency_median_s"] >= 0.16
    found = figures(result)
    assert found["stale_neighbor_steps"] > 0  # the stale-data rule was at work
    record_property("figures", found)
    print("bed, 20 % loss + 100 +- 20 ms:", json.dumps(found))
    finish(rehearsal, bed)


def braked_during(report: dict[str, Any], start: float, end: float) -> bool:
    """Whether an agent's report has a stretch braked for a stale own pose that overlaps
    ``start`` .. ``end`` (wall clock) and ended (it drove on afterwards)."""
    return any(
        ended is not None and began < end and ended > start
        for began, ended in report["stale_pose_episodes"]
    )


def saw(report: dict[str, Any], robot: str, kind: str, start: float, end: float) -> bool:
    """Whether an agent saw ``robot``'s liveliness token go (``lost``) or come back
    (``back``) between ``start`` and ``end``."""
    return any(
        r == robot and k == kind and start <= t <= end for r, k, t in report["liveliness_events"]
    )


def test_a_robot_link_down_for_3_s_then_back(
    make_bed: MakeBed, tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    """r3 leaves the network for 3 s: it brakes on its own-pose watchdog, the router
    drops its session after the 1 s lease and the others take it as lost (whole row at
    its last pose), it reconnects and finishes; nobody comes closer than Ds."""
    bed = make_bed(ROBOTS)
    rehearsal = Rehearsal(bed, tmp_path / "run", FLAGS, lease_ms=1000)
    rehearsal.start()
    rehearsal.wait_moving()
    time.sleep(2.0)
    down_at = time.time()
    bed.link_down("r3")
    try:
        assert "NO-CARRIER" in bed.run("r3", ["ip", "link", "show", "eth0"]).stdout
        time.sleep(3.0)
    finally:
        up_at = time.time()
        bed.link_up("r3")
    result = rehearsal.wait(RUN_TIMEOUT_S)
    metrics = assert_safe_and_arrived(result)
    agents = result.agents
    # r3 braked on its own (its poses stopped coming) and drove on after the outage.
    assert braked_during(agents["r3"], down_at, up_at), agents["r3"]["stale_pose_episodes"]
    # Every other agent lost r3 during the outage (the router's 1 s lease) and saw it
    # come back after; meanwhile they took its whole row.
    others = [robot for robot in ROBOTS if robot != "r3"]
    for robot in others:
        assert saw(agents[robot], "r3", "lost", down_at, up_at), (robot, agents[robot])
        assert saw(agents[robot], "r3", "back", up_at, math.inf), (robot, agents[robot])
    telemetry = metrics["telemetry"]["robots"]
    assert sum(telemetry[robot]["uncooperative"] for robot in others) > 0
    # The launcher did not hear r3 for the outage, then did again (and it arrived).
    assert telemetry["r3"]["max_gap_s"] >= 2.5
    found = figures(result)
    record_property("figures", found)
    print("bed, r3 down 3 s:", json.dumps(found))
    finish(rehearsal, bed)


def test_the_router_restarted_mid_run(
    make_bed: MakeBed, tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    """The base station's router goes away for 2 s and comes back: every agent brakes
    (no poses), every client reconnects, the run completes."""
    bed = make_bed(ROBOTS)
    # A Python router took up to 10 s to start on a loaded machine: more grace than the
    # simulator's 30 s default before it gives up on agents that are all gone.
    rehearsal = Rehearsal(bed, tmp_path / "run", [*FLAGS, "--lost-timeout", "120"])
    rehearsal.start()
    rehearsal.wait_moving()
    time.sleep(2.0)
    stopped_at = time.time()
    assert rehearsal.stop_router() == 0
    time.sleep(2.0)
    started_at = time.time()
    rehearsal.start_router()
    result = rehearsal.wait(RUN_TIMEOUT_S)
    assert_safe_and_arrived(result)
    for robot, report in result.agents.items():
        # Braked while the router was away, drove on after it came back ...
        assert braked_during(report, stopped_at, started_at), (robot, report)
        # ... having lost every other robot's token with the router and seen it again.
        for other in ROBOTS:
            if other != robot:
                assert saw(report, other, "lost", stopped_at, started_at), (robot, other)
                assert saw(report, other, "back", started_at, math.inf), (robot, other)
    found = figures(result)
    record_property("figures", found)
    print("bed, router restarted:", json.dumps(found))
    finish(rehearsal, bed)


def test_secured_swarm_on_the_bed_and_an_intruder_without_credentials(
    make_bed: MakeBed, tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    """TLS + passwords + access control end to end: the 8 robots arrive; a process on
    another host cannot get in without the swarm's credentials, and with a robot's
    own it cannot command another robot; the coordinator and r0 itself can (positive
    control, same router, same host, during the run)."""
    bed = make_bed(ROBOTS, extra=["intruder"])
    rehearsal = Rehearsal(bed, tmp_path / "run", FLAGS, secure=True)
    rehearsal.start()
    rehearsal.wait_moving()
    assert rehearsal.profile is not None
    profile = rehearsal.profile.directory
    probe = bed.run(
        "intruder",
        [sys.executable, "-m", "tests.support.netbed_probe", "--profile", str(profile)],
        timeout_s=300,
        cwd=REPO,
    )
    result = rehearsal.wait(RUN_TIMEOUT_S)
    metrics = assert_safe_and_arrived(result)
    assert metrics["network"]["secured"] and metrics["network"]["endpoint"].startswith("tls/")
    assert probe.returncode == 0, probe.stderr[-2000:]
    found = json.loads(probe.stdout.strip().splitlines()[-1])
    assert found["refused"] == dict.fromkeys(found["refused"], True), found
    assert len(found["refused"]) == 3
    assert found["compromised_robot"] == {"ready": True, "barrier": True}, found
    assert found["forged_delivered"] == [], found
    assert found["control"] == dict.fromkeys(found["control"], True), found
    assert len(found["control"]) == 2
    record_property("figures", figures(result))
    print("bed, secured:", json.dumps(figures(result)))
    finish(rehearsal, bed)
