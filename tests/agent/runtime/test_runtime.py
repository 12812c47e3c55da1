"""The agent runtime over real Zenoh sessions (loopback), driven by a stand-in simulator."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from cbfswarm import wire
from cbfswarm.agent.pipeline import RobotController
from cbfswarm.agent.runtime import Agent, AgentOptions
from cbfswarm.sim.runner import SimConfig
from tests.support.messages import pose
from tests.support.waiting import until
from tests.support.zenoh import Inbox, put_until_acked, session_pair

SWARM = "t"


@pytest.mark.asyncio
@pytest.mark.parametrize("responsibility", ["adaptive", "half"])
async def test_lockstep_agent_answers_ticks_with_the_pipeline_command(
    responsibility: str,
) -> None:
    config = SimConfig(filter="local", gamma_per_s=1.0, responsibility=responsibility)  # type: ignore[arg-type]
    with session_pair() as (agent_session, sim, _):
        wheels = Inbox(wire.WheelCommand.decode)
        acks = Inbox(wire.GoalAck.decode)
        statuses = Inbox(wire.AgentStatus.decode)
        subs = [
            sim.declare_subscriber(wire.wheels_key(SWARM, "r0"), wheels),
            sim.declare_subscriber(wire.goal_ack_key(SWARM, "r0"), acks),
            sim.declare_subscriber(wire.status_key(SWARM, "r0"), statuses),
        ]
        agent = Agent(AgentOptions("r0", SWARM, clock="lockstep"), config, agent_session)
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            goal = wire.Goal(
                robot="r0", x_m=1.0, y_m=0.0, heading_rad=None, stamp_s=1.0, issuer="test"
            )
            await until(
                lambda: put_until_acked(sim, wire.goal_key(SWARM, goal.robot), goal.encode(), acks)
            )
            assert acks.items[-1].accepted
            # Idle heartbeat carries the goal (the simulator waits for it before tick 0).
            await asyncio.to_thread(statuses.wait_for, lambda s: s.goal_x_m == 1.0)
            poses = (pose("r0", 0.0, 0.0, tick=0), pose("r1", 0.4, 0.05, tick=0))
            sim.put(
                wire.sim_tick_key(SWARM),
                wire.SimTick(tick=0, sim_time_s=0.0, stamp_s=time.time(), poses=poses).encode(),
            )
            command = await asyncio.to_thread(wheels.wait_for, lambda c: c.tick == 0)
            controller = RobotController(config)
            if responsibility == "half":
                expected = controller.step(
                    np.zeros(2), 0.0, np.array([1.0, 0.0]), np.array([[0.4, 0.05]])
                )
            else:  # tick 0: a new pair, nothing to wait for
                expected, _ = controller.step_shared(
                    0, np.zeros(2), 0.0, np.array([1.0, 0.0]), ("r1",), np.array([[0.4, 0.05]]), {}
                )
            assert command.vx_mps == expected.safe[0] and command.vy_mps == expected.safe[1]
            status = await asyncio.to_thread(
                statuses.wait_for, lambda s: s.tick == 0 and s.filter_status == "optimal"
            )
            assert status.safe_vx_mps == expected.safe[0]
            assert status.x_m == 0.0 and status.neighbors_seen == 1
        finally:
            stop.set()
            report = await asyncio.wait_for(task, 5.0)
        # Shutdown brakes: the last command is all zeros.
        last = await asyncio.to_thread(
            wheels.wait_for, lambda c: c.tick is None and c.vx_mps == 0.0
        )
        assert last.left == 0.0 and last.right == 0.0 and last.v_mps == 0.0
        assert report.steps == 1 and report.goals_accepted >= 1
        for sub in subs:
            sub.undeclare()


@pytest.mark.asyncio
async def test_bad_goal_is_rejected_and_garbage_is_counted() -> None:
    with session_pair() as (agent_session, tool, _):
        acks = Inbox(wire.GoalAck.decode)
        sub = tool.declare_subscriber(wire.goal_ack_key(SWARM, "r0"), acks)
        agent = Agent(
            AgentOptions("r0", SWARM, clock="realtime", arena_half_size_m=5.0),
            SimConfig(),
            agent_session,
        )
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            far = wire.Goal(
                robot="r0", x_m=50.0, y_m=0.0, heading_rad=None, stamp_s=2.0, issuer="test"
            )
            await until(
                lambda: put_until_acked(tool, wire.goal_key(SWARM, far.robot), far.encode(), acks)
            )
            assert not acks.items[-1].accepted and "outside the arena" in acks.items[-1].reason
            tool.put(wire.pose_key(SWARM, "r1"), b"\x00garbage")
            tool.put(
                wire.pose_key(SWARM, "r2"), pose("r9", 0.0, 0.0).encode()
            )  # key/payload mismatch
            await until(lambda: agent.report.decode_errors >= 2)
            assert agent.neighbors.robots() == ()
        finally:
            stop.set()
            await asyncio.wait_for(task, 5.0)
            sub.undeclare()


@pytest.mark.asyncio
async def test_realtime_agent_drives_from_latest_pose() -> None:
    config = SimConfig(gamma_per_s=1.0, dt_s=0.05)
    with session_pair() as (agent_session, sim, _):
        wheels = Inbox(wire.WheelCommand.decode)
        acks = Inbox(wire.GoalAck.decode)
        subs = [
            sim.declare_subscriber(wire.wheels_key(SWARM, "r0"), wheels),
            sim.declare_subscriber(wire.goal_ack_key(SWARM, "r0"), acks),
        ]
        agent = Agent(AgentOptions("r0", SWARM, clock="realtime"), config, agent_session)
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            goal = wire.Goal(
                robot="r0", x_m=0.0, y_m=1.0, heading_rad=None, stamp_s=3.0, issuer="test"
            )
            await until(
                lambda: put_until_acked(sim, wire.goal_key(SWARM, goal.robot), goal.encode(), acks)
            )
            stamp = time.time()
            sim.put(wire.pose_key(SWARM, "r0"), pose("r0", 0.0, 0.0, tick=7, stamp=stamp).encode())
            command = await asyncio.to_thread(wheels.wait_for, lambda c: c.tick == 7)
            assert command.pose_stamp_s == stamp
            assert command.vy_mps == pytest.approx(0.2) and command.vx_mps == 0.0
        finally:
            stop.set()
            await asyncio.wait_for(task, 5.0)
            for sub in subs:
                sub.undeclare()


@pytest.mark.asyncio
async def test_central_mode_brakes_and_counts_without_an_answer() -> None:
    config = SimConfig(filter="central", gamma_per_s=1.0)
    with session_pair() as (agent_session, sim, _):
        wheels = Inbox(wire.WheelCommand.decode)
        desired = Inbox(wire.DesiredVelocity.decode)
        statuses = Inbox(wire.AgentStatus.decode)
        subs = [
            sim.declare_subscriber(wire.wheels_key(SWARM, "r0"), wheels),
            sim.declare_subscriber(wire.desired_key(SWARM, "r0"), desired),
            sim.declare_subscriber(wire.status_key(SWARM, "r0"), statuses),
        ]
        options = AgentOptions("r0", SWARM, clock="lockstep", central_timeout_s=0.3)
        agent = Agent(options, config, agent_session)
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            await asyncio.to_thread(statuses.wait_for, lambda s: s.filter_status == "idle")
            poses = (pose("r0", 0.0, 0.0, tick=0), pose("r1", 0.5, 0.0, tick=0))
            tick = wire.SimTick(tick=0, sim_time_s=0.0, stamp_s=time.time(), poses=poses)
            sim.put(wire.sim_tick_key(SWARM), tick.encode())
            asked = await asyncio.to_thread(desired.wait_for, lambda d: d.tick == 0)
            assert (asked.vx_mps, asked.vy_mps) == (0.0, 0.0)  # no goal yet: hold position
            command = await asyncio.to_thread(wheels.wait_for, lambda c: c.tick == 0)
            assert command.vx_mps == 0.0 and command.vy_mps == 0.0
            status = await asyncio.to_thread(
                statuses.wait_for, lambda s: s.tick == 0 and s.filter_status != "idle"
            )
            assert status.filter_status == "no_answer" and "no safe velocity" in (
                status.last_error or ""
            )
            assert agent.report.central_timeouts == 1
        finally:
            stop.set()
            await asyncio.wait_for(task, 5.0)
            for sub in subs:
                sub.undeclare()


class _JumpOnce:
    """A clock watch that reports one jump, then none (the agent's reaction is tested
    here; ClockWatch itself in tests/agent/test_timing.py)."""

    def __init__(self) -> None:
        self.armed = False
        """Set once the test listens for sure (a goal was acknowledged): a jump at the
        very first step, before the status subscription reached the agent, went unseen."""
        self.calls = 0

    def jump_s(self, now_monotonic_s: float, now_wall_s: float) -> float | None:
        if not self.armed:
            return None
        self.calls += 1
        return 0.5 if self.calls == 1 else None


@pytest.mark.asyncio
async def test_realtime_commands_expire_and_a_late_step_brakes_instead() -> None:
    """Issue 22: each realtime command carries its deadline (own pose stamp + hold); a
    pose already older than the hold time gives no command but a brake (``overrun``),
    and a wall-clock jump brakes for that step (``clock_jump``)."""
    config = SimConfig(gamma_per_s=1.0, dt_s=0.05, command_hold_s=0.2)
    with session_pair() as (agent_session, sim, _):
        wheels = Inbox(wire.WheelCommand.decode)
        acks = Inbox(wire.GoalAck.decode)
        statuses = Inbox(wire.AgentStatus.decode)
        subs = [
            sim.declare_subscriber(wire.wheels_key(SWARM, "r0"), wheels),
            sim.declare_subscriber(wire.goal_ack_key(SWARM, "r0"), acks),
            sim.declare_subscriber(wire.status_key(SWARM, "r0"), statuses),
        ]
        agent = Agent(AgentOptions("r0", SWARM, clock="realtime"), config, agent_session)
        jumps = _JumpOnce()
        agent.gate.clock_watch = jumps  # type: ignore[assignment]
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            goal = wire.Goal(
                robot="r0", x_m=0.0, y_m=1.0, heading_rad=None, stamp_s=3.0, issuer="test"
            )
            await until(
                lambda: put_until_acked(sim, wire.goal_key(SWARM, goal.robot), goal.encode(), acks)
            )
            await asyncio.to_thread(statuses.wait_for, lambda s: True)
            jumps.armed = True
            await asyncio.to_thread(statuses.wait_for, lambda s: s.filter_status == "clock_jump")
            assert agent.report.clock_jumps == 1
            old = time.time() - 0.3  # older than the hold, younger than the pose timeout
            sim.put(wire.pose_key(SWARM, "r0"), pose("r0", 0.0, 0.0, tick=7, stamp=old).encode())
            status = await asyncio.to_thread(
                statuses.wait_for, lambda s: s.filter_status == "overrun"
            )
            assert "deadline" in (status.last_error or "")
            assert agent.report.overrun_steps >= 1
            assert not any(c.tick == 7 for c in wheels.items)  # no command from it
            brake = wheels.items[-1]
            assert (brake.vx_mps, brake.vy_mps, brake.v_mps) == (0.0, 0.0, 0.0)
            stamp = time.time()
            sim.put(wire.pose_key(SWARM, "r0"), pose("r0", 0.0, 0.0, tick=8, stamp=stamp).encode())
            command = await asyncio.to_thread(wheels.wait_for, lambda c: c.tick == 8)
            assert command.valid_until_s == pytest.approx(stamp + 0.2, abs=1e-9)
            assert command.vy_mps == pytest.approx(0.2)
        finally:
            stop.set()
            await asyncio.wait_for(task, 5.0)
            for sub in subs:
                sub.undeclare()
