"""Live goals with a real agent, and hostile desired velocities at the central filter,
over real Zenoh sessions on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
import warnings
from collections.abc import AsyncIterator
from typing import Any

import msgpack
import pytest
import zenoh

from cbfswarm import wire
from cbfswarm.agent.runtime import Agent, AgentOptions
from cbfswarm.config import SwarmConfig
from cbfswarm.coordinator.central_service import CentralService
from cbfswarm.coordinator.goals import GoalIssuer
from cbfswarm.coordinator.process import Coordinator
from cbfswarm.sim.runner import SimConfig
from cbfswarm.wire.session import open_session
from tests.support.messages import pose
from tests.support.waiting import until, wait_until
from tests.support.zenoh import Inbox, session_pair

SWARM = "lg"


@contextlib.asynccontextmanager
async def agent_of_r0() -> AsyncIterator[tuple[Agent, zenoh.Session]]:
    """A real agent of r0 (no poses: it answers goals) and another session."""
    with session_pair() as (agent_session, tool, _):
        agent = Agent(AgentOptions("r0", SWARM), SimConfig(), agent_session)
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            yield agent, tool
        finally:
            stop.set()
            await asyncio.wait_for(task, 10.0)


def goal_of(agent: Agent) -> tuple[float, float] | None:
    goal = agent.goals.goal  # read under the agent's lock
    return None if goal is None else (float(goal[0]), float(goal[1]))


async def in_thread(target: Any, *args: Any) -> Any:
    return await asyncio.to_thread(target, *args)


@pytest.mark.asyncio
async def test_a_goal_sent_before_the_coordinator_s_stays() -> None:
    # Issue 15: `cbfswarm goto r3 ...` 1-2 s after the launch answered "accepted", then
    # the scenario's goal (sent later by a slow coordinator) silently replaced it.
    async with agent_of_r0() as (agent, tool):
        launch_began = time.time()
        with GoalIssuer(tool, SWARM, "operator") as operator:
            operator.send("r0", 0.3, 0.3)
            ack = await in_thread(operator.wait, "r0", 20.0)
        assert ack is not None and ack.accepted
        # The coordinator comes up now; the plan was decided when the launch began.
        with Coordinator(
            tool, SWARM, {"r0": [(1.0, 0.0)]}, retry_s=0.1, issued_at_s=launch_began
        ) as coordinator:
            report = await in_thread(coordinator.run, None, 20.0)
        assert report.outcome == "completed" and report.handed_over == ("r0",)
        assert report.at_goal == ()
        await asyncio.sleep(0.3)
        assert goal_of(agent) == (0.3, 0.3)
        reasons = [r for r in agent.report.drops.reasons if r.startswith("goal")]
        assert reasons == []  # a superseded goal is answered, not bad input


@pytest.mark.asyncio
async def test_a_later_goal_from_anyone_hands_the_robot_over() -> None:
    async with agent_of_r0() as (agent, tool):
        with Coordinator(tool, SWARM, {"r0": [(1.0, 0.0), (2.0, 0.0)]}, retry_s=0.1) as coordinator:
            result: dict[str, Any] = {}
            runner = threading.Thread(
                target=lambda: result.update(report=coordinator.run(None, 30.0)), daemon=True
            )
            runner.start()
            await until(lambda: goal_of(agent) == (1.0, 0.0), what="the plan's first goal")
            with GoalIssuer(tool, SWARM, "operator") as operator:
                operator.send("r0", -0.5, 0.2)
                ack = await in_thread(operator.wait, "r0", 20.0)
            assert ack is not None and ack.accepted
            await in_thread(runner.join, 30.0)
        report = result["report"]
        assert report.outcome == "completed" and report.handed_over == ("r0",)
        await asyncio.sleep(0.5)  # the coordinator sends nothing more
        assert goal_of(agent) == (-0.5, 0.2)


@pytest.mark.asyncio
async def test_an_older_goal_is_answered_superseded_and_a_retry_is_acknowledged() -> None:
    async with agent_of_r0() as (agent, tool):
        acks = Inbox(wire.GoalAck.decode)
        subscriber = tool.declare_subscriber(wire.goal_ack_key(SWARM, "r0"), acks)
        newer = wire.Goal("r0", 0.5, 0.0, None, time.time(), "a")
        older = wire.Goal("r0", -0.5, 0.0, None, newer.stamp_s - 1.0, "b")
        try:
            for goal in (newer, older, newer):
                count = len(acks.items)

                def answered(goal: wire.Goal = goal, count: int = count) -> bool:
                    tool.put(wire.goal_key(SWARM, "r0"), goal.encode())
                    return acks.wait_any(lambda _: len(acks.items) > count, 0.1) is not None

                await in_thread(wait_until, answered, 20.0)
        finally:
            subscriber.undeclare()
        verdicts = {(a.issuer, a.accepted) for a in acks.items}
        assert ("a", True) in verdicts and ("b", False) in verdicts
        rejected = next(a for a in acks.items if a.issuer == "b")
        assert rejected.reason.startswith(wire.GOAL_SUPERSEDED)
        assert goal_of(agent) == (0.5, 0.0)
        # The retry of the current goal was acknowledged again.
        assert [a.accepted for a in acks.items if a.issuer == "a"][-1]


def test_absurd_and_too_fast_desired_velocities_are_dropped_and_the_filter_serves_on() -> None:
    # Issue 15: a DesiredVelocity with vx = 1e300 was accepted (numpy overflow warning in
    # the coordinator).
    config = SwarmConfig(filter="central")
    with session_pair() as (service_session, agent_side, endpoint):
        hostile = open_session(connect=[endpoint])
        service = CentralService(service_session, SWARM, ("r0", "r1"), config, "realtime")
        stop = threading.Event()
        answers = Inbox(wire.SafeVelocity.decode)
        subscriber = agent_side.declare_subscriber(wire.safe_velocity_key(SWARM, "r0"), answers)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            serving = threading.Thread(target=service.run, args=(stop,), daemon=True)
            serving.start()
            try:
                tick = 0

                def legit() -> bool:
                    nonlocal tick
                    tick += 1
                    for robot, x in (("r0", 0.0), ("r1", 1.0)):
                        agent_side.put(
                            wire.pose_key(SWARM, robot), pose(robot, x, 0.0, tick).encode()
                        )
                    request = wire.DesiredVelocity("r0", time.time(), tick, 0.1, 0.0)
                    agent_side.put(wire.desired_key(SWARM, "r0"), request.encode())
                    return len(answers.items) > 3

                wait_until(legit, 20.0, "answers to r0")
                absurd = msgpack.unpackb(
                    wire.DesiredVelocity("r1", time.time(), 1, 0.0, 0.0).encode()
                )
                absurd["vx"] = 1e300
                too_fast = wire.DesiredVelocity("r1", time.time(), 1, 0.5, 0.0)
                for _ in range(3):
                    hostile.put(wire.desired_key(SWARM, "r1"), msgpack.packb(absurd))
                    hostile.put(wire.desired_key(SWARM, "r1"), too_fast.encode())
                reasons = service.receiver.drops.reasons
                wait_until(
                    lambda: (
                        reasons.get("desired/decode", 0) >= 1
                        and reasons.get("desired/too_fast", 0) >= 1
                    ),
                    20.0,
                    "the hostile requests counted",
                )
                served = len(answers.items)
                wait_until(
                    lambda: legit() and len(answers.items) > served + 3, 20.0, "more answers"
                )
            finally:
                stop.set()
                serving.join(10.0)
                subscriber.undeclare()
                hostile.close()
        assert not [w for w in caught if issubclass(w.category, RuntimeWarning)]
        assert all(abs(a.vx_mps) <= config.max_speed_mps for a in answers.items)
