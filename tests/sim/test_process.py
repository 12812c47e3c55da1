"""The simulator process over real Zenoh sessions on loopback, with fake agents.

``sessions`` (tests/conftest.py) is (the simulator's session, the fake agents' session).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from cbfswarm.agent.controller import PController
from cbfswarm.agent.pipeline import (
    certify_unicycles,
    make_deadlock_resolver,
    map_to_unicycle,
    turning_of,
)
from cbfswarm.cli import simulator as simulator_cli
from cbfswarm.errors import InvalidParameterError
from cbfswarm.sim.process import (
    SimulatorOptions,
    SimulatorProcess,
    SimulatorReport,
)
from cbfswarm.sim.runner import SimConfig, make_step_filter, simulate
from cbfswarm.sim.scenarios import Scenario, circle_swap
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.sim.world import integrate_single_integrator
from cbfswarm.wire import (
    AgentStatus,
    SimTick,
    WheelCommand,
    sim_tick_key,
    wheels_key,
)
from tests.support.agents import FakeAgents, Responder, command, status

SWARM = "test"
RUN_TIMEOUT_S = 15.0


def line_scenario(count: int, far: bool = True) -> Scenario:
    starts = np.array([[0.5 * i, 0.1 * i] for i in range(count)], dtype=np.float64)
    goals = starts + (100.0 if far else 0.0)
    return Scenario("line", starts, np.zeros(count), goals, tuple(f"r{i}" for i in range(count)))


def constant(
    scenario: Scenario, velocities: dict[str, tuple[float, float]], quiet_from: dict[str, int]
) -> Responder:
    """Each robot answers with a fixed (vx, vy) until tick ``quiet_from[robot]``."""

    def respond(tick: SimTick) -> dict[str, tuple[WheelCommand, AgentStatus]]:
        replies = {}
        for pose in tick.poses:
            robot = pose.robot
            if robot not in velocities or tick.tick >= quiet_from.get(robot, 1 << 62):
                continue
            vx, vy = velocities[robot]
            i = scenario.robot_ids.index(robot)
            replies[robot] = (
                command(robot, tick.tick, vx, vy, pose.stamp_s),
                status(robot, tick.tick, tuple(scenario.goals[i]), (vx, vy)),
            )
        return replies

    return respond


def run_in_thread(
    process: SimulatorProcess, stop: threading.Event | None = None
) -> tuple[SimulatorReport, float]:
    """Run the simulator in a thread; (report, seconds it took). Fails if it hangs."""
    stop = stop or threading.Event()
    result: dict[str, Any] = {}

    def target() -> None:
        try:
            result["report"] = process.run(stop)
        except BaseException as error:
            result["error"] = error

    began = time.monotonic()
    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(RUN_TIMEOUT_S)
    if thread.is_alive():
        stop.set()
        thread.join(5.0)
        pytest.fail("the simulator did not finish")
    if "error" in result:
        raise result["error"]
    return result["report"], time.monotonic() - began


def options(tmp_path: Path | None, **overrides: Any) -> SimulatorOptions:
    values: dict[str, Any] = {
        "swarm": SWARM,
        "clock": "lockstep",
        "start_timeout_s": 10.0,
        "out_dir": tmp_path,
    }
    values.update(overrides)
    return SimulatorOptions(**values)


# --------------------------------------------------------------------------------------


def test_lockstep_applies_the_commands_exactly_and_writes_outputs(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    sim_session, agent_session = sessions
    scenario = line_scenario(2)
    velocity = {"r0": (0.1, -0.05), "r1": (-0.2, 0.15)}
    config = SimConfig(dt_s=0.05, max_steps=20)
    agents = FakeAgents(
        agent_session, scenario, swarm=SWARM, respond=constant(scenario, velocity, {})
    )
    garbage_sent = threading.Event()

    def on_tick(sample: zenoh.Sample) -> None:
        if not garbage_sent.is_set():
            garbage_sent.set()
            agent_session.put(wheels_key(SWARM, "r0"), b"\xc1garbage")
            wrong = command("r1", 0, 9.0, 9.0, 0.0)  # payload robot does not match the key
            agent_session.put(wheels_key(SWARM, "r0"), wrong.encode())

    saboteur = agent_session.declare_subscriber(sim_tick_key(SWARM), on_tick)
    try:
        report, _ = run_in_thread(
            SimulatorProcess(scenario, config, options(tmp_path), sim_session)
        )
    finally:
        saboteur.undeclare()
        agents.close()
    assert not agents.errors
    assert report.started and report.end_reason == "max_steps"
    assert report.ticks == 20
    assert report.timeouts == 0
    assert report.decode_errors == 2
    assert not report.reached_all and report.reach_time_s is None
    assert report.tick_rate_hz > 0
    assert report.latency_median_s is not None and report.latency_median_s > 0

    trajectory = Trajectory.load(tmp_path / "trajectory.npz")
    v = np.array([velocity["r0"], velocity["r1"]])
    expected = [scenario.start_positions.astype(np.float64)]
    for _ in range(20):
        expected.append(integrate_single_integrator(expected[-1], v, config.dt_s))
    np.testing.assert_array_equal(trajectory.positions, np.array(expected))  # bitwise
    k = np.arange(21)[:, None, None]
    np.testing.assert_allclose(
        trajectory.positions, scenario.start_positions + k * config.dt_s * v, atol=1e-12
    )
    np.testing.assert_array_equal(trajectory.times_s, config.dt_s * np.arange(21))
    np.testing.assert_array_equal(trajectory.desired, np.broadcast_to(v, (20, 2, 2)))
    np.testing.assert_array_equal(trajectory.safe, np.broadcast_to(v, (20, 2, 2)))
    np.testing.assert_array_equal(trajectory.headings_rad, np.zeros((21, 2)))
    assert trajectory.robot_ids == ("r0", "r1")
    assert trajectory.config["clock"] == "lockstep"
    assert trajectory.config["swarm"] == SWARM
    assert trajectory.config["scenario"] == "line"
    assert trajectory.config["dt_s"] == config.dt_s
    saved = json.loads((tmp_path / "sim_report.json").read_text())
    assert saved == report.to_dict()


class Mirror:
    """Agents that compute exactly what ``simulate()`` computes, from the SimTick poses."""

    def __init__(self, scenario: Scenario, config: SimConfig) -> None:
        self.scenario = scenario
        self.config = config
        self.controller = PController(config.gain_p_per_s, config.max_speed_mps)
        self.filter = make_step_filter(config)
        resolver = make_deadlock_resolver(config, scenario.robot_ids)
        assert resolver is not None
        self.resolver = resolver
        self.goals = scenario.goals.astype(np.float64)

    def __call__(self, tick: SimTick) -> dict[str, tuple[WheelCommand, AgentStatus]]:
        positions = np.array([[p.x_m, p.y_m] for p in tick.poses])
        headings = np.array([p.theta_rad for p in tick.poses])
        desired = self.controller.command_batch(positions, self.goals)
        desired, _ = self.resolver.adjust(positions, self.goals, desired)
        outcome = self.filter(positions, desired, headings)
        self.resolver.observe(
            outcome.active_rows, turning_of(self.config, headings, outcome.velocities)
        )
        safe = outcome.velocities
        v, omega = map_to_unicycle(self.config, safe, headings)
        # What the wheels execute, certified, as simulate() does.
        motion = certify_unicycles(self.config, outcome.rows, headings, v, omega)
        v, omega = motion.v_mps, motion.omega_radps
        replies = {}
        for i, pose in enumerate(tick.poses):
            wheels = WheelCommand(
                pose.robot,
                time.time(),
                0.0,
                0.0,
                float(v[i]),
                float(omega[i]),
                tick.tick,
                float(safe[i, 0]),
                float(safe[i, 1]),
                tick.stamp_s,
            )
            goal = (self.goals[i, 0], self.goals[i, 1])
            replies[pose.robot] = (wheels, status(pose.robot, tick.tick, goal, desired[i], safe[i]))
        return replies


@pytest.mark.parametrize("dynamics", ["single", "unicycle"])
def test_lockstep_reproduces_the_in_process_run_bitwise(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path, dynamics: str
) -> None:
    sim_session, agent_session = sessions
    scenario = circle_swap(4, radius_m=0.35, seed=1)
    config = SimConfig(filter="local", dynamics=dynamics, dt_s=0.1, max_steps=150)  # type: ignore[arg-type]
    expected = simulate(scenario, config, lone_baseline=False)
    agents = FakeAgents(agent_session, scenario, swarm=SWARM, respond=Mirror(scenario, config))
    try:
        report, _ = run_in_thread(
            SimulatorProcess(scenario, config, options(tmp_path), sim_session)
        )
    finally:
        agents.close()
    assert not agents.errors
    trajectory = Trajectory.load(tmp_path / "trajectory.npz")
    assert expected.metrics.reached_all
    assert report.ticks == expected.trajectory.steps
    assert report.end_reason == "reached"
    assert report.reached_all
    assert report.reach_time_s == expected.metrics.reach_time_s
    assert report.timeouts == 0
    np.testing.assert_array_equal(trajectory.positions, expected.trajectory.positions)
    np.testing.assert_array_equal(trajectory.headings_rad, expected.trajectory.headings_rad)
    np.testing.assert_array_equal(trajectory.desired, expected.trajectory.desired)
    np.testing.assert_array_equal(trajectory.safe, expected.trajectory.safe)


def test_a_silent_agent_is_counted_as_timeouts_and_brakes(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    sim_session, agent_session = sessions
    scenario = line_scenario(2)
    velocity = {"r0": (0.1, 0.0), "r1": (0.0, 0.1)}
    config = SimConfig(dt_s=0.05, max_steps=8)
    agents = FakeAgents(
        agent_session, scenario, swarm=SWARM, respond=constant(scenario, velocity, {"r1": 3})
    )
    try:
        opts = options(tmp_path, tick_timeout_s=0.2)
        report, took = run_in_thread(SimulatorProcess(scenario, config, opts, sim_session))
    finally:
        agents.close()
    assert report.ticks == 8
    assert report.timeouts == 5  # r1 answered ticks 0, 1, 2
    assert took < 8.0
    trajectory = Trajectory.load(tmp_path / "trajectory.npz")
    r1 = trajectory.positions[:, 1]
    np.testing.assert_allclose(r1[3], scenario.start_positions[1] + 3 * 0.05 * np.array([0, 0.1]))
    np.testing.assert_array_equal(r1[3:], np.broadcast_to(r1[3], (6, 2)))  # braked
    assert np.isnan(trajectory.desired[3:, 1]).all()  # no status for unanswered ticks
    assert not np.isnan(trajectory.desired[:, 0]).any()
    np.testing.assert_allclose(trajectory.positions[-1, 0], scenario.start_positions[0] + [0.04, 0])


def test_an_agent_whose_token_disappears_is_no_longer_waited_for(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    sim_session, agent_session = sessions
    scenario = line_scenario(2)
    velocity = {"r0": (0.1, 0.0), "r1": (0.0, 0.1)}
    answer = constant(scenario, velocity, {"r1": 3})
    agents: FakeAgents

    def respond(tick: SimTick) -> dict[str, tuple[WheelCommand, AgentStatus]]:
        if tick.tick == 3:
            agents.drop("r1")
        return answer(tick)

    agents = FakeAgents(agent_session, scenario, swarm=SWARM, respond=respond)
    config = SimConfig(dt_s=0.05, max_steps=10)
    try:
        opts = options(tmp_path, tick_timeout_s=30.0)
        report, took = run_in_thread(SimulatorProcess(scenario, config, opts, sim_session))
    finally:
        agents.close()
    assert not agents.errors
    assert report.ticks == 10
    assert report.timeouts == 7  # r1's ticks 3..9, not waited for
    assert took < 8.0


def test_every_agent_leaving_ends_the_run(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    sim_session, agent_session = sessions
    scenario = line_scenario(1)
    answer = constant(scenario, {"r0": (0.1, 0.0)}, {"r0": 2})
    agents: FakeAgents

    def respond(tick: SimTick) -> dict[str, tuple[WheelCommand, AgentStatus]]:
        if tick.tick == 2:
            agents.drop("r0")
        return answer(tick)

    agents = FakeAgents(agent_session, scenario, swarm=SWARM, respond=respond)
    try:
        opts = options(tmp_path, tick_timeout_s=30.0, lost_timeout_s=0.5)
        report, took = run_in_thread(SimulatorProcess(scenario, SimConfig(), opts, sim_session))
    finally:
        agents.close()
    assert report.end_reason == "agents_lost"
    assert 2 <= report.ticks <= 3  # tick 2 may start before the token's removal arrives
    assert took < 8.0


@pytest.mark.parametrize(("absent_s", "lost_timeout_s"), [(0.6, 5.0), (None, 0.3)])
def test_realtime_agents_all_gone_brake_and_end_the_run_only_after_the_lost_timeout(
    sessions: tuple[zenoh.Session, zenoh.Session],
    tmp_path: Path,
    absent_s: float | None,
    lost_timeout_s: float,
) -> None:
    """What a restarted router does: every token goes at once and comes back when the
    clients reconnect. Within ``lost_timeout_s`` the run goes on with every robot
    braked; agents that stay away end it (``agents_lost``) after it."""
    sim_session, agent_session = sessions
    scenario = line_scenario(2)
    velocity = {"r0": (0.1, 0.0), "r1": (0.0, -0.1)}
    moving = constant(scenario, velocity, {})
    agents: FakeAgents
    gone_at: list[int] = []

    def respond(tick: SimTick) -> dict[str, tuple[WheelCommand, AgentStatus]]:
        if tick.tick == 10 and not gone_at:
            gone_at.append(tick.tick)
            for robot in scenario.robot_ids:
                agents.drop(robot)
            if absent_s is not None:
                threading.Timer(
                    absent_s, lambda: [agents.rejoin(r) for r in scenario.robot_ids]
                ).start()
        return moving(tick) if len(agents.tokens) == 2 else {}

    agents = FakeAgents(agent_session, scenario, respond, realtime=True, swarm=SWARM)
    config = SimConfig(dt_s=0.05, max_steps=60)
    try:
        opts = options(tmp_path, clock="realtime", lost_timeout_s=lost_timeout_s)
        report, took = run_in_thread(SimulatorProcess(scenario, config, opts, sim_session))
    finally:
        agents.close()
    assert not agents.errors
    positions = Trajectory.load(tmp_path / "trajectory.npz").positions
    still = np.isclose(np.diff(positions, axis=0), 0.0, atol=1e-15).all(axis=(1, 2))
    if absent_s is None:
        assert report.end_reason == "agents_lost"
        assert report.ticks < 60 and took < RUN_TIMEOUT_S
        # The steps after the tokens went: braked, until the run gave up on the agents.
        assert still[12:].all() and still[12:].size >= int(lost_timeout_s / 0.05) - 2
    else:
        assert report.end_reason == "max_steps" and report.ticks == 60
        # Braked while gone (0.6 s = 12 ticks; a few for the tokens to travel), moving
        # again after.
        assert still[10:40].sum() >= 6
        assert not still[-5:].any()


def test_realtime_run_keeps_the_rate_and_measures_latency(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    sim_session, agent_session = sessions
    scenario = line_scenario(2)
    velocity = {"r0": (0.1, 0.0), "r1": (0.0, -0.1)}
    agents = FakeAgents(
        agent_session,
        scenario,
        swarm=SWARM,
        respond=constant(scenario, velocity, {}),
        realtime=True,
    )
    config = SimConfig(dt_s=0.05, max_steps=20)
    try:
        opts = options(tmp_path, clock="realtime")
        report, _ = run_in_thread(SimulatorProcess(scenario, config, opts, sim_session))
    finally:
        agents.close()
    assert not agents.errors
    assert report.ticks == 20
    assert report.end_reason == "max_steps"
    # Wall-clock bounds that hold on a loaded machine yet fail on a broken clock. The
    # schedule is drift-free and never fires early, so the rate cannot exceed 1/dt
    # (a clock that does not wait, or bursts to catch up, runs faster). Without an
    # overrun (a tick more than half a period late) the 20 ticks took at most 20.5
    # periods; a stall of the loaded machine makes overruns, after which the schedule
    # shifts instead of bursting and the rate drops, but never below half of 1/dt
    # unless the loop waits for something it should not (it was rel=0.1 around 1/dt:
    # one 0.15 s stall made 17 Hz and a failure).
    nominal_hz = 1.0 / config.dt_s
    assert report.tick_rate_hz <= nominal_hz * 1.01
    if report.overruns == 0:
        assert report.tick_rate_hz >= nominal_hz * 20 / 20.5 * 0.99
    assert report.tick_rate_hz >= 0.5 * nominal_hz
    assert report.latency_median_s is not None and report.latency_median_s > 0
    assert report.latency_p99_s is not None and report.latency_p99_s >= report.latency_median_s
    # The fake agents answer in their Zenoh callback (about 1 ms): the median command
    # comes back within the period. A median ignores the occasional stall.
    assert report.latency_median_s < config.dt_s
    # Most ticks are on time and apply a fresh command. A stall costs a few ticks
    # (both robots miss each tick it spans), so only "most" holds under load; a stale
    # or missing command on every tick (40) fails (it was <= 4 missed, <= 2 overruns).
    assert report.missed_ticks < 2 * 20 // 2
    assert report.overruns < 20 // 2
    assert report.timeouts == 0
    trajectory = Trajectory.load(tmp_path / "trajectory.npz")
    assert trajectory.config["clock"] == "realtime"
    steps = np.diff(trajectory.positions, axis=0)
    # The realtime world runs on the wall clock (recorded), ticks about dt apart.
    elapsed = np.diff(trajectory.times_s)
    assert np.all(elapsed > 0.0) and np.median(elapsed) == pytest.approx(config.dt_s, rel=0.1)
    v = np.array([velocity["r0"], velocity["r1"]])[None, :, :] * elapsed[:, None, None]
    # A command acts from the moment it arrives (real wheels do not wait for a tick):
    # each step is the command over the part of the step after it arrived, and a brake
    # before it, so a fraction in [0, 1] of a whole step along the command.
    fraction = (steps * v).sum(axis=2) / (v * v).sum(axis=2)
    np.testing.assert_allclose(steps, fraction[..., None] * v, atol=1e-12)
    assert np.all((fraction >= -1e-12) & (fraction <= 1.0 + 1e-12))
    moved = np.isclose(fraction, 1.0, atol=1e-12)
    # Only the step in which each robot's first command arrived is partial.
    assert moved.sum() >= 2 * 20 - report.missed_ticks - 2


def test_start_timeout_returns_1_from_the_cli(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    sim_session, _ = sessions
    parser = argparse.ArgumentParser()
    simulator_cli.add_arguments(parser)
    args = parser.parse_args(["--swarm", SWARM, "--start-timeout", "0.3", "--clock", "lockstep"])
    assert args.clock == "lockstep" and args.tick_timeout == 2.0
    args.out = tmp_path / "out"
    began = time.monotonic()
    code = simulator_cli.serve(args, line_scenario(2), SimConfig(), sim_session)
    assert code == 1
    # Gave up after its 0.3 s; the bound leaves a loaded machine slack (it was 3 s) and
    # still fails a start timeout ignored or read as the 60 s default.
    assert time.monotonic() - began < 0.3 + 5.0
    saved = json.loads((args.out / "sim_report.json").read_text())
    assert saved["started"] is False and saved["end_reason"] == "start_timeout"
    assert not (args.out / "trajectory.npz").exists()


def test_stop_event_ends_the_wait_for_agents(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    sim_session, _ = sessions
    stop = threading.Event()
    timer = threading.Timer(0.2, stop.set)
    timer.start()
    try:
        process = SimulatorProcess(line_scenario(1), SimConfig(), options(None), sim_session)
        report, took = run_in_thread(process, stop)
    finally:
        timer.cancel()
    assert report.end_reason == "stopped" and not report.started and report.ticks == 0
    # Stopped at 0.2 s, not at the 10 s start timeout (the bound was 2 s).
    assert took < options(None).start_timeout_s / 2


@pytest.mark.parametrize(
    "overrides",
    [
        {"swarm": "a/b"},
        {"clock": "fast"},
        {"tick_timeout_s": 0.0},
        {"start_timeout_s": float("nan")},
        {"tick_timeout_s": True},
    ],
)
def test_options_are_validated(overrides: dict[str, Any]) -> None:
    with pytest.raises(InvalidParameterError):
        SimulatorOptions(**{"swarm": SWARM, **overrides})


@pytest.mark.parametrize("wheel_timeout_s", [0.2, 100.0])
def test_realtime_driver_watchdog_stops_a_robot_whose_commands_stop(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path, wheel_timeout_s: float
) -> None:
    """r1's agent stays alive but goes silent after tick 5: its last command would hold
    forever without the watchdog; with it, r1 stops ``wheel_timeout_s`` later."""
    sim_session, agent_session = sessions
    scenario = line_scenario(2)
    velocity = {"r0": (0.1, 0.0), "r1": (0.1, 0.0)}
    responder = constant(scenario, velocity, {"r1": 5})
    agents = FakeAgents(agent_session, scenario, swarm=SWARM, respond=responder, realtime=True)
    config = SimConfig(dt_s=0.05, max_steps=30)
    try:
        opts = options(tmp_path, clock="realtime", wheel_timeout_s=wheel_timeout_s)
        report, _ = run_in_thread(SimulatorProcess(scenario, config, opts, sim_session))
    finally:
        agents.close()
    assert not agents.errors
    trajectory = Trajectory.load(tmp_path / "trajectory.npz")
    moved = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=2) > 0
    if wheel_timeout_s < 1.0:
        assert report.watchdog_stops > 0
        assert not moved[-10:, 1].any()  # r1 stopped well before the end
        # r0, still commanding, did not: it moves on most of those steps (a stall of the
        # agents' callbacks longer than the 0.2 s watchdog on a loaded machine brakes it
        # for a step or two, as it would a real robot).
        assert moved[-10:, 0].sum() > 5
    else:
        assert report.watchdog_stops == 0
        assert moved[-10:, 1].all()  # the stale command kept r1 going
