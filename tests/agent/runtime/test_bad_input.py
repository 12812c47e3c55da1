"""Bad input at a running agent, over real Zenoh sessions on loopback.

A fuzzed agent and a reference agent (same robot id, another swarm) run side by side.
The fuzzed one gets hypothesis-generated garbage and structurally valid but wrong
messages on its pose / goal / tick / safe_velocity keys, then the same good data the
reference gets; it must count and drop the bad input, answer wrong goals with a rejected
ack, keep running, never publish a command computed from bad data, and answer every good
tick exactly as the reference does.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from cbfswarm import wire
from cbfswarm.agent.runtime import Agent, AgentOptions, bad_input
from cbfswarm.cli import goto
from cbfswarm.coordinator.goals import GoalIssuer
from cbfswarm.errors import DecodeError, InvalidParameterError
from cbfswarm.sim.runner import SimConfig
from cbfswarm.wire.receive import DropLog
from tests.support import waiting
from tests.support.messages import msgpack_values, pose
from tests.support.zenoh import Inbox, session_pair

ROBOT = "r0"
NEIGHBOR = "r1"
ARENA_M = 5.0
GOAL = (1.0, 0.0)
SHARE_WAIT_S = 0.02
"""How long the rig's agents wait for the neighbour's adaptive-responsibility message of
the last tick. The neighbour is a liveliness token, not an agent: no such message ever
comes, both agents fall back alike on every tick, and the default 1 s wait made each of
the fuzz test's 60 examples a second longer, waiting for nothing."""
FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


# --------------------------------------------------------------------------------------
# Receiver checks and the drop log (no network)
# --------------------------------------------------------------------------------------


def test_pose_problem() -> None:
    now = 1000.0
    assert bad_input.pose_problem(pose("r1", 0, 0, stamp=now), "r1", now) is None
    # Within the clock-skew bound (kept below the own-pose timeout), not beyond it: a
    # frame 1.9 s ahead made agents brake before the bound was 0.25 s.
    assert bad_input.pose_problem(pose("r1", 0, 0, stamp=now + 0.2), "r1", now) is None
    ahead = bad_input.pose_problem(pose("r1", 0, 0, stamp=now + 1.9), "r1", now)
    assert isinstance(ahead, bad_input.Problem) and ahead.category == "future_stamp"
    assert "key of 'r2'" in str(
        bad_input.pose_problem(pose("r1", 0, 0, stamp=now), "r2", now) or ""
    )
    assert "key of None" in str(
        bad_input.pose_problem(pose("r1", 0, 0, stamp=now), None, now) or ""
    )
    future = bad_input.pose_problem(pose("r1", 0, 0, stamp=now + 60.0), "r1", now)
    assert future is not None and "ahead of this clock" in str(future)


def test_tick_problem() -> None:
    now = 1000.0
    good = wire.SimTick(3, 0.1, now, (pose("a", 0, 0, 3, now), pose("b", 1, 0, None, now)))
    assert bad_input.tick_problem(good, now) is None
    other_tick = wire.SimTick(3, 0.1, now, (pose("a", 0, 0, 4, now),))
    assert "for tick 4, the tick is 3" in str(bad_input.tick_problem(other_tick, now) or "")
    future_pose = wire.SimTick(3, 0.1, now, (pose("a", 0, 0, 3, now + 100),))
    assert "ahead" in str(bad_input.tick_problem(future_pose, now) or "")
    future_tick = wire.SimTick(3, 0.1, now + 100, ())
    assert "ahead" in str(bad_input.tick_problem(future_tick, now) or "")


def test_safe_velocity_problem() -> None:
    def answer(robot: str = "r0", vx: float = 0.1, tick: int = 5) -> wire.SafeVelocity:
        return wire.SafeVelocity(robot, 0.0, tick, vx, 0.0, "optimal")

    check = bad_input.safe_velocity_problem
    assert check(answer(), "r0", 0.2, 4) is None
    assert check(answer(vx=-0.2 * (1 + 1e-4)), "r0", 0.2, 4) is None  # solver slack
    assert "names robot 'r9'" in str(check(answer("r9"), "r0", 0.2, 4) or "")
    assert "exceeds the speed limit" in str(check(answer(vx=0.3), "r0", 0.2, 4) or "")
    assert check(answer(tick=4 + bad_input.MAX_SAFE_VELOCITY_TICKS_AHEAD), "r0", 0.2, 4) is None
    too_far = answer(tick=5 + bad_input.MAX_SAFE_VELOCITY_TICKS_AHEAD)
    assert "but the last step was tick 4" in str(check(too_far, "r0", 0.2, 4) or "")


def test_drop_log_rate_limits_per_kind(caplog: pytest.LogCaptureFixture) -> None:
    now = [0.0]
    drops = DropLog(logging.getLogger("test.drops"), 1.0, lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="test.drops"):
        for _ in range(50):
            drops.drop("r0", "pose", "bad")
            now[0] += 0.01  # 50 drops in 0.5 s: one warning
        drops.drop("r0", "goal", "nan")  # another kind has its own budget
        now[0] = 1.2
        drops.drop("r0", "pose", "still bad", "future_stamp")
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "r0: dropped a pose message [invalid]: bad",
        "r0: dropped a goal message [invalid]: nan",
        "r0: dropped a pose message [future_stamp]: still bad (+49 more pose drops not "
        "logged since the last warning)",
    ]
    assert drops.reasons == {"pose/invalid": 50, "goal/invalid": 1, "pose/future_stamp": 1}
    assert drops.counts == {"pose": 51, "goal": 1} and drops.total == 52 and drops.warnings == 3


# --------------------------------------------------------------------------------------
# Agents running on a background event loop
# --------------------------------------------------------------------------------------


class Running:
    """Agents run on their own event loop thread, so synchronous (hypothesis) tests can
    talk to them; :meth:`close` stops them and returns their reports."""

    def __init__(self, agents: list[Agent]) -> None:
        self.agents = agents
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.stop: asyncio.Event = asyncio.run_coroutine_threadsafe(
            self._event(), self.loop
        ).result(5)
        self.tasks = [asyncio.run_coroutine_threadsafe(a.run(self.stop), self.loop) for a in agents]

    @staticmethod
    async def _event() -> asyncio.Event:
        return asyncio.Event()

    def running(self) -> bool:
        return not any(task.done() for task in self.tasks)

    def close(self) -> list[Any]:
        self.loop.call_soon_threadsafe(self.stop.set)
        try:
            return [task.result(10) for task in self.tasks]
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5)
            self.loop.close()


def wait_until(predicate: Callable[[], object], timeout_s: float = 10.0, what: str = "") -> None:
    """:func:`tests.support.waiting.wait_until`, polling often (60 examples per test)."""
    waiting.wait_until(predicate, timeout_s, what, poll_s=0.005)


def put_until_acked(session: zenoh.Session, swarm: str, goal: wire.Goal, acks: Inbox) -> None:
    def acknowledged() -> bool:
        session.put(wire.goal_key(swarm, goal.robot), goal.encode())
        return bool(acks.wait_any(lambda a: a.goal_stamp_s == goal.stamp_s, 0.1))

    waiting.wait_until(acknowledged, 10.0, f"goal acknowledged in swarm {swarm}", poll_s=0.0)


def same_command(a: wire.WheelCommand, b: wire.WheelCommand) -> bool:
    return (a.left, a.right, a.v_mps, a.omega_radps, a.tick, a.vx_mps, a.vy_mps) == (
        b.left,
        b.right,
        b.v_mps,
        b.omega_radps,
        b.tick,
        b.vx_mps,
        b.vy_mps,
    )


@dataclass
class Rig:
    """A fuzzed and a reference lockstep agent (filter local) and the test's session."""

    tool: zenoh.Session
    fuzzed: Agent
    reference: Agent
    wheels: dict[str, Inbox]
    acks: dict[str, Inbox]
    running: Running
    tick: int = 0
    good_stamps: set[float] | None = None

    def good_tick(self) -> None:
        """Publish the next good tick to both agents; both must answer it identically."""
        self.tick += 1
        k = self.tick
        stamp = time.time()
        x = 0.001 * k
        poses = (pose(ROBOT, x, 0.0, k, stamp), pose(NEIGHBOR, x + 0.4, 0.05, k, stamp))
        payload = wire.SimTick(k, 0.033 * k, stamp, poses).encode()
        for swarm in ("fz", "ref"):
            self.tool.put(wire.sim_tick_key(swarm), payload)
        fuzzed = self.wheels["fz"].wait_for(lambda c: c.tick == k)
        reference = self.wheels["ref"].wait_for(lambda c: c.tick == k)
        assert same_command(fuzzed, reference), (fuzzed, reference)
        assert self.good_stamps is not None
        self.good_stamps.add(stamp)

    def assert_no_command_from_bad_data(self) -> None:
        assert self.good_stamps is not None
        for command in list(self.wheels["fz"].items):
            assert command.pose_stamp_s is None or command.pose_stamp_s in self.good_stamps, command


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    config = SimConfig(filter="local", gamma_per_s=1.0)
    with session_pair() as (agent_session, tool, _):
        wheels = {s: Inbox(wire.WheelCommand.decode) for s in ("fz", "ref")}
        acks = {s: Inbox(wire.GoalAck.decode) for s in ("fz", "ref")}
        declared: list[Any] = []
        for swarm in ("fz", "ref"):
            declared.append(tool.declare_subscriber(wire.wheels_key(swarm, ROBOT), wheels[swarm]))
            declared.append(tool.declare_subscriber(wire.goal_ack_key(swarm, ROBOT), acks[swarm]))
            # The neighbour is a live, cooperating agent for both (same half-shared rows).
            declared.append(tool.liveliness().declare_token(wire.alive_key(swarm, NEIGHBOR)))
        agents = [
            Agent(
                AgentOptions(
                    ROBOT,
                    swarm,
                    clock="lockstep",
                    arena_half_size_m=ARENA_M,
                    share_wait_s=SHARE_WAIT_S,
                ),
                config,
                agent_session,
            )
            for swarm in ("fz", "ref")
        ]
        running = Running(agents)
        try:
            for i, swarm in enumerate(("fz", "ref")):
                goal = wire.Goal(ROBOT, *GOAL, None, 1.0 + i, "test")
                put_until_acked(tool, swarm, goal, acks[swarm])
            setup = Rig(tool, agents[0], agents[1], wheels, acks, running, good_stamps=set())
            # The tick subscription is up once a tick is answered.
            deadline = time.monotonic() + 10.0
            while True:
                try:
                    setup.good_tick()
                    break
                except AssertionError:
                    assert time.monotonic() < deadline, "the agents never answered a tick"
            yield setup
        finally:
            running.close()
            for item in declared:
                item.undeclare()


# --------------------------------------------------------------------------------------
# Bad messages
# --------------------------------------------------------------------------------------

BAD_VALUES = st.sampled_from(
    [math.nan, math.inf, -math.inf, 1e300, -1e300, 2**64 - 1, -1, True, "x", None, [], {}, b"\x00"]
)


_DECODERS = {"goal": wire.Goal.decode, "tick": wire.SimTick.decode}


@dataclass(frozen=True)
class Bad:
    """One bad payload for the fuzzed agent.

    Either the decoder rejects it (``known=False``: checked with the strict decoder,
    which tests/test_protocol.py covers), or it decodes but is wrong by construction
    (``known=True``: another robot's id, a stamp from the future, a goal outside the
    arena, nested poses of another tick), independent of the agent's own checks.
    """

    topic: str  # "pose:<robot>", "goal", "tick"
    payload: bytes
    known: bool = False

    def key(self) -> str:
        if self.topic == "tick":
            return wire.sim_tick_key("fz")
        if self.topic == "goal":
            return wire.goal_key("fz", ROBOT)
        return wire.pose_key("fz", self.topic.split(":")[1])

    def decodes(self) -> bool:
        try:
            _DECODERS.get(self.topic, wire.Pose.decode)(self.payload)
        except DecodeError:
            return False
        return True

    def expect(self) -> tuple[int, int, wire.GoalReply | None]:
        """(decode errors, rejected goals, the reply a goal must get, if any)."""
        if self.topic != "goal":
            return 1, 0, None
        try:
            reply = wire.Goal.decode_for_reply(self.payload)
        except DecodeError:
            return 1, 0, None  # cannot be addressed: dropped silently
        if reply.goal is not None:  # valid, but another robot's or outside the arena
            return 0, 1, reply
        return 1, 1, reply


def _outside(goal: wire.Goal) -> bool:
    return abs(goal.x_m) > ARENA_M or abs(goal.y_m) > ARENA_M


def _mutate(message: wire.Message, key: str, value: object) -> bytes:
    raw = msgpack.unpackb(message.encode())
    raw[key] = value
    return bytes(msgpack.packb(raw))


@st.composite
def wrong_pose(draw: st.DrawFn) -> Bad:
    robot = draw(st.sampled_from([ROBOT, NEIGHBOR]))
    good = pose(robot, 0.2, 0.1)
    kind = draw(st.sampled_from(["field", "version", "tag", "robot", "future"]))
    if kind == "field":
        key = draw(st.sampled_from(["x", "y", "th", "s", "r", "f", "src", "k"]))
        payload = _mutate(good, key, draw(BAD_VALUES))
    elif kind == "version":
        payload = _mutate(good, "v", draw(st.sampled_from([0, 2, True, "1", None])))
    elif kind == "tag":
        payload = _mutate(good, "t", draw(st.sampled_from(["goal", "sim_tick", "", 1])))
    elif kind == "robot":
        other = draw(st.sampled_from(["r2", ROBOT if robot == NEIGHBOR else NEIGHBOR]))
        payload = _mutate(good, "r", other)
    else:
        payload = _mutate(good, "s", time.time() + draw(st.floats(10.0, 1e6)))
    bad = Bad(f"pose:{robot}", payload, known=kind in ("robot", "future"))
    assume(bad.known or not bad.decodes())
    return bad


_goal_stamps = itertools.count()  # distinct stamps: each rejection is matched to its goal


@st.composite
def wrong_goal(draw: st.DrawFn) -> Bad:
    good = wire.Goal(ROBOT, 0.5, 0.5, None, 100.0 + next(_goal_stamps), "fuzz")
    kind = draw(st.sampled_from(["field", "version", "robot", "outside", "extra"]))
    if kind == "field":
        key = draw(st.sampled_from(["x", "y", "h", "s", "r"]))
        payload = _mutate(good, key, draw(BAD_VALUES))
    elif kind == "version":
        payload = _mutate(good, "v", draw(st.sampled_from([0, 2, True])))
    elif kind == "robot":
        payload = _mutate(good, "r", draw(st.sampled_from([NEIGHBOR, "r2", "sim"])))
    elif kind == "outside":
        limit = st.floats(ARENA_M * 1.01, wire.MAX_ABS_POSITION_M)
        payload = _mutate(good, draw(st.sampled_from(["x", "y"])), draw(limit))
    else:
        raw = msgpack.unpackb(good.encode())
        raw["extra"] = draw(msgpack_values)
        payload = bytes(msgpack.packb(raw))
    bad = Bad("goal", payload, known=kind in ("robot", "outside"))
    assume(bad.known or not bad.decodes())
    return bad


@st.composite
def wrong_tick(draw: st.DrawFn) -> Bad:
    now = time.time()
    k = draw(st.integers(0, 10**6))
    poses = (pose(ROBOT, 0.0, 0.0, k, now), pose(NEIGHBOR, 0.3, 0.0, k, now))
    good = wire.SimTick(k, 0.0, now, poses)
    kind = draw(st.sampled_from(["field", "nested", "duplicate", "future", "other_tick"]))
    raw = msgpack.unpackb(good.encode())
    if kind == "field":
        raw[draw(st.sampled_from(["k", "st", "s", "p", "v", "t"]))] = draw(BAD_VALUES)
    elif kind == "nested":
        index = draw(st.integers(0, 1))
        raw["p"][index][draw(st.sampled_from(["x", "y", "r", "s", "k"]))] = draw(BAD_VALUES)
    elif kind == "duplicate":
        raw["p"][1]["r"] = ROBOT
    elif kind == "future":
        where = draw(st.sampled_from(["tick", "pose"]))
        future = now + draw(st.floats(10.0, 1e6))
        if where == "tick":
            raw["s"] = future
        else:
            raw["p"][draw(st.integers(0, 1))]["s"] = future
    else:
        raw["p"][draw(st.integers(0, 1))]["k"] = k + draw(st.integers(1, 100))
    bad = Bad("tick", bytes(msgpack.packb(raw)), known=kind in ("future", "other_tick"))
    assume(bad.known or not bad.decodes())
    return bad


random_bytes = st.builds(
    Bad,
    topic=st.sampled_from([f"pose:{ROBOT}", f"pose:{NEIGHBOR}", "goal", "tick"]),
    payload=st.binary(max_size=300) | msgpack_values.map(lambda v: bytes(msgpack.packb(v))),
).filter(lambda bad: not bad.decodes())
bad_messages = st.one_of(random_bytes, wrong_pose(), wrong_goal(), wrong_tick())


def _counters(agent: Agent) -> tuple[int, int, int]:
    with agent._lock:
        report = agent.report
        return report.decode_errors, report.goals_rejected, report.goals_accepted


@FUZZ
@given(batch=st.lists(bad_messages, min_size=1, max_size=6))
def test_fuzzed_agent_drops_bad_input_and_answers_good_ticks_like_the_reference(
    rig: Rig, batch: list[Bad]
) -> None:
    decode_before, rejected_before, accepted_before = _counters(rig.fuzzed)
    expected_decode = expected_rejected = 0
    replies: list[wire.GoalReply] = []
    for bad in batch:
        decode_errors, rejected, reply = bad.expect()
        expected_decode += decode_errors
        expected_rejected += rejected
        if reply is not None:
            replies.append(reply)
        rig.tool.put(bad.key(), bad.payload)
    wait_until(
        lambda: (
            _counters(rig.fuzzed)[0] >= decode_before + expected_decode
            and _counters(rig.fuzzed)[1] >= rejected_before + expected_rejected
        ),
        what=f"counters {_counters(rig.fuzzed)} after {batch}",
    )
    rig.good_tick()  # the agent still runs and answers exactly like the reference
    assert rig.running.running()
    decode_errors, rejected, accepted = _counters(rig.fuzzed)
    assert decode_errors == decode_before + expected_decode
    assert rejected == rejected_before + expected_rejected
    assert accepted == accepted_before  # no bad goal was ever taken
    # Every goal that can be addressed got a rejection carrying the reason.
    for reply in replies:
        if reply.goal_stamp_s is None:
            continue
        ack = rig.acks["fz"].wait_for(
            lambda a, r=reply: a.goal_stamp_s == r.goal_stamp_s and a.issuer == r.issuer
        )
        assert not ack.accepted and ack.reason
        if reply.goal is None:
            assert ack.reason == f"invalid goal: {reply.reason}"[: wire.MAX_TEXT_LEN]
    rig.assert_no_command_from_bad_data()
    goal = rig.fuzzed.goals.goal  # read under the agent's lock
    assert goal is not None and tuple(goal) == GOAL


def test_nan_goal_from_a_hand_written_client_is_rejected_with_the_reason(rig: Rig) -> None:
    # What a non-Python client could send: x is NaN. Strict decoding fails, but the
    # issuer still gets a rejection it can match by (issuer, stamp).
    raw = {"v": 1, "t": "goal", "r": ROBOT, "x": math.nan, "y": 0.0, "h": None}
    raw |= {"s": 4242.0, "i": "handmade"}
    before = _counters(rig.fuzzed)
    rig.tool.put(wire.goal_key("fz", ROBOT), msgpack.packb(raw))
    ack = rig.acks["fz"].wait_for(lambda a: a.issuer == "handmade")
    assert not ack.accepted and ack.goal_stamp_s == 4242.0 and ack.robot == ROBOT
    assert "field 'x' (x_m): must be finite, got nan" in ack.reason
    after = _counters(rig.fuzzed)
    assert (after[0] - before[0], after[1] - before[1], after[2] - before[2]) == (1, 1, 0)
    assert rig.fuzzed.report.drops.counts.get("goal", 0) >= 1


def test_goto_reports_the_rejection_reason_and_validates_first(
    rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    def goto_args(*argv: str) -> argparse.Namespace:
        parser = argparse.ArgumentParser()
        goto.add_arguments(parser)
        return parser.parse_args([*argv, "--swarm", "fz", "--timeout", "5"])

    # The agent's arena (5 m) is smaller than the one goto checks: the agent rejects it.
    assert goto.send_goal(goto_args(ROBOT, "7", "0", "--arena", "10"), rig.tool) == 1
    err = capsys.readouterr().err.strip()
    assert err == (
        f"{ROBOT} rejected goal (7.00, 0.00): goal (7.0, 0.0): field 'x' (x_m) = 7 m is "
        "outside the arena (+/-5 m)"
    )
    # Outside goto's own arena (when given): refused before anything is sent.
    before = _counters(rig.fuzzed)
    with pytest.raises(InvalidParameterError, match="outside the arena"):
        goto.send_goal(goto_args(ROBOT, "0", "250", "--arena", "100"), rig.tool)
    with pytest.raises(SystemExit):
        goto_args(ROBOT, "nan", "0")
    with GoalIssuer(rig.tool, "fz", "checker") as issuer:
        for x, y in ((math.nan, 0.0), (0.0, math.inf), (2e6, 0.0)):
            with pytest.raises(InvalidParameterError):
                issuer.send(ROBOT, x, y)
        with pytest.raises(InvalidParameterError):
            issuer.send(ROBOT, 0.0, 0.0, math.nan)
        assert issuer.goals_sent == 0
    # Nothing reached the agent: a message sent after them on the same session, counted
    # once it arrives, is a barrier (instead of sleeping and hoping).
    rig.tool.put(wire.goal_key("fz", ROBOT), b"\xc1")
    wait_until(lambda: _counters(rig.fuzzed)[0] >= before[0] + 1, what="the barrier counted")
    assert _counters(rig.fuzzed) == (before[0] + 1, before[1], before[2])
    # The goal of the fuzz run is still the one in force.
    assert tuple(rig.fuzzed.goals.goal) == GOAL  # type: ignore[arg-type]


def pose_warning_allowed(drops: DropLog) -> bool:
    """Whether the next pose drop would be logged (its kind's period since the last)."""
    last = drops._last_log_s.get("pose")
    return last is None or drops.clock() - last >= drops.period_s


def test_drops_are_logged_at_most_once_a_second_per_kind(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    drops = rig.fuzzed.report.drops
    wait_until(lambda: pose_warning_allowed(drops), what="the budget of earlier tests expired")
    key = wire.pose_key("fz", NEIGHBOR)
    with caplog.at_level(logging.WARNING, logger="cbfswarm.agent"):
        before = _counters(rig.fuzzed)[0]
        for i in range(40):
            rig.tool.put(key, b"\xc1" + bytes([i]))
        wait_until(lambda: _counters(rig.fuzzed)[0] >= before + 40, what="40 drops")
        lines = [r.getMessage() for r in caplog.records if "dropped a pose" in r.getMessage()]
        assert len(lines) == 1 and "not valid msgpack" in lines[0]
        wait_until(lambda: pose_warning_allowed(drops), what="a second's budget expired")
        rig.tool.put(key, b"\xc1")
        wait_until(lambda: _counters(rig.fuzzed)[0] >= before + 41, what="one more drop")
        wait_until(
            lambda: sum("dropped a pose" in r.getMessage() for r in caplog.records) >= 2,
            what="second warning",
        )
    lines = [r.getMessage() for r in caplog.records if "dropped a pose" in r.getMessage()]
    assert len(lines) == 2 and "(+39 more pose drops not logged since the last warning)" in lines[1]


# --------------------------------------------------------------------------------------
# Centralized filter: bad safe velocities
# --------------------------------------------------------------------------------------


@st.composite
def wrong_answers(draw: st.DrawFn, tick: int) -> bytes:
    good = wire.SafeVelocity(ROBOT, time.time(), tick, 0.05, -0.05, "optimal")
    kind = draw(
        st.sampled_from(["garbage", "field", "status", "robot", "speed", "far_tick", "tag"])
    )
    if kind == "garbage":
        return draw(st.binary(max_size=100))
    if kind == "field":
        return _mutate(good, draw(st.sampled_from(["vx", "vy", "k", "s", "fs"])), draw(BAD_VALUES))
    if kind == "status":  # a valid token, but no filter outcome the agent knows
        return _mutate(good, "fs", draw(st.sampled_from(["x", "ok", "OPTIMAL", "relaxed"])))
    if kind == "robot":
        return _mutate(good, "r", draw(st.sampled_from([NEIGHBOR, "r2"])))
    if kind == "speed":
        return _mutate(good, draw(st.sampled_from(["vx", "vy"])), draw(st.floats(0.21, 1e6)))
    if kind == "far_tick":
        return _mutate(good, "k", tick + draw(st.integers(11, 2**62)))
    return _mutate(good, "t", "desired")


@pytest.fixture(scope="module")
def central() -> Iterator[dict[str, Any]]:
    config = SimConfig(filter="central", gamma_per_s=1.0)
    with session_pair() as (agent_session, tool, _):
        wheels = Inbox(wire.WheelCommand.decode)
        desired = Inbox(wire.DesiredVelocity.decode)
        statuses = Inbox(wire.AgentStatus.decode)
        subs = [
            tool.declare_subscriber(wire.wheels_key("c", ROBOT), wheels),
            tool.declare_subscriber(wire.desired_key("c", ROBOT), desired),
            tool.declare_subscriber(wire.status_key("c", ROBOT), statuses),
        ]
        agent = Agent(
            AgentOptions(ROBOT, "c", clock="lockstep", central_timeout_s=3.0),
            config,
            agent_session,
        )
        running = Running([agent])
        try:
            statuses.wait_for(lambda s: s.filter_status == "idle")
            _central_tick[0] = _warm_up(tool, desired, wheels)
            yield {"tool": tool, "agent": agent, "wheels": wheels, "desired": desired}
        finally:
            running.close()
            for sub in subs:
                sub.undeclare()


_central_tick = [0]


def _central_tick_payload(k: int) -> bytes:
    stamp = time.time()
    return wire.SimTick(k, 0.0, stamp, (pose(ROBOT, 0.0, 0.0, k, stamp),)).encode()


def _warm_up(tool: zenoh.Session, desired: Inbox, wheels: Inbox) -> int:
    """Publish new ticks until the agent asks for one (the first may be lost before the
    subscriptions are up), answer every question, and return the last tick used.
    Never the same tick twice: each queued copy would wait for its own answer."""
    k = 0
    deadline = time.monotonic() + 10.0
    while not desired.items:
        assert time.monotonic() < deadline, "the agent never asked for a safe velocity"
        k += 1
        tool.put(wire.sim_tick_key("c"), _central_tick_payload(k))
        time.sleep(0.2)
    # Answer every question until the one for tick k, the last published: once one
    # tick arrived, every later one does too (same session, in order), so no question
    # can come after it (this waited for 0.5 s without a new one).
    answered: set[int] = set()
    deadline = time.monotonic() + 30.0
    while k not in answered:
        assert time.monotonic() < deadline, f"no question for tick {k}; answered {answered}"
        for asked in list(desired.items):
            if asked.tick not in answered:
                answer = wire.SafeVelocity(ROBOT, time.time(), asked.tick, 0, 0, "optimal")
                tool.put(wire.safe_velocity_key("c", ROBOT), answer.encode())
                wheels.wait_for(lambda c, t=asked.tick: c.tick == t)
                answered.add(asked.tick)
        desired.wait_any(lambda d: d.tick not in answered, 0.1)
    return k


@settings(max_examples=30, deadline=None, derandomize=True)
@given(data=st.data())
def test_central_agent_uses_only_the_good_safe_velocity(
    central: dict[str, Any], data: st.DataObject
) -> None:
    tool, agent = central["tool"], central["agent"]
    _central_tick[0] += 1
    k = _central_tick[0]
    # Draw everything first: an example hypothesis discards must not leave a question
    # unanswered (the agent would wait central_timeout_s for it).
    answers = data.draw(st.lists(wrong_answers(k), min_size=1, max_size=5))
    vx, vy = data.draw(st.sampled_from([(0.1, 0.0), (-0.2, 0.2), (0.0, 0.15)]))
    tool.put(wire.sim_tick_key("c"), _central_tick_payload(k))
    central["desired"].wait_for(lambda d: d.tick == k)
    before = _counters(agent)[0]
    for payload in answers:
        tool.put(wire.safe_velocity_key("c", ROBOT), payload)
    wait_until(
        lambda: _counters(agent)[0] >= before + len(answers),
        what=f"{_counters(agent)[0] - before} of {answers} counted",
    )
    good = wire.SafeVelocity(ROBOT, time.time(), k, vx, vy, "optimal", 0, 0.001)
    tool.put(wire.safe_velocity_key("c", ROBOT), good.encode())
    command = central["wheels"].wait_for(lambda c: c.tick == k)
    assert (command.vx_mps, command.vy_mps) == (vx, vy)
    assert _counters(agent)[0] == before + len(answers)


# --------------------------------------------------------------------------------------
# Realtime: poses from the pose keys and from frames
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("pose_source", ["poses", "frames"])
def test_realtime_agent_ignores_bad_poses_and_future_stamps(pose_source: str) -> None:
    config = SimConfig(gamma_per_s=1.0, dt_s=0.05)
    swarms = ("rfz", "rref")
    with session_pair() as (agent_session, tool, _):
        wheels = {s: Inbox(wire.WheelCommand.decode) for s in swarms}
        acks = {s: Inbox(wire.GoalAck.decode) for s in swarms}
        subs = [tool.declare_subscriber(wire.wheels_key(s, ROBOT), wheels[s]) for s in swarms]
        subs += [tool.declare_subscriber(wire.goal_ack_key(s, ROBOT), acks[s]) for s in swarms]
        agents = [
            Agent(
                AgentOptions(ROBOT, s, clock="realtime", pose_source=pose_source),  # type: ignore[arg-type]
                config,
                agent_session,
            )
            for s in swarms
        ]
        running = Running(agents)
        try:
            for i, swarm in enumerate(swarms):
                put_until_acked(
                    tool, swarm, wire.Goal(ROBOT, 0.0, 1.0, None, 5.0 + i, "t"), acks[swarm]
                )
            now = time.time()
            if pose_source == "poses":
                bad = [
                    _mutate(pose(ROBOT, 0.5, 0.5), "x", math.nan),
                    _mutate(pose(ROBOT, 0.5, 0.5), "x", 1e300),
                    pose(ROBOT, 0.5, 0.5, stamp=now + 1000.0).encode(),  # would shadow the rest
                    pose(NEIGHBOR, 0.5, 0.5).encode(),  # on r0's key
                    b"\xc1",
                ]
                for payload in bad:
                    tool.put(wire.pose_key("rfz", ROBOT), payload)
            else:
                future = wire.SimTick(1, 0.0, now + 1000.0, (pose(ROBOT, 0.5, 0.5, 1),))
                shadow = wire.SimTick(1, 0.0, now, (pose(ROBOT, 0.5, 0.5, 1, now + 1000),))
                nested = wire.SimTick(1, 0.0, now, (pose(ROBOT, 0.5, 0.5, 2),)).encode()
                for payload in (future.encode(), shadow.encode(), nested, b"\x00"):
                    tool.put(wire.sim_tick_key("rfz"), payload)
            expected = 5 if pose_source == "poses" else 4
            wait_until(lambda: _counters(agents[0])[0] >= expected, what="bad poses counted")
            # Several realtime steps with only bad data (without a pose the agent brakes
            # every period): three more commands.
            seen = len(wheels["rfz"].items)
            wait_until(lambda: len(wheels["rfz"].items) >= seen + 3, what="three more steps")
            assert _counters(agents[0])[0] == expected
            assert all(c.pose_stamp_s is None and c.vx_mps == 0.0 for c in wheels["rfz"].items)
            assert agents[0].neighbors.get(ROBOT) is None
            # Now a good pose: both agents drive from it, identically.
            stamp = time.time()
            good = pose(ROBOT, 0.0, 0.0, tick=7, stamp=stamp)
            for swarm in swarms:
                if pose_source == "poses":
                    tool.put(wire.pose_key(swarm, ROBOT), good.encode())
                else:
                    tool.put(
                        wire.sim_tick_key(swarm),
                        wire.SimTick(7, 0.0, stamp, (good,)).encode(),
                    )
            fuzzed = wheels["rfz"].wait_for(lambda c: c.pose_stamp_s == stamp)
            reference = wheels["rref"].wait_for(lambda c: c.pose_stamp_s == stamp)
            assert same_command(fuzzed, reference)
            assert fuzzed.vy_mps == pytest.approx(0.2) and fuzzed.vx_mps == 0.0
            assert all(c.pose_stamp_s in (None, stamp) for c in wheels["rfz"].items)
            assert running.running()
        finally:
            running.close()
            for sub in subs:
                sub.undeclare()
