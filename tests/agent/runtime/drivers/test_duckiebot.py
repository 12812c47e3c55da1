"""The Duckiebot wheel driver against a real DTPS node that plays the robot on 127.0.0.1.

The stand-in robot (tests/support/dtps_robot.py) is a dtps-http server exposing the topic
duckietown-sdk's motors driver pushes to; the driver under test is the real SDK client.
What a real DB21 adds (its 1 s wheel watchdog, the motors themselves, mDNS names) is not
played here.
"""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from cbfswarm import wire
from cbfswarm.agent.mapper import WheelCalibration, unicycle_to_wheels
from cbfswarm.agent.pipeline import RobotController
from cbfswarm.agent.runtime import Agent, AgentOptions
from cbfswarm.agent.runtime.drivers.base import CommandWatchdog, DriveCommand
from cbfswarm.agent.runtime.drivers.duckiebot import (
    EXTRA_INSTALL,
    ROBOT_SIDE_STOP_S,
    DuckiebotConnection,
    DuckiebotWheelDriver,
    kinematics_calibration_path,
    load_kinematics_calibration,
)
from cbfswarm.cli import main
from cbfswarm.errors import ConfigError, MissingExtraError, RobotUnreachableError
from cbfswarm.sim.runner import SimConfig
from cbfswarm.wire.session import free_tcp_port, open_session
from tests.support.dtps_robot import DtpsRobot, PwmSample
from tests.support.messages import pose
from tests.support.waiting import until, wait_until
from tests.support.zenoh import Inbox, session_pair

VEHICLE = "duckie7"
CALIBRATION = WheelCalibration(
    baseline_m=0.102, radius_m=0.0335, k=27.0, gain=0.9, trim=0.05, limit=0.8
)
# What the Duckiebot calibration procedure writes (dt-car-interface format).
CALIBRATION_YAML = """\
baseline: 0.102
calibration_time: 2024-03-02-10-11-12
gain: 0.9
k: 27.0
limit: 0.8
radius: 0.0335
trim: 0.05
"""


def wheel_command(v_mps: float, omega_radps: float) -> wire.WheelCommand:
    return wire.WheelCommand(
        robot="r0",
        stamp_s=time.time(),
        left=0.0,  # the driver recomputes the duty cycles from (v, omega)
        right=0.0,
        v_mps=v_mps,
        omega_radps=omega_radps,
    )


def fast_connection(port: int, **overrides: float) -> DuckiebotConnection:
    settings: dict[str, float] = {
        "probe_timeout_s": 1.0,
        "connect_attempts": 20,
        "backoff_initial_s": 0.1,
        "backoff_max_s": 0.4,
        "monitor_period_s": 0.2,
    }
    settings.update(overrides)
    return DuckiebotConnection("127.0.0.1", port, vehicle=VEHICLE, **settings)  # type: ignore[arg-type]


def last_is(left: float, right: float):
    return lambda samples: bool(samples) and (samples[-1].left, samples[-1].right) == (left, right)


def send_until_received(
    driver: DuckiebotWheelDriver, robot: DtpsRobot, v_mps: float, omega_radps: float
) -> PwmSample:
    """Send ``(v, omega)`` at 10 Hz (as an agent does) until the robot got exactly it."""
    expected = unicycle_to_wheels(v_mps, omega_radps, driver.calibration)
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        driver.send(wheel_command(v_mps, omega_radps))
        try:
            return robot.wait_for(last_is(expected.left, expected.right), 0.1)[-1]
        except AssertionError:
            continue
    raise AssertionError(f"({v_mps}, {omega_radps}) never arrived; got {robot.samples[-3:]}")


@pytest.fixture
def robot() -> Iterator[DtpsRobot]:
    with DtpsRobot(VEHICLE, free_tcp_port()) as stand_in:
        yield stand_in


@pytest.fixture
def driver(robot: DtpsRobot) -> Iterator[DuckiebotWheelDriver]:
    wheels = DuckiebotWheelDriver("r0", fast_connection(robot.port), CALIBRATION)
    try:
        robot.wait_for(last_is(0.0, 0.0))  # the driver brakes first thing after start()
        yield wheels
    finally:
        wheels.close()


# --------------------------------------------------------------------------- calibration


def test_calibration_yaml_of_a_duckiebot_loads(tmp_path: Path) -> None:
    path = tmp_path / f"{VEHICLE}.yaml"
    path.write_text(CALIBRATION_YAML)
    assert load_kinematics_calibration(path) == CALIBRATION


def test_calibration_yaml_missing_keys_keep_duckietown_defaults(tmp_path: Path) -> None:
    path = tmp_path / "partial.yaml"
    path.write_text("gain: 1.2\ntrim: -0.1\nv_max: 0.5\nomega_max: 4.0\n")
    calibration = load_kinematics_calibration(path)
    default = WheelCalibration()
    assert (calibration.gain, calibration.trim) == (1.2, -0.1)
    assert (calibration.v_max_mps, calibration.omega_max_radps) == (0.5, 4.0)
    assert (calibration.baseline_m, calibration.radius_m, calibration.k) == (
        default.baseline_m,
        default.radius_m,
        default.k,
    )


def test_calibration_path_is_the_robots_config_dir() -> None:
    assert kinematics_calibration_path("autobot01") == Path(
        "/data/config/calibrations/kinematics/autobot01.yaml"
    )


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "cannot read calibration file"),
        ("gain: [1, 2\n", "not valid YAML"),
        ("- 1\n- 2\n", "must be a mapping"),
        ("gain: fast\n", "gain must be a number"),
        ("gain: .nan\n", "gain must be finite"),
        ("gain: true\n", "gain must be a number"),
        ("gain: 1.0\ntrim: 1.0\n", "|trim| < gain"),
        ("limit: 1.5\n", "must be <= 1"),
        ("radius: -0.03\n", "radius_m"),
    ],
)
def test_bad_calibration_file_is_a_clear_config_error(
    tmp_path: Path, content: str | None, message: str
) -> None:
    path = tmp_path / "bad.yaml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ConfigError, match="calibration file") as raised:
        load_kinematics_calibration(path)
    assert message in str(raised.value) and str(path) in str(raised.value)


# --------------------------------------------------------------------------- the wire


@pytest.mark.parametrize(
    ("v_mps", "omega_radps"),
    [(0.2, 0.0), (0.1, 1.5), (0.0, -2.0), (-0.15, 0.4), (0.9, 6.0)],  # last one saturates
)
def test_commands_arrive_as_the_kinematics_of_v_and_omega(
    driver: DuckiebotWheelDriver, robot: DtpsRobot, v_mps: float, omega_radps: float
) -> None:
    sample = send_until_received(driver, robot, v_mps, omega_radps)
    expected = unicycle_to_wheels(v_mps, omega_radps, CALIBRATION)
    assert (sample.left, sample.right) == (expected.left, expected.right)
    assert abs(sample.left) <= CALIBRATION.limit and abs(sample.right) <= CALIBRATION.limit
    assert driver.last_duty == (expected.left, expected.right)
    assert robot.errors == []


def test_consecutive_commands_arrive_in_order(
    driver: DuckiebotWheelDriver, robot: DtpsRobot
) -> None:
    """At an agent's 10 Hz every command goes out (the SDK needs a wake-up per publish)."""
    sequence = [(0.05 * i, 0.3 * i) for i in range(1, 11)]
    first = len(robot.samples)
    for v_mps, omega_radps in sequence:
        driver.send(wheel_command(v_mps, omega_radps))
        time.sleep(0.1)
    expected = [unicycle_to_wheels(v, w, CALIBRATION) for v, w in sequence]
    samples = robot.wait_for(lambda s: len(s) >= first + len(sequence))[first:]
    assert [(s.left, s.right) for s in samples] == [(e.left, e.right) for e in expected]


def test_stop_sends_zeros_and_close_brakes(driver: DuckiebotWheelDriver, robot: DtpsRobot) -> None:
    send_until_received(driver, robot, 0.2, 1.0)
    driver.stop()
    robot.wait_for(last_is(0.0, 0.0), 5.0)
    send_until_received(driver, robot, 0.2, -1.0)
    before = len(robot.samples)
    driver.close()
    samples = robot.wait_for(lambda s: len(s) > before and last_is(0.0, 0.0)(s), 5.0)
    assert all((s.left, s.right) == (0.0, 0.0) for s in samples[before:])
    # A closed driver drops commands instead of raising.
    driver.send(wheel_command(0.3, 0.0))
    assert driver.link.failed_sends == 1
    # Nothing to wait for but time: no barrier can pass a closed driver, so watch for
    # three of an agent's periods that nothing arrives.
    time.sleep(0.3)
    assert (robot.samples[-1].left, robot.samples[-1].right) == (0.0, 0.0)


def test_the_watchdog_brakes_a_command_past_its_deadline(
    driver: DuckiebotWheelDriver, robot: DtpsRobot
) -> None:
    """Issue 22: a stream of commands, each valid 0.3 s, drives on; when the stream stops
    (the agent froze, its loop stalled) the wheels get zeros at the last deadline, not
    at the robot's own 1 s stop."""
    moving = unicycle_to_wheels(0.1, 0.5, CALIBRATION)
    first = len(robot.samples)
    for _ in range(8):
        last_deadline = time.time() + 0.3
        driver.send(DriveCommand(0.1, 0.5, valid_until_s=last_deadline))
        time.sleep(0.1)
    samples = robot.wait_for(lambda s: len(s) > first and last_is(0.0, 0.0)(s), 5.0)
    streamed = samples[first:-1]
    assert streamed and all((s.left, s.right) == (moving.left, moving.right) for s in streamed)
    zero = samples[-1]
    # Not before the deadline; within a loaded machine's scheduling slack after it.
    assert last_deadline - 0.02 <= zero.t_s <= last_deadline + 0.7, (zero.t_s, last_deadline)
    assert driver.watchdog.expired == 1
    # A command without a deadline (stop, lockstep) disarms it: nothing more is sent.
    before = len(robot.samples)
    driver.stop()
    robot.wait_for(lambda s: len(s) > before and last_is(0.0, 0.0)(s), 5.0)
    count = len(robot.samples)
    time.sleep(0.5)
    assert len(robot.samples) == count and driver.watchdog.expired == 1


def test_the_watchdog_alone_calls_its_brake_once_per_expired_command() -> None:
    braked: list[float] = []
    watchdog = CommandWatchdog(lambda: braked.append(time.time()))
    try:
        watchdog.arm(time.time() + 0.2)
        moved_to = time.time() + 0.4
        watchdog.arm(moved_to)  # a newer command: the deadline moves
        wait_until(lambda: bool(braked), 5.0, "the watchdog braked")
        assert braked[0] >= moved_to - 0.02
        time.sleep(0.3)
        assert len(braked) == 1 and watchdog.expired == 1
        watchdog.arm(time.time() + 0.1)
        watchdog.disarm()  # stopped meanwhile: nothing expires
        time.sleep(0.3)
        assert len(braked) == 1
    finally:
        watchdog.close()


def test_a_duckiebot_counts_on_its_own_stop_for_a_frozen_agent(
    driver: DuckiebotWheelDriver,
) -> None:
    assert driver.motion_horizon_s(0.1) == ROBOT_SIDE_STOP_S
    assert driver.motion_horizon_s(2.0) == 2.0


# --------------------------------------------------------------------------- unreachable


def test_unreachable_robot_at_start_is_a_clear_error_after_bounded_retries() -> None:
    port = free_tcp_port()  # nothing listens there
    connection = DuckiebotConnection(
        "127.0.0.1", port, vehicle=VEHICLE, connect_attempts=3, backoff_initial_s=0.1
    )
    started = time.monotonic()
    with pytest.raises(RobotUnreachableError) as raised:
        DuckiebotWheelDriver("r0", connection)
    elapsed_s = time.monotonic() - started
    error = raised.value
    assert (error.host, error.port, error.attempts) == ("127.0.0.1", port, 3)
    assert f"127.0.0.1:{port} unreachable after 3 attempt(s)" in str(error)
    assert "Connection refused" in error.reason
    assert elapsed_s < 0.1 + 0.2 + 3 * 1.0 + 2.0  # two backoffs, three probe timeouts


def test_wrong_vehicle_name_is_reported_as_such(robot: DtpsRobot) -> None:
    connection = DuckiebotConnection(
        "127.0.0.1", robot.port, vehicle="someone-else", connect_attempts=1
    )
    with pytest.raises(RobotUnreachableError, match=r"404.*wrong vehicle name"):
        DuckiebotWheelDriver("r0", connection)


def test_lost_robot_is_counted_not_raised_and_the_link_comes_back(robot: DtpsRobot) -> None:
    driver = DuckiebotWheelDriver("r0", fast_connection(robot.port), CALIBRATION)
    try:
        send_until_received(driver, robot, 0.1, 0.5)
        robot.stop()
        deadline = time.monotonic() + 10.0
        while driver.connected:  # an agent keeps commanding at 10 Hz meanwhile
            assert time.monotonic() < deadline, "the driver never noticed the lost robot"
            driver.send(wheel_command(0.1, 0.5))
            time.sleep(0.1)
        for _ in range(5):
            driver.send(wheel_command(0.1, 0.5))
            driver.stop()  # braking attempts keep going, and do not raise either
        assert driver.link.link_losses == 1
        assert driver.link.failed_sends >= 10
        assert driver.last_error is not None and "unreachable" in driver.last_error
        assert any("lost robot duckie7" in event for event in driver.link.history)
        robot.start()
        send_until_received(driver, robot, 0.2, -0.5)
        assert driver.connected and driver.link.reconnects == 1
    finally:
        driver.close()


def test_missing_sdk_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    # Make the SDK unimportable, as in an install without the extra.
    monkeypatch.setitem(sys.modules, "duckietown.sdk.robots.duckiebot", None)
    with pytest.raises(MissingExtraError) as raised:
        DuckiebotWheelDriver("r0", DuckiebotConnection("127.0.0.1", 1))
    assert raised.value.extra == "duckiebot" and EXTRA_INSTALL in str(raised.value)


# --------------------------------------------------------------------------- end to end


def _status_of_tick(k: int) -> Callable[[wire.AgentStatus], bool]:
    return lambda status: status.tick == k


def _tick(k: int, x: float, y: float, theta: float) -> bytes:
    own = pose("r0", x, y, k, theta=theta)
    return wire.SimTick(tick=k, sim_time_s=0.1 * k, stamp_s=time.time(), poses=(own,)).encode()


@pytest.mark.asyncio
async def test_agent_drives_the_dtps_robot_and_survives_losing_it(robot: DtpsRobot) -> None:
    config = SimConfig(filter="local", dynamics="unicycle", gamma_per_s=1.0)
    swarm = "t"
    driver = await asyncio.to_thread(
        DuckiebotWheelDriver, "r0", fast_connection(robot.port), CALIBRATION
    )
    with session_pair() as (agent_session, sim, _):
        acks = Inbox(wire.GoalAck.decode)
        statuses = Inbox(wire.AgentStatus.decode)
        subs = [
            sim.declare_subscriber(wire.goal_ack_key(swarm, "r0"), acks),
            sim.declare_subscriber(wire.status_key(swarm, "r0"), statuses),
        ]
        agent = Agent(AgentOptions("r0", swarm, clock="lockstep"), config, agent_session, driver)
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            goal = wire.Goal(
                robot="r0", x_m=1.0, y_m=0.5, heading_rad=None, stamp_s=1.0, issuer="test"
            )

            def acked() -> bool:
                if not acks.items:
                    sim.put(wire.goal_key(swarm, "r0"), goal.encode())
                return bool(acks.items)

            await until(acked)
            await asyncio.to_thread(statuses.wait_for, lambda s: s.goal_x_m == 1.0)
            sim.put(wire.sim_tick_key(swarm), _tick(0, 0.0, 0.0, 0.3))
            # The agent certifies what this robot's wheels execute (its calibration).
            expected = RobotController(config, execute=driver.executed).step(
                np.zeros(2), 0.3, np.array([1.0, 0.5]), np.zeros((0, 2))
            )
            assert expected.v_mps > 0 and expected.omega_radps != 0
            left, right = driver.duty_cycles(expected.v_mps, expected.omega_radps)
            await asyncio.to_thread(robot.wait_for, last_is(left, right))
            default = unicycle_to_wheels(expected.v_mps, expected.omega_radps)
            assert (left, right) != (default.left, default.right)  # the robot's calibration

            # The robot goes away: the agent keeps answering ticks, counts, does not crash.
            await asyncio.to_thread(robot.stop)
            await until(lambda: not driver.connected)
            for k in range(1, 4):
                sim.put(wire.sim_tick_key(swarm), _tick(k, 0.0, 0.0, 0.3))
                await asyncio.to_thread(statuses.wait_for, _status_of_tick(k))
            assert not task.done()
            assert driver.link.failed_sends >= 3

            await asyncio.to_thread(robot.start)
            await until(lambda: driver.connected)
            await asyncio.to_thread(robot.wait_for, last_is(0.0, 0.0))  # brake on reconnect
        finally:
            stop.set()
            await asyncio.wait_for(task, 10.0)
            for sub in subs:
                sub.undeclare()
    # Shutdown braked: the robot's last command is zero duty cycles.
    await asyncio.to_thread(robot.wait_for, last_is(0.0, 0.0))
    assert not driver._monitor.is_alive()


# --------------------------------------------------------------------------- command line


def test_cli_refuses_the_duckiebot_driver_for_single_integrators(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["agent", "--id", "r0", "--driver", "duckiebot"]) == 2
    assert "needs --dynamics unicycle" in capsys.readouterr().err


def test_cli_refuses_robot_flags_without_the_duckiebot_driver(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["agent", "--id", "r0", "--robot-host", "db.local"]) == 2
    assert "--robot-host only apply with --driver duckiebot" in capsys.readouterr().err


def test_cli_reports_a_bad_calibration_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "db.yaml"
    path.write_text("gain: 1.0\ntrim: 2.0\n")
    flags = ["--driver", "duckiebot", "--dynamics", "unicycle", "--calibration", str(path)]
    assert main(["agent", "--id", "r0", *flags]) == 2
    err = capsys.readouterr().err
    assert f"calibration file {path}" in err and "|trim| < gain" in err


def test_cli_reports_an_unreachable_robot_and_exits(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_tcp_port()
    flags = ["--driver", "duckiebot", "--dynamics", "unicycle", "--robot-host", "127.0.0.1"]
    started = time.monotonic()
    assert main(["agent", "--id", "r0", *flags, "--robot-port", str(port)]) == 2
    assert time.monotonic() - started < 20.0
    err = capsys.readouterr().err
    assert f"robot at 127.0.0.1:{port} unreachable after 5 attempt(s)" in err


def test_cli_agent_process_drives_the_dtps_robot(robot: DtpsRobot, tmp_path: Path) -> None:
    """`cbfswarm agent --driver duckiebot` as its own process: brakes while it has no pose,
    drives with the calibration once poses and a goal come, brakes on SIGTERM."""
    calibration = tmp_path / f"{VEHICLE}.yaml"
    calibration.write_text(CALIBRATION_YAML)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    # Own file for the agent's output: a pipe nobody reads could fill up and block it.
    log_path = tmp_path / "agent.log"
    with log_path.open("w") as log_file:
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cbfswarm",
                "agent",
                "--id",
                "r0",
                "--swarm",
                "t",
                "--clock",
                "realtime",
                "--dynamics",
                "unicycle",
                "--driver",
                "duckiebot",
                "--robot-name",
                VEHICLE,
                "--robot-host",
                "127.0.0.1",
                "--robot-port",
                str(robot.port),
                "--calibration",
                str(calibration),
                "--listen",
                endpoint,
            ],
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    session = None
    try:
        robot.wait_for(last_is(0.0, 0.0), 60.0)  # idle: the agent brakes every period
        session = open_session(connect=[endpoint])
        goal = wire.Goal(robot="r0", x_m=1.0, y_m=0.0, heading_rad=None, stamp_s=1.0, issuer="test")
        first = len(robot.samples)

        def moving(samples: list[PwmSample]) -> bool:
            return any(s.left > 0.0 for s in samples[first:])

        deadline = time.monotonic() + 30.0
        while not moving(robot.samples):
            assert time.monotonic() < deadline, f"no drive command: {log_path.read_text()}"
            assert process.poll() is None, log_path.read_text()
            session.put(wire.goal_key("t", "r0"), goal.encode())
            own = pose("r0", 0.0, 0.0, source="mocap")
            session.put(wire.pose_key("t", "r0"), own.encode())
            time.sleep(0.05)
        drive = next(s for s in robot.samples[first:] if s.left > 0.0)
        # Facing the goal: omega = 0, so the wheels differ only by the calibration's trim.
        gain, trim = CALIBRATION.gain, CALIBRATION.trim
        assert drive.right / drive.left == pytest.approx((gain + trim) / (gain - trim), rel=1e-12)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30.0) == 0, log_path.read_text()
        robot.wait_for(last_is(0.0, 0.0), 5.0)
    finally:
        if session is not None:
            session.close()
        if process.poll() is None:
            process.kill()
            process.wait()
