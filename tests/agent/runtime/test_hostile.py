"""Hostile publishers against a running agent, over real Zenoh sessions on loopback.

One realtime agent (frames, pose-triggered, local filter) drives robot r0 in a stand-in
world that integrates its wheel commands and publishes a frame per tick with r0 and a
parked neighbour r1 in r0's way. A third session plays a hostile client and sends, in
the same test, one of the messages that once stopped a swarm (issue 15). Each test then
shows: the agent is still running, never braked for a stale own pose, never commanded
beyond alpha nor closer than Ds to r1 in the world, the counter that moved, and that r0
kept moving.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest
import zenoh

from cbfswarm import wire
from cbfswarm.agent.runtime import Agent, AgentOptions
from cbfswarm.sim.runner import SimConfig
from cbfswarm.wire.session import open_session
from tests.support.messages import pose
from tests.support.waiting import until
from tests.support.zenoh import Inbox, put_until_acked, session_pair

SWARM = "hx"
# Half shares: r1 is a bare pose with a token, no agent, so it never sends the share
# messages adaptive responsibility would wait for (its fallback: r0 may not approach).
CONFIG = SimConfig(filter="local", gamma_per_s=1.0, deadlock="none", responsibility="half")
DS = CONFIG.safety_distance_m
ALPHA = CONFIG.max_speed_mps
NEIGHBOUR = np.array([0.45, 0.1])  # parked near r0's way: it slides round it, close
IN_THE_WAY = np.array([0.45, 0.0])  # parked right in r0's way: r0 stops against it
GOAL = wire.Goal("r0", 3.0, 0.0, None, 1.0, "test")
TICK_WAIT_S = 1.0  # the world waits this long for the answer to a frame, then goes on


@dataclass
class World:
    """r0 (single integrator) and r1 (parked), stepped on r0's wheel commands: frame k
    out, r0's answer to it in (or TICK_WAIT_S passes), integrate, frame k + 1."""

    session: zenoh.Session
    neighbour: np.ndarray = field(default_factory=lambda: NEIGHBOUR.copy())
    dt_s: float = CONFIG.dt_s
    position: np.ndarray = field(default_factory=lambda: np.zeros(2))
    tick: int = 0
    min_distance_m: float = math.inf
    commands: list[wire.WheelCommand] = field(default_factory=list)
    stalls: int = 0

    def __post_init__(self) -> None:
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._subscriber = self.session.declare_subscriber(
            wire.wheels_key(SWARM, "r0"), self._on_wheels
        )
        self._thread = threading.Thread(target=self._run, name="world", daemon=True)

    def _on_wheels(self, sample: zenoh.Sample) -> None:
        command = wire.WheelCommand.decode(sample.payload.to_bytes())
        with self._cond:
            self.commands.append(command)
            self._cond.notify_all()

    def frame(self, tick: int, stamp_s: float) -> wire.SimTick:
        poses = (
            pose("r0", float(self.position[0]), float(self.position[1]), tick, stamp_s),
            pose("r1", float(self.neighbour[0]), float(self.neighbour[1]), tick, stamp_s),
        )
        return wire.SimTick(tick, tick * self.dt_s, stamp_s, poses)

    def _run(self) -> None:
        key = wire.sim_tick_key(SWARM)
        while not self._stop.is_set():
            with self._cond:
                seen = len(self.commands)
            self.session.put(key, self.frame(self.tick, time.time()).encode())
            with self._cond:
                answered = self._cond.wait_for(
                    lambda seen=seen: len(self.commands) > seen or self._stop.is_set(),
                    TICK_WAIT_S,
                )
                latest = self.commands[-1] if self.commands else None
                self.stalls += int(not answered)
                velocity = np.zeros(2)
                if latest is not None and latest.vx_mps is not None:
                    velocity = np.array([latest.vx_mps, latest.vy_mps or 0.0])
                self.position = self.position + self.dt_s * velocity
                self.tick += 1
                self.min_distance_m = min(
                    self.min_distance_m, float(np.linalg.norm(self.position - self.neighbour))
                )
            time.sleep(0.005)  # a real rig's pace is its own; this keeps the box breathing

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(5.0)
        self._subscriber.undeclare()

    def x(self) -> float:
        with self._cond:
            return float(self.position[0])

    def y(self) -> float:
        with self._cond:
            return float(self.position[1])

    def gap_m(self) -> float:
        with self._cond:
            return float(np.linalg.norm(self.position - self.neighbour))


@dataclass
class Rig:
    agent: Agent
    world: World
    hostile: zenoh.Session
    tool: zenoh.Session
    statuses: Inbox
    acks: Inbox


@contextlib.asynccontextmanager
async def running(neighbour: np.ndarray = NEIGHBOUR) -> AsyncIterator[Rig]:
    """The agent of r0 with its goal, the world ticking, and a hostile session."""
    with session_pair() as (agent_session, tool, endpoint):
        hostile = open_session(connect=[endpoint])
        statuses = Inbox(wire.AgentStatus.decode)
        acks = Inbox(wire.GoalAck.decode)
        declared = [
            tool.declare_subscriber(wire.status_key(SWARM, "r0"), statuses),
            tool.declare_subscriber(wire.goal_ack_key(SWARM, "r0"), acks),
            tool.liveliness().declare_token(wire.alive_key(SWARM, "r1")),
        ]
        agent_options = AgentOptions(
            "r0",
            SWARM,
            clock="realtime",
            pose_source="frames",
            known_robots=frozenset({"r0", "r1"}),
            arena_half_size_m=5.0,
        )
        agent = Agent(agent_options, CONFIG, agent_session)
        world = World(tool, neighbour.copy())
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            await until(
                lambda: put_until_acked(tool, wire.goal_key(SWARM, "r0"), GOAL.encode(), acks)
            )
            world.start()
            # Wait for the hostile session to be connected and r0 under way.
            await until(lambda: any(True for _ in hostile.info.peers_zid()), what="hostile up")
            await until(lambda: world.x() > 0.05, timeout_s=30, what="r0 moving")
            yield Rig(agent, world, hostile, tool, statuses, acks)
        finally:
            world.close()
            stop.set()
            await asyncio.wait_for(task, 10.0)
            for item in declared:
                item.undeclare()
            hostile.close()


async def keeps_moving(rig: Rig, metres: float = 0.02) -> None:
    """r0 advances ``metres`` more (toward r1, whose row then slows it down)."""
    start = rig.world.x()
    await until(lambda: rig.world.x() > start + metres, timeout_s=30, what="r0 still moving")


def assert_safe(rig: Rig) -> None:
    """Never braked for its own pose, never beyond alpha, never closer than Ds to r1."""
    assert rig.agent.report.stale_pose_steps == 0
    assert not any(s.filter_status == "stale_pose" for s in rig.statuses.items)
    assert rig.agent.report.step_errors == 0
    for command in rig.world.commands:
        assert abs(command.vx_mps or 0.0) <= ALPHA * (1 + 1e-9), command
        assert abs(command.vy_mps or 0.0) <= ALPHA * (1 + 1e-9), command
    assert rig.world.min_distance_m >= DS - 1e-9, rig.world.min_distance_m


def sent_and_answered(rig: Rig, goal: wire.Goal) -> bool:
    """Send ``goal`` (again) unless its answer is in; never blocks the event loop."""
    if rig.acks.wait_any(lambda a: a.goal_stamp_s == goal.stamp_s, 0.0) is not None:
        return True
    rig.tool.put(wire.goal_key(SWARM, goal.robot), goal.encode())
    return False


def reasons(rig: Rig) -> dict[str, int]:
    return dict(rig.agent.receiver.drops.reasons)


# --------------------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_a_frame_stamped_in_the_future_is_rejected_and_nobody_brakes() -> None:
    # Issue 15: one frame 1.9 s ahead made every agent treat its own pose as old and
    # brake for ~1.5 s (newer stamps shadow the genuine poses).
    async with running() as rig:
        ahead = rig.world.frame(10**6, time.time() + 1.9)
        for _ in range(3):
            rig.hostile.put(wire.sim_tick_key(SWARM), ahead.encode())
        await until(lambda: reasons(rig).get("sim_tick/future_stamp", 0) >= 3)
        await keeps_moving(rig)
        # Still after the 1.9 s it would have shadowed the genuine frames for.
        await asyncio.sleep(2.0)
        await keeps_moving(rig, 0.005)
        assert_safe(rig)


@pytest.mark.asyncio
async def test_a_huge_valid_frame_is_dropped_before_decoding_and_nobody_brakes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Issue 15: a valid 10 000-pose frame made all 16 agents brake (own pose 0.68 s old):
    # each spent its time decoding it. Now it is dropped on its size, before decoding.
    def crowd_frame() -> bytes:
        stamp = time.time()
        crowd = tuple(
            pose(f"x{i}", 0.001 * i, 3.0, None, stamp) for i in range(wire.MAX_SIM_TICK_POSES)
        )
        payload = wire.SimTick(1, 0.0, stamp, crowd).encode()
        assert wire.SimTick.decode(payload).poses == crowd  # valid for the protocol
        return payload

    # Built off the event loop the agent runs on (it takes a while in Python).
    payload = await asyncio.to_thread(crowd_frame)
    decoded = [0]
    from_wire = wire.Pose.from_wire.__func__  # type: ignore[attr-defined]

    def counting(cls: type[wire.Pose], data: dict[str, object], n_header: int) -> wire.Pose:
        decoded[0] += 1
        return from_wire(cls, data, n_header)  # type: ignore[no-any-return]

    monkeypatch.setattr(wire.Pose, "from_wire", classmethod(counting))
    async with running() as rig:
        before = decoded[0]
        await asyncio.to_thread(rig.hostile.put, wire.sim_tick_key(SWARM), payload)
        await until(lambda: reasons(rig).get("sim_tick/too_big", 0) >= 1, timeout_s=30)
        # The agent decoded only the genuine frames' poses (two each), not the crowd.
        assert decoded[0] - before < wire.MAX_SIM_TICK_POSES // 2
        await keeps_moving(rig)
        assert_safe(rig)


@pytest.mark.asyncio
async def test_a_spoofed_neighbour_pose_that_jumps_is_kept_out() -> None:
    # Issue 15: a spoofed frame moved a robot's pose elsewhere; robots then drove into
    # where it really was (breaches of 0.156 m). Here r0 presses against r1, parked in
    # its way; r1 "jumps" 1 m aside in a frame stamped just inside the clock-skew bound,
    # so it would shadow r1's genuine poses for 0.24 s: r0 would drive straight into it.
    async with running(IN_THE_WAY) as rig:
        await until(lambda: rig.world.gap_m() < DS + 0.01, timeout_s=60, what="r0 at r1")
        stamp = time.time() + 0.24
        tick = rig.world.tick
        spoof = wire.SimTick(tick, 0.0, stamp, (pose("r1", 0.45, 1.0, tick, stamp),))
        rig.hostile.put(wire.sim_tick_key(SWARM), spoof.encode())
        await until(lambda: reasons(rig).get("sim_tick/jump", 0) >= 1)
        kept = rig.agent.neighbors.get("r1")
        assert kept is not None and float(kept.position_in_world[1]) == 0.0  # the track
        await asyncio.sleep(0.5)  # past the spoof's shadow
        assert_safe(rig)
        # And it still goes where it is sent: away from r1.
        away = wire.Goal("r0", 0.0, 1.0, None, time.time(), "test")
        await until(lambda: sent_and_answered(rig, away), what="the new goal answered")
        assert next(a.accepted for a in rig.acks.items if a.goal_stamp_s == away.stamp_s)
        await until(lambda: rig.world.y() > 0.05, timeout_s=30, what="r0 moving away")
        assert_safe(rig)


@pytest.mark.parametrize("key", [f"cbfswarm/{SWARM}/*/goal", f"cbfswarm/{SWARM}/**"])
@pytest.mark.asyncio
async def test_a_goal_put_on_a_wildcard_key_is_nobodys(key: str) -> None:
    async with running() as rig:
        hijack = wire.Goal("r0", -3.0, 0.0, None, time.time(), "hostile")
        before = rig.agent.report.goals_accepted
        for _ in range(3):
            rig.hostile.put(key, hijack.encode())
        await until(lambda: reasons(rig).get("goal/key", 0) >= 3)
        assert rig.agent.report.goals_accepted == before
        await keeps_moving(rig)  # still toward +x
        assert_safe(rig)


@pytest.mark.asyncio
async def test_garbage_and_absurd_values_on_every_key_are_counted() -> None:
    async with running() as rig:
        stamp = time.time()
        good = msgpack.unpackb(rig.world.frame(5, stamp).encode())
        absurd = dict(good, s=2**64 - 1)  # a float field given 2^64 - 1
        nested = msgpack.unpackb(rig.world.frame(5, stamp).encode())
        nested["p"][0]["x"] = 1e300
        bad_pose = msgpack.unpackb(pose("r0", 0.0, 0.0, 5, stamp).encode())
        bad_pose["th"] = 2**64 - 1
        for key, payload in [
            (wire.sim_tick_key(SWARM), b"\xc1garbage"),
            (wire.sim_tick_key(SWARM), msgpack.packb(absurd)),
            (wire.sim_tick_key(SWARM), msgpack.packb(nested)),
            (wire.pose_key(SWARM, "r0"), msgpack.packb(bad_pose)),
            (wire.goal_key(SWARM, "r0"), msgpack.packb({"v": 1, "t": "goal", "x": 1e300})),
        ]:
            rig.hostile.put(key, payload)
        await until(lambda: rig.agent.report.decode_errors >= 4)
        assert reasons(rig).get("sim_tick/decode", 0) >= 3
        await keeps_moving(rig)
        assert_safe(rig)
