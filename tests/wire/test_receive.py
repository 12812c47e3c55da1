"""The receiver's checks, message by message (no network): the key, the roster, the
frame size, the limits, the receiver's own check, and what each drop is counted as."""

from __future__ import annotations

import time
from dataclasses import dataclass

import pytest

from cbfswarm import wire
from cbfswarm.errors import DecodeError
from cbfswarm.wire.keys import pose_key, robot_key
from cbfswarm.wire.messages import sim_tick_payload_limit
from cbfswarm.wire.receive import SPEED_TOLERANCE, Limits, Problem, Receiver
from tests.support.messages import pose

SWARM = "s"


class Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class Sample:
    key_expr: str
    payload: Payload


def sample(key: str, message: wire.Message | bytes) -> Sample:
    data = message if isinstance(message, bytes) else message.encode()
    return Sample(key, Payload(data))


def tick(*poses: wire.Pose, stamp: float | None = None) -> wire.SimTick:
    return wire.SimTick(1, 0.0, time.time() if stamp is None else stamp, poses)


def test_wildcard_keys_and_strangers_are_counted_with_their_reason() -> None:
    receiver = Receiver("t", roster={"r0", "r1"})
    stranger = tick(pose("zz", 0.0, 0.0, 1))
    assert receiver.decode(sample("cbfswarm/s/sim/tick", stranger), wire.SimTick) is None
    wildcard = pose("r0", 0.0, 0.0)
    assert receiver.decode(sample("cbfswarm/s/*/pose", wildcard), wire.Pose, robot_key=True) is None
    assert receiver.drops.reasons == {"sim_tick/roster": 1, "pose/key": 1}


def test_a_valid_message_passes_every_check() -> None:
    receiver = Receiver("t", roster={"r0", "r1"}, limits=Limits(arena_half_size_m=5.0))
    message = pose("r1", 1.0, -1.0)
    decoded = receiver.decode(sample(pose_key(SWARM, "r1"), message), wire.Pose, robot_key=True)
    assert decoded == message
    frame = tick(pose("r0", 0.0, 0.0), pose("r1", 1.0, 0.0))
    assert receiver.decode(sample("cbfswarm/s/sim/tick", frame), wire.SimTick) == frame
    assert receiver.dropped == 0 and receiver.drops.reasons == {}
    # Without a roster, any valid id is accepted.
    anyone = Receiver("t")
    assert anyone.decode(sample(pose_key(SWARM, "zz"), pose("zz", 0, 0)), wire.Pose, robot_key=True)
    assert anyone.max_frame_bytes is None and anyone.stranger(("zz",)) is None


def test_a_message_naming_another_robot_than_its_key_is_dropped() -> None:
    seen: list[str] = []
    receiver = Receiver("t", roster={"r0", "r1"}, on_drop=seen.append)
    spoof = sample(pose_key(SWARM, "r0"), pose("r1", 0.0, 0.0))
    assert receiver.decode(spoof, wire.Pose, robot_key=True) is None
    assert receiver.drops.reasons == {"pose/key": 1}
    assert seen == [
        "cannot decode pose message: message names robot 'r1' but came on the key of 'r0'"
    ]
    # Without robot_key the key is not compared (the frame's own key has no robot).
    assert receiver.decode(spoof, wire.Pose) is not None


def test_strangers_are_dropped_whole_and_named() -> None:
    receiver = Receiver("t", roster={"r0"})
    assert receiver.decode(sample(pose_key(SWARM, "r9"), pose("r9", 0, 0)), wire.Pose) is None
    frame = tick(pose("r0", 0, 0), pose("r1", 0, 0))  # one stranger is enough
    assert receiver.decode(sample("cbfswarm/s/sim/tick", frame), wire.SimTick) is None
    assert receiver.drops.reasons == {"pose/roster": 1, "sim_tick/roster": 1}
    problem = receiver.stranger([f"x{i}" for i in range(7)] + ["r0"])
    assert problem is not None and problem.category == "roster"
    assert problem.text == "unknown robot id(s) ['x0', 'x1', 'x2', 'x3', 'x4'] and 2 more"
    six = receiver.stranger([f"x{i}" for i in range(6)])
    assert six is not None and six.text.endswith("'x4'] and 1 more")
    five = receiver.stranger([f"x{i}" for i in range(5)])
    assert five is not None and five.text.endswith("'x4']")
    assert receiver.stranger(["x1"]).text == "unknown robot id(s) ['x1']"  # type: ignore[union-attr]
    assert receiver.stranger(["r0"]) is None


def test_a_message_without_a_robot_on_a_robot_key_is_checked_as_the_keys_robot() -> None:
    """A decoder whose messages carry no robot (the protocol allows any): the key's robot
    must then be on the roster."""

    class Blob:
        TYPE_TAG = "blob"

        @staticmethod
        def decode(payload: bytes) -> bytes:
            return payload

    receiver = Receiver("t", roster={"r0"})
    assert receiver.decode(sample(pose_key(SWARM, "r0"), b"x"), Blob, robot_key=True) == b"x"
    assert receiver.decode(sample(pose_key(SWARM, "r9"), b"x"), Blob, robot_key=True) is None
    assert receiver.drops.reasons == {"blob/roster": 1}


def test_frames_bigger_than_the_roster_can_fill_are_dropped_before_decoding() -> None:
    receiver = Receiver("t", roster={"r0", "r1"})
    limit = sim_tick_payload_limit(2)
    assert receiver.max_frame_bytes == limit
    frame = tick(pose("r0", 0, 0), pose("r1", 0, 0)).encode()
    padded = frame + b"\0" * (limit - len(frame))  # exactly the limit: decoded (and refused)
    assert receiver.decode(sample("cbfswarm/s/sim/tick", padded), wire.SimTick) is None
    assert receiver.drops.reasons == {"sim_tick/decode": 1}
    too_big = padded + b"\0"
    assert receiver.decode(sample("cbfswarm/s/sim/tick", too_big), wire.SimTick) is None
    assert receiver.drops.reasons == {"sim_tick/decode": 1, "sim_tick/too_big": 1}
    # Only frames: another kind that big goes to its own decoder.
    big_pose = sample(pose_key(SWARM, "r0"), b"\x91" + b"\0" * limit)
    assert receiver.decode(big_pose, wire.Pose) is None
    assert "pose/too_big" not in receiver.drops.reasons


def test_fields_beyond_the_limits_are_dropped_by_role() -> None:
    limits = Limits(arena_half_size_m=2.0, position_margin_m=0.5, max_speed_mps=0.2)
    receiver = Receiver("t", roster={"r0", "r1"}, limits=limits)
    ahead = pose("r0", 0, 0, None, time.time() + wire.MAX_FUTURE_STAMP_S + 5.0)
    assert receiver.decode(sample(pose_key(SWARM, "r0"), ahead), wire.Pose) is None
    outside = tick(pose("r0", 0, 0), pose("r1", 0, -2.6))
    assert receiver.decode(sample("cbfswarm/s/sim/tick", outside), wire.SimTick) is None
    assert receiver.drops.reasons == {"pose/future_stamp": 1, "sim_tick/outside_arena": 1}


def test_the_receivers_own_check_drops_with_its_reason() -> None:
    receiver = Receiver("t", roster={"r0"})
    message = sample(pose_key(SWARM, "r0"), pose("r0", 0, 0))
    assert receiver.decode(message, wire.Pose, lambda m: None) is not None
    assert receiver.decode(message, wire.Pose, lambda m: "not today") is None
    assert receiver.decode(message, wire.Pose, lambda m: Problem("jump", "too far")) is None
    assert receiver.drops.reasons == {"pose/check": 1, "pose/jump": 1}

    def broken(message: object) -> None:
        raise RuntimeError("bug")

    assert receiver.decode(message, wire.Pose, broken) is None  # never raises
    assert receiver.drops.reasons["pose/error"] == 1
    assert receiver.dropped == 3


def test_undecodable_payloads_and_bad_keys_are_counted() -> None:
    receiver = Receiver("t", roster={"r0"})
    assert receiver.decode(sample(pose_key(SWARM, "r0"), b"\xc1"), wire.Pose) is None
    assert receiver.drops.reasons == {"pose/decode": 1}
    assert receiver.key_robot(sample(pose_key(SWARM, "r0"), b"")) == "r0"
    assert receiver.key_robot(sample(pose_key(SWARM, "r0"), b""), "pose") == "r0"
    assert receiver.key_robot(sample(pose_key(SWARM, "r0"), b""), "wheels") is None
    assert receiver.key_robot(sample("cbfswarm/s/r0", b"")) is None
    assert receiver.drops.reasons == {"pose/decode": 1, "key/key": 2}
    assert robot_key(SWARM, "r0", "pose") == pose_key(SWARM, "r0")


def test_limits_at_their_bounds_pass_and_just_beyond_fail() -> None:
    now = 1000.0
    limits = Limits(
        max_future_stamp_s=0.5, arena_half_size_m=2.0, position_margin_m=0.5, max_speed_mps=0.2
    )
    assert limits.problem(pose("r0", 2.5, -2.5, None, now + 0.5), now) is None
    assert limits.problem(pose("r0", 0.0, 0.0, None, now + 0.5001), now).category == "future_stamp"  # type: ignore[union-attr]
    assert limits.problem(pose("r0", -2.5001, 0.0, None, now), now).category == "outside_arena"  # type: ignore[union-attr]
    assert limits.problem(wire.Goal("r0", -2.0, 2.0, None, now, "op"), now) is None
    goal = limits.problem(wire.Goal("r0", 0.0, -2.0001, None, now, "op"), now)
    assert goal is not None and goal.text == (
        "field 'y' (y_m) = -2.0001 m is outside the arena (+/-2 m)"
    )
    top = 0.2 * (1.0 + 1e-3)
    assert limits.problem(wire.SafeVelocity("r0", now, 3, top, -top, "optimal"), now) is None
    fast = limits.problem(wire.SafeVelocity("r0", now, 3, 0.0, -top - 1e-6, "optimal"), now)
    assert fast is not None and fast.category == "too_fast"
    assert fast.text.endswith("exceeds the speed limit 0.2 m/s")
    # No arena, no speed limit: only the stamp.
    free = Limits(max_future_stamp_s=0.5)
    assert free.problem(pose("r0", 1e6, -1e6, None, now), now) is None
    assert free.problem(wire.SafeVelocity("r0", now, 3, 5.0, 0.0, "optimal"), now) is None
    assert free.problem("not a message", now) is None
    ahead = free.problem(pose("r0", 0.0, 0.0, None, now + 2.0), now)
    assert ahead is not None and str(ahead) == ahead.text
    assert ahead.text == (
        "field 's' (stamp_s) = 1002.000 s is 2 s ahead of this clock (clock-skew bound 0.5 s)"
    )


def test_fields_after_an_empty_one_are_still_checked() -> None:
    """A wheel command without a planar velocity (None) still has its pose stamp checked."""
    now = 1000.0
    command = wire.WheelCommand("r1", now, 0.0, 0.0, 0.1, 0.0, None, None, None, now + 5.0)
    found = Limits(max_future_stamp_s=0.5).problem(command, now)
    assert found is not None and found.category == "future_stamp"
    assert "pose_stamp_s" in found.text


def test_a_speed_exactly_at_the_limit_passes() -> None:
    limit = 0.2 * (1.0 + SPEED_TOLERANCE) + 1e-9
    limits = Limits(max_speed_mps=0.2)
    assert limits.problem(wire.SafeVelocity("r0", 5.0, 3, limit, -limit, "optimal"), 5.0) is None


@pytest.mark.parametrize("robot", ["r0", "r1"])
def test_every_nested_pose_is_checked_and_named(robot: str) -> None:
    limits = Limits(arena_half_size_m=1.0)
    poses = [pose("r0", 0.0, 0.0, 1, 5.0), pose("r1", 0.0, 0.0, 1, 5.0)]
    poses[int(robot[1])] = pose(robot, 0.0, 1.5, 1, 5.0)
    found = limits.problem(wire.SimTick(1, 0.0, 5.0, tuple(poses)), 5.0)
    assert found is not None and found.text.startswith(f"pose of {robot!r}: field 'y' (y_m)")


def test_a_key_error_raised_by_the_decoder_is_counted_as_its_kind() -> None:
    class Refusing:
        TYPE_TAG = "odd"

        @staticmethod
        def decode(payload: bytes) -> None:
            raise DecodeError("odd", "no")

    receiver = Receiver("t")
    assert receiver.decode(sample(pose_key(SWARM, "r0"), b"x"), Refusing) is None
    assert receiver.drops.reasons == {"odd/decode": 1}
