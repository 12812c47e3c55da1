"""The agent under faults, over real Zenoh sessions: lost agents, old poses, no pose."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Callable

import numpy as np
import pytest
import zenoh

from cbfswarm import wire
from cbfswarm.agent.pipeline import RobotController
from cbfswarm.agent.rows import RowTerms
from cbfswarm.agent.runtime import Agent, AgentOptions
from cbfswarm.agent.runtime.drivers.base import DriveCommand, WheelDriver
from cbfswarm.agent.runtime.drivers.sim import SimWheelDriver
from cbfswarm.errors import DriverError
from cbfswarm.sim.runner import SimConfig
from tests.support.messages import pose
from tests.support.waiting import until
from tests.support.zenoh import Inbox, put_until_acked, session_pair

SWARM = "t"
# No deadlock rule: each step's command depends on that step's poses only. The stale-data
# rule's shares are those of half-shared rows (adaptive responsibility has its own tests
# below: its silent neighbours fall back, lost ones are taken alone the same way).
CONFIG = SimConfig(filter="local", gamma_per_s=1.0, deadlock="none", responsibility="half")
ADAPTIVE = SimConfig(filter="local", gamma_per_s=1.0, deadlock="none")
GOAL = wire.Goal(robot="r0", x_m=1.0, y_m=0.0, heading_rad=None, stamp_s=1.0, issuer="test")
NEIGHBOUR = (0.3, 0.02)  # close enough ahead that r0's row toward it binds


@contextlib.asynccontextmanager
async def running_agent(
    options: AgentOptions,
    driver: Callable[[zenoh.Session], WheelDriver] | None = None,
    config: SimConfig = CONFIG,
) -> AsyncIterator[tuple[Agent, zenoh.Session, Inbox, Inbox]]:
    """An agent with its goal acknowledged, and the other session with inboxes for its
    wheel commands and statuses (``driver`` builds its wheel driver from its session)."""
    with session_pair() as (agent_session, tool, _):
        wheels = Inbox(wire.WheelCommand.decode)
        statuses = Inbox(wire.AgentStatus.decode)
        acks = Inbox(wire.GoalAck.decode)
        subs = [
            tool.declare_subscriber(wire.wheels_key(SWARM, "r0"), wheels),
            tool.declare_subscriber(wire.status_key(SWARM, "r0"), statuses),
            tool.declare_subscriber(wire.goal_ack_key(SWARM, "r0"), acks),
        ]
        agent = Agent(
            options, config, agent_session, None if driver is None else driver(agent_session)
        )
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            await until(
                lambda: put_until_acked(tool, wire.goal_key(SWARM, GOAL.robot), GOAL.encode(), acks)
            )
            yield agent, tool, wheels, statuses
        finally:
            stop.set()
            await asyncio.wait_for(task, 5.0)
            for sub in subs:
                sub.undeclare()


V_MAX = math.sqrt(2) * CONFIG.max_speed_mps


def expected_command(share: float, neighbour_speed_mps: float = 0.0) -> np.ndarray:
    """The pipeline's command for r0 at the origin with r1 at NEIGHBOUR (age 0)."""
    return (
        RobotController(CONFIG)
        .step(
            np.zeros(2),
            0.0,
            np.array([1.0, 0.0]),
            np.array([NEIGHBOUR]),
            RowTerms(np.array([share]), None, np.array([neighbour_speed_mps])),
        )
        .safe
    )


async def tick(tool: zenoh.Session, wheels: Inbox, k: int) -> wire.WheelCommand:
    poses = (pose("r0", 0.0, 0.0, tick=k), pose("r1", *NEIGHBOUR, tick=k))
    message = wire.SimTick(tick=k, sim_time_s=k * 0.033, stamp_s=time.time(), poses=poses)
    tool.put(wire.sim_tick_key(SWARM), message.encode())
    return await asyncio.to_thread(wheels.wait_for, lambda c: c.tick == k)


@pytest.mark.asyncio
async def test_a_neighbour_whose_agent_dies_is_avoided_with_full_responsibility() -> None:
    # Lost a moment ago: r0 takes the whole row, and r1 may still coast at top speed.
    half, whole = expected_command(0.5), expected_command(1.0, V_MAX)
    assert not np.allclose(half, whole)  # the scene is one where it matters
    async with running_agent(AgentOptions("r0", SWARM, clock="lockstep")) as (
        agent,
        tool,
        wheels,
        statuses,
    ):
        token = tool.liveliness().declare_token(wire.alive_key(SWARM, "r1"))
        await until(lambda: bool(agent.neighbors.cooperative(("r1",), time.monotonic(), 0.0)[0]))
        command = await tick(tool, wheels, 0)
        assert (command.vx_mps, command.vy_mps) == (half[0], half[1])
        lost_at = time.time()
        token.undeclare()  # what Zenoh reports when r1's process dies or its lease expires
        await until(lambda: "r1" in agent.report.agents_lost)
        detection_s = agent.report.agents_lost["r1"] - lost_at
        assert 0.0 <= detection_s < 5.0
        command = await tick(tool, wheels, 1)
        assert (command.vx_mps, command.vy_mps) == (whole[0], whole[1])
        status = await asyncio.to_thread(statuses.wait_for, lambda s: s.tick == 1)
        assert status.uncooperative_neighbors == 1 and status.stale_neighbors == 0
        # It comes back: cooperative again.
        token = tool.liveliness().declare_token(wire.alive_key(SWARM, "r1"))
        await until(lambda: bool(agent.neighbors.cooperative(("r1",), time.monotonic(), 0.0)[0]))
        command = await tick(tool, wheels, 2)
        assert (command.vx_mps, command.vy_mps) == (half[0], half[1])
        # Its report says when r1 went and came back (what a rehearsal checks against
        # the time a link went down).
        events = agent.report.liveliness_events
        assert [(robot, kind) for robot, kind, _ in events] == [("r1", "lost"), ("r1", "back")]
        assert lost_at <= events[0][2] <= events[1][2] <= time.time()
        token.undeclare()


@pytest.mark.asyncio
async def test_a_robot_without_an_agent_counts_as_uncooperative_after_the_grace() -> None:
    options = AgentOptions("r0", SWARM, clock="lockstep", liveliness_grace_s=0.3)
    # A robot no agent speaks for may move any time: whole row, robust to its speed.
    half, whole = expected_command(0.5), expected_command(1.0, V_MAX)
    async with running_agent(options) as (agent, tool, wheels, _statuses):
        command = await tick(tool, wheels, 0)  # first pose of r1: within the grace
        assert (command.vx_mps, command.vy_mps) == (half[0], half[1])
        # Until the grace is over by the agent's own reckoning (it was a 0.5 s sleep).
        grace_s = options.liveliness_grace_s
        await until(
            lambda: not agent.neighbors.cooperative(("r1",), time.monotonic(), grace_s)[0],
            what="the grace over",
        )
        command = await tick(tool, wheels, 1)
        assert (command.vx_mps, command.vy_mps) == (whole[0], whole[1])


async def publish_poses(tool: zenoh.Session, ages: dict[str, float], stop: asyncio.Event) -> None:
    """Publish r0 at the origin and r1 ahead, each with a stamp ``ages[robot]`` s old."""
    while not stop.is_set():
        for robot, (x, y) in (("r0", (0.0, 0.0)), ("r1", NEIGHBOUR)):
            if robot in ages:
                message = pose(robot, x, y, stamp=time.time() - ages[robot])
                tool.put(wire.pose_key(SWARM, robot), message.encode())
        await asyncio.sleep(0.02)


@pytest.mark.asyncio
async def test_old_neighbour_poses_inflate_then_become_static_obstacles() -> None:
    options = AgentOptions("r0", SWARM, clock="realtime", pose_source="poses")
    async with running_agent(options) as (_, tool, _wheels, statuses):
        token = tool.liveliness().declare_token(wire.alive_key(SWARM, "r1"))
        ages = {"r0": 0.0, "r1": 0.0}
        stop = asyncio.Event()
        feeder = asyncio.create_task(publish_poses(tool, ages, stop))
        try:
            fresh = await asyncio.to_thread(
                statuses.wait_for, lambda s: s.filter_status == "optimal"
            )
            assert fresh.stale_neighbors == 0 and fresh.uncooperative_neighbors == 0
            # Fresh: r0 creeps toward r1 0.3 m ahead.
            assert fresh.safe_vx_mps > 0.0
            ages["r1"] = 0.5
            switched = time.time()
            # Older stamps are dropped as out of order until they pass the last fresh one.
            stale = await asyncio.to_thread(
                statuses.wait_for, lambda s: s.stamp_s > switched + 0.7 and s.stale_neighbors
            )
            assert stale.uncooperative_neighbors == 0
            # 0.5 s old: r1 may be 0.14 m nearer, inside the 0.3 m gap's margin; r0 backs off.
            assert stale.safe_vx_mps < 0.0
            ages["r1"] = 3.0
            old = await asyncio.to_thread(
                statuses.wait_for, lambda s: s.uncooperative_neighbors == 1
            )
            assert old.stale_neighbors == 1
        finally:
            stop.set()
            await feeder
            token.undeclare()


@pytest.mark.asyncio
async def test_an_agent_that_loses_its_own_pose_brakes_and_says_so() -> None:
    options = AgentOptions("r0", SWARM, clock="realtime", own_pose_timeout_s=0.3)
    async with running_agent(options) as (agent, tool, wheels, statuses):
        ages = {"r0": 0.0}
        stop = asyncio.Event()
        feeder = asyncio.create_task(publish_poses(tool, ages, stop))
        moving = await asyncio.to_thread(wheels.wait_for, lambda c: (c.vx_mps or 0.0) > 0.0)
        assert moving.vx_mps is not None and moving.vx_mps > 0.0
        stop.set()
        await feeder
        cut_at = time.time()
        status = await asyncio.to_thread(
            statuses.wait_for, lambda s: s.filter_status == "stale_pose"
        )
        assert status.pose_age_s is not None and status.pose_age_s > 0.3
        assert status.last_error is not None and "braking" in status.last_error
        count = len(wheels.items)
        await until(lambda: len(wheels.items) > count)
        latest = wheels.items[-1]
        assert (latest.vx_mps, latest.vy_mps, latest.left, latest.right) == (0.0, 0.0, 0.0, 0.0)
        assert agent.report.stale_pose_steps > 0
        # Poses again: it moves again, and its report has the one braking stretch.
        stop.clear()
        feeder = asyncio.create_task(publish_poses(tool, ages, stop))
        count = len(wheels.items)
        await until(lambda: any((c.vx_mps or 0.0) > 0.0 for c in wheels.items[count:]))
        stop.set()
        await feeder
        # It began when the last pose (sent up to 0.02 s before the cut) aged past 0.3 s.
        [(start, end)] = agent.report.stale_pose_episodes
        assert end is not None and cut_at + 0.25 <= start <= end <= time.time()


@pytest.mark.asyncio
async def test_an_infeasible_step_brakes_and_is_counted_in_the_status() -> None:
    """r0 squeezed between r1 and r2, both already inside Ds on either side: each row
    asks it to back away from one of them, toward the other, so no velocity satisfies
    both; the agent sends zero wheels, says ``infeasible``, and answers the next tick."""
    async with running_agent(AgentOptions("r0", SWARM, clock="lockstep")) as (
        agent,
        tool,
        wheels,
        statuses,
    ):
        poses = (
            pose("r0", 0.0, 0.0, tick=0),
            pose("r1", 0.1, 0.0, tick=0),
            pose("r2", -0.1, 0.0, tick=0),
        )
        message = wire.SimTick(tick=0, sim_time_s=0.0, stamp_s=time.time(), poses=poses)
        tool.put(wire.sim_tick_key(SWARM), message.encode())
        command = await asyncio.to_thread(wheels.wait_for, lambda c: c.tick == 0)
        assert (command.vx_mps, command.vy_mps, command.left, command.right) == (0, 0, 0, 0)
        status = await asyncio.to_thread(statuses.wait_for, lambda s: s.tick == 0)
        assert status.filter_status == "infeasible" and status.infeasible_count == 1
        # A feasible scene again. r1 is 0.2 m from where it was: 20 ticks and half a
        # second later, as far as it can have moved (an instant jump would be dropped as
        # a spoof: the jump check, tests/agent/test_neighbors.py).
        await asyncio.sleep(0.5)
        command = await tick(tool, wheels, 20)
        assert command.vx_mps is not None and command.vx_mps > 0.0
        assert agent.report.infeasible == 1


class FlakyDriver(SimWheelDriver):
    """The simulator's driver whose first ``fail`` sends raise, as a hardware link can."""

    def __init__(self, session: zenoh.Session, fail: int) -> None:
        super().__init__(session, SWARM, "r0")
        self.fail = fail

    def send(self, command: DriveCommand) -> None:
        if self.fail > 0:
            self.fail -= 1
            raise DriverError("wheel link broke")
        super().send(command)


@pytest.mark.asyncio
async def test_an_exception_in_a_step_brakes_and_the_loop_goes_on() -> None:
    options = AgentOptions("r0", SWARM, clock="lockstep")
    async with running_agent(options, lambda session: FlakyDriver(session, fail=1)) as (
        agent,
        tool,
        wheels,
        statuses,
    ):
        poses = (pose("r0", 0.0, 0.0, tick=0), pose("r1", *NEIGHBOUR, tick=0))
        message = wire.SimTick(tick=0, sim_time_s=0.0, stamp_s=time.time(), poses=poses)
        tool.put(wire.sim_tick_key(SWARM), message.encode())
        status = await asyncio.to_thread(statuses.wait_for, lambda s: s.filter_status == "error")
        assert status.last_error is not None and "wheel link broke" in status.last_error
        # The brake after the failure went out, and the next tick is answered.
        await asyncio.to_thread(wheels.wait_for, lambda c: c.tick is None and c.vx_mps == 0.0)
        command = await tick(tool, wheels, 1)
        assert command.vx_mps is not None and command.vx_mps > 0.0
        assert agent.report.step_errors == 1


@pytest.mark.asyncio
async def test_poses_of_robots_outside_the_roster_are_dropped_and_counted() -> None:
    options = AgentOptions("r0", SWARM, clock="lockstep", known_robots=frozenset({"r0", "r1"}))
    async with running_agent(options) as (agent, tool, wheels, _statuses):
        poses = (pose("r0", 0.0, 0.0, tick=0), pose("r9", 0.3, 0.0, tick=0))
        message = wire.SimTick(tick=0, sim_time_s=0.0, stamp_s=time.time(), poses=poses)
        tool.put(wire.sim_tick_key(SWARM), message.encode())
        tool.put(wire.pose_key(SWARM, "r9"), pose("r9", 0.3, 0.0).encode())
        await until(lambda: agent.report.decode_errors >= 2)
        assert agent.neighbors.get("r9") is None
        command = await tick(tool, wheels, 1)  # r0 and r1 only: answered
        assert (command.vx_mps, command.vy_mps) == tuple(expected_command(0.5))
        assert not [c for c in wheels.items if c.tick == 0]


@pytest.mark.asyncio
async def test_adaptive_agent_falls_back_for_a_silent_neighbour_and_takes_a_lost_one_alone() -> (
    None
):
    """r1 never sends share messages: from tick 1 on, r0 takes its lower end (the
    anchored range from the poses: here r1 stands still, so 0); once r1's agent is lost,
    r1 gets the full-responsibility robust row instead of a share."""
    options = AgentOptions("r0", SWARM, clock="lockstep", share_wait_s=0.05)
    async with running_agent(options, config=ADAPTIVE) as (agent, tool, wheels, statuses):
        token = tool.liveliness().declare_token(wire.alive_key(SWARM, "r1"))
        await until(lambda: bool(agent.neighbors.cooperative(("r1",), time.monotonic(), 0.0)[0]))
        new_pair = await tick(tool, wheels, 0)
        silent = await tick(tool, wheels, 1)
        status = await asyncio.to_thread(statuses.wait_for, lambda s: s.tick == 1)
        assert status.share_fallbacks >= 1 and status.share_messages >= 2
        # Share 0 toward r1 (it stood still): r0 may not approach it at all.
        d = -np.array(NEIGHBOUR)
        assert -2 * d @ np.array([silent.vx_mps, silent.vy_mps]) <= 1e-12
        assert -2 * d @ np.array([new_pair.vx_mps, new_pair.vy_mps]) > 1e-6  # b/2 at tick 0
        token.undeclare()
        await until(lambda: "r1" in agent.report.agents_lost)
        lost = await tick(tool, wheels, 2)
        whole = expected_command(1.0, V_MAX)
        assert (lost.vx_mps, lost.vy_mps) == pytest.approx((whole[0], whole[1]), abs=1e-12)
