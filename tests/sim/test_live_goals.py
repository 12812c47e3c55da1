"""The simulator process and live goals, readiness and motor limits, over real Zenoh on
loopback with fake agents (``sessions``: the simulator's session, the agents' session).
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from cbfswarm.sim.process import SimulatorOptions, SimulatorProcess, SimulatorReport
from cbfswarm.sim.runner import SimConfig
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import GoalChange, Trajectory
from cbfswarm.wire import (
    AgentStatus,
    Pose,
    SimTick,
    WheelCommand,
    alive_key,
    pose_key,
    sim_ready_key,
    sim_tick_key,
)
from tests.support.agents import FakeAgents, command, status
from tests.support.waiting import wait_until

SWARM = "live"


def scenario_of(starts: list[tuple[float, float]], goals: list[tuple[float, float]]) -> Scenario:
    count = len(starts)
    return Scenario(
        "live",
        np.array(starts, dtype=np.float64),
        np.zeros(count),
        np.array(goals, dtype=np.float64),
        tuple(f"r{i}" for i in range(count)),
    )


def run(
    process: SimulatorProcess, stop: threading.Event | None = None, timeout_s: float = 60.0
) -> SimulatorReport:
    stop = stop or threading.Event()
    result: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: result.update(report=process.run(stop)), daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        stop.set()
        thread.join(10.0)
        pytest.fail("the simulator did not finish")
    return result["report"]  # type: ignore[no-any-return]


class Walkers:
    """Fake agents that walk each robot toward its *current* goal at 0.2 m/s; r0's goal
    changes at tick ``change_at`` (as a live goal would), and its status says so."""

    def __init__(self, scenario: Scenario, change_at: int, new_goal: tuple[float, float]):
        self.goals = {r: tuple(scenario.goals[i]) for i, r in enumerate(scenario.robot_ids)}
        self.change_at = change_at
        self.new_goal = new_goal

    def __call__(self, tick: SimTick) -> dict[str, tuple[WheelCommand, AgentStatus]]:
        if tick.tick >= self.change_at:
            self.goals["r0"] = self.new_goal
        replies = {}
        for pose in tick.poses:
            goal = np.array(self.goals[pose.robot])
            gap = goal - np.array([pose.x_m, pose.y_m])
            norm = float(np.linalg.norm(gap))
            velocity = gap / norm * min(0.2, norm / 0.033) if norm > 1e-12 else np.zeros(2)
            replies[pose.robot] = (
                command(pose.robot, tick.tick, *velocity, pose.stamp_s),
                status(pose.robot, tick.tick, tuple(goal), tuple(velocity)),
            )
        return replies


def test_the_run_ends_at_the_current_goals_and_records_the_change(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    # Issue 15: after a live goal the run went on waiting for the scenario's goal (to
    # --max-steps, "all goals reached False") and trajectory.npz kept the old goal.
    sim_session, agent_session = sessions
    scenario = scenario_of([(0.0, 0.0), (1.0, 0.0)], [(0.1, 0.0), (1.0, 0.0)])
    config = SimConfig(max_steps=2000)
    walkers = Walkers(scenario, change_at=3, new_goal=(0.5, 0.0))
    agents = FakeAgents(agent_session, scenario, walkers, swarm=SWARM)
    options = SimulatorOptions(swarm=SWARM, clock="lockstep", out_dir=tmp_path)
    try:
        report = run(SimulatorProcess(scenario, config, options, sim_session))
    finally:
        agents.close()
    assert not agents.errors
    assert report.end_reason == "reached" and report.reached_all
    trajectory = Trajectory.load(tmp_path / "trajectory.npz")
    # r0 stopped within tolerance of its *new* goal, not at the scenario's.
    assert np.linalg.norm(trajectory.positions[-1, 0] - (0.5, 0.0)) <= config.goal_tolerance_m
    assert report.ticks > 40  # (0.45 m at 0.2 m/s; the old goal was 2 ticks away)
    np.testing.assert_array_equal(trajectory.goals, [[0.5, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(trajectory.start_goals, scenario.goals)
    assert trajectory.goal_changes == (GoalChange(3 * config.dt_s, 0, 0.5, 0.0),)
    assert report.goal_changes == 1
    per_state = trajectory.goals_per_state()
    assert tuple(per_state[3, 0]) == (0.5, 0.0) and tuple(per_state[2, 0]) == (0.1, 0.0)


@pytest.mark.parametrize("dynamics", ["single", "unicycle"])
def test_wheel_commands_beyond_the_robot_saturate_and_are_counted(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path, dynamics: str
) -> None:
    # Issue 15: wheel commands at 1.0 m/s (5x the speed limit) were applied as sent.
    sim_session, agent_session = sessions
    scenario = scenario_of([(0.0, 0.0)], [(50.0, 0.0)])
    config = SimConfig(max_steps=10, dynamics=dynamics)
    alpha = config.max_speed_mps

    def hostile(tick: SimTick) -> dict[str, tuple[WheelCommand, AgentStatus]]:
        pose = tick.poses[0]
        wheels = WheelCommand("r0", time.time(), 0.0, 0.0, 1.0, 50.0, tick.tick, 1.0, -1.0)
        return {"r0": (wheels, status("r0", tick.tick, (50.0, 0.0)))} if pose else {}

    agents = FakeAgents(agent_session, scenario, hostile, swarm=SWARM)
    options = SimulatorOptions(swarm=SWARM, clock="lockstep", out_dir=tmp_path)
    try:
        report = run(SimulatorProcess(scenario, config, options, sim_session))
    finally:
        agents.close()
    assert not agents.errors
    assert report.ticks == 10 and report.saturated_commands == 10
    trajectory = Trajectory.load(tmp_path / "trajectory.npz")
    steps = np.diff(trajectory.positions[:, 0], axis=0)
    if dynamics == "single":  # alpha per axis, as the box bound says
        np.testing.assert_allclose(steps, np.broadcast_to([alpha, -alpha], (10, 2)) * config.dt_s)
    else:  # sqrt(2) alpha forward, the turn-rate limit
        speed = np.linalg.norm(steps, axis=1) / config.dt_s
        assert np.all(speed <= math.sqrt(2) * alpha * (1 + 1e-9))
        turns = np.diff(np.unwrap(trajectory.headings_rad[:, 0])) / config.dt_s
        np.testing.assert_allclose(turns, config.omega_max_radps, rtol=1e-9)


def test_the_ready_token_says_when_the_swarm_runs(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    # Issue 15: nothing said when the swarm was running: the endpoint was printed seconds
    # before the first pose, early liveliness queries saw some agents only.
    sim_session, agent_session = sessions
    scenario = scenario_of([(0.0, 0.0), (1.0, 0.0)], [(9.0, 0.0), (9.0, 1.0)])
    config = SimConfig(max_steps=60)
    events: list[tuple[str, float]] = []
    lock = threading.Lock()
    ticks: list[SimTick] = []
    pose_ticks: list[int | None] = []

    def on_ready(sample: zenoh.Sample) -> None:
        with lock:
            events.append((str(sample.kind).rsplit(".", 1)[-1], time.monotonic()))

    def on_tick(sample: zenoh.Sample) -> None:
        with lock:
            ticks.append(SimTick.decode(sample.payload.to_bytes()))

    def on_pose(sample: zenoh.Sample) -> None:
        with lock:
            pose_ticks.append(Pose.decode(sample.payload.to_bytes()).tick)

    agents = FakeAgents(
        agent_session,
        scenario,
        lambda tick: {
            p.robot: (
                command(p.robot, tick.tick, 0.1, 0.0, p.stamp_s),
                status(p.robot, tick.tick, (9.0, 0.0)),
            )
            for p in tick.poses
        },
        swarm=SWARM,
        realtime=True,
    )
    agents.drop("r1")  # r1's agent is not up yet
    declared = [
        agent_session.liveliness().declare_subscriber(sim_ready_key(SWARM), on_ready, history=True),
        agent_session.declare_subscriber(sim_tick_key(SWARM), on_tick),
        agent_session.declare_subscriber(pose_key(SWARM, "*"), on_pose),
    ]
    options = SimulatorOptions(swarm=SWARM, clock="realtime", out_dir=tmp_path)
    stop = threading.Event()
    result: dict[str, Any] = {}
    thread = threading.Thread(
        target=lambda: result.update(
            report=SimulatorProcess(scenario, config, options, sim_session).run(stop)
        ),
        daemon=True,
    )
    thread.start()
    try:
        wait_until(lambda: len(pose_ticks) > 10, what="startup poses")
        time.sleep(0.5)  # the simulator is waiting for r1: not ready
        with lock:
            assert events == []
        agents.tokens["r1"] = agent_session.liveliness().declare_token(alive_key(SWARM, "r1"))
        wait_until(lambda: bool(events), what="the ready token")
        thread.join(60.0)
        assert not thread.is_alive()
        wait_until(lambda: len(events) == 2, what="the ready token withdrawn")
    finally:
        stop.set()
        thread.join(10.0)
        for item in declared:
            item.undeclare()
        agents.close()
    assert [kind for kind, _ in events] == ["PUT", "DELETE"]
    report = result["report"]
    assert report.started and report.end_reason == "max_steps"
    # What docs/protocol.md says: in realtime too, the simulator publishes sim/tick
    # every tick and sets the tick in every pose once the run is on.
    with lock:
        assert len(ticks) >= report.ticks
        assert {p.tick for t in ticks for p in t.poses} >= set(range(report.ticks))
        assert pose_ticks[0] is None and pose_ticks[-1] is not None
