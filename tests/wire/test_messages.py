"""Tests of the wire protocol: key expressions and message encode / decode."""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbfswarm import wire as proto
from cbfswarm.errors import CbfSwarmError, DecodeError, InvalidParameterError, ProtocolError
from cbfswarm.wire import (
    MAX_PAYLOAD_BYTES,
    MAX_SIM_TICK_POSES,
    MAX_TEXT_LEN,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    AgentStatus,
    DesiredVelocity,
    Goal,
    GoalAck,
    Message,
    Pose,
    RobotKey,
    SafeVelocity,
    ShareClaims,
    SimTick,
    WheelCommand,
    decode_any,
    parse_robot_key,
)
from tests.support.messages import msgpack_values
from tests.support.wire_strategies import (
    goals,
    ids,
    messages,
    robot_ids,
)

SETTINGS = settings(derandomize=True, max_examples=150, deadline=None)


def _valid_pose() -> Pose:
    return Pose("db01", 12.5, "world", 1.0, -2.0, 0.25, "sim", 7)


def _valid_examples() -> list[Message]:
    pose = _valid_pose()
    return [
        pose,
        WheelCommand("db01", 1.0, 0.5, -0.5, 0.1, 2.0, 3),
        Goal("db01", 1.0, 2.0, None, 3.0, "operator"),
        GoalAck("db01", False, "outside arena", 4.0, "operator", 3.0),
        AgentStatus(robot="db01", stamp_s=5.0, tick=9, filter_status="ok", pose_age_s=0.01),
        DesiredVelocity("db01", 6.0, 10, 0.1, 0.2),
        SafeVelocity("db01", 6.5, 10, 0.05, 0.1, "ok"),
        ShareClaims("db01", 7, 100.0, ("db02", "db03"), (0.012, -0.5)),
        SimTick(7, 0.7, 100.0, (pose, Pose("db02", 12.5, "world", 0.0, 0.0, 0.0, "sim", 7))),
    ]


def _wire(message: Message) -> dict[str, Any]:
    data: dict[str, Any] = msgpack.unpackb(message.encode())
    return data


def _pack(data: object) -> bytes:
    payload: bytes = msgpack.packb(data)
    return payload


def _decode_error(decode: Any, payload: object) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(payload)
    return info.value


# --------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------


@SETTINGS
@given(message=messages)
def test_round_trip_every_message(message: Message) -> None:
    payload = message.encode()
    assert isinstance(payload, bytes)
    assert len(payload) <= type(message).MAX_PAYLOAD_BYTES
    assert type(message).decode(payload) == message
    assert decode_any(payload) == message


@pytest.mark.parametrize("message", _valid_examples(), ids=lambda m: type(m).__name__)
def test_round_trip_examples_and_header(message: Message) -> None:
    data = _wire(message)
    assert data["v"] == PROTOCOL_VERSION
    assert data["t"] == type(message).TYPE_TAG
    assert message.version == PROTOCOL_VERSION
    assert type(message).decode(message.encode()) == message
    assert type(decode_any(message.encode())) is type(message)
    # bytearray and memoryview payloads are accepted too.
    assert type(message).decode(bytearray(message.encode())) == message  # type: ignore[arg-type]
    assert decode_any(memoryview(message.encode())) == message  # type: ignore[arg-type]


def test_message_types_cover_every_class() -> None:
    assert set(MESSAGE_TYPES) == {
        "pose",
        "wheels",
        "goal",
        "goal_ack",
        "status",
        "desired",
        "safe_velocity",
        "sim_tick",
        "shares",
    }
    for tag, cls in MESSAGE_TYPES.items():
        assert tag == cls.TYPE_TAG


def test_pose_wire_format_is_stable() -> None:
    # Golden payload: changing it breaks every non-Python client, so bump the version.
    assert _wire(_valid_pose()) == {
        "v": 1,
        "t": "pose",
        "r": "db01",
        "s": 12.5,
        "f": "world",
        "x": 1.0,
        "y": -2.0,
        "th": 0.25,
        "src": "sim",
        "k": 7,
    }


def test_goal_wire_format_is_stable() -> None:
    assert _wire(Goal("db01", 1.0, 2.0, 0.5, 3.0, "operator")) == {
        "v": 1,
        "t": "goal",
        "r": "db01",
        "x": 1.0,
        "y": 2.0,
        "h": 0.5,
        "s": 3.0,
        "i": "operator",
    }


def test_hand_written_goal_from_other_client_decodes() -> None:
    # What a non-Python client (e.g. the docs example) sends; JS encoders send 1.0 as 1.
    payload = _pack(
        {"v": 1, "t": "goal", "r": "db01", "x": 1, "y": -2.5, "h": None, "s": 0, "i": "cli"}
    )
    goal = Goal.decode(payload)
    assert goal == Goal("db01", 1.0, -2.5, None, 0.0, "cli")
    assert type(goal.x_m) is float
    assert type(goal.stamp_s) is float


def test_sim_tick_poses_are_nested_maps_without_header() -> None:
    tick = _valid_examples()[-1]
    assert isinstance(tick, SimTick)
    data = _wire(tick)
    assert isinstance(data["p"], list)
    assert data["p"][0] == {k: v for k, v in _wire(tick.poses[0]).items() if k not in "vt"}


def test_large_sim_tick_round_trips() -> None:
    pose_list = [
        Pose(f"duckiebot_{i:05d}", 1.0, "world", float(i), 2.0, 0.3, "sim", 3)
        for i in range(MAX_SIM_TICK_POSES)
    ]
    tick = SimTick(3, 0.3, 10.0, tuple(pose_list))
    payload = tick.encode()
    assert len(payload) > MAX_PAYLOAD_BYTES // 2
    assert SimTick.decode(payload) == tick


def _worst_case_sim_tick(count: int) -> SimTick:
    long_frame = "f" * proto.MAX_TOKEN_LEN
    far = proto.MAX_ABS_POSITION_M
    stamp = proto.MAX_STAMP_S
    angle = -proto.MAX_ABS_ANGLE_RAD
    pose_list = tuple(
        Pose("r" * 59 + f"{i:05d}", stamp, long_frame, -far, far, angle, "odometry", proto.MAX_INT)
        for i in range(count)
    )
    return SimTick(proto.MAX_INT, stamp, stamp, pose_list)


def test_worst_case_sim_tick_fits_in_its_limit() -> None:
    payload = _worst_case_sim_tick(MAX_SIM_TICK_POSES).encode()
    assert len(payload) <= proto.MAX_SIM_TICK_PAYLOAD_BYTES


@pytest.mark.parametrize("count", [0, 1, 16, 500])
def test_worst_case_frame_of_a_roster_fits_the_roster_limit(count: int) -> None:
    # A receiver that knows the roster drops bigger frames before decoding them: the
    # limit must never cut a valid frame of that many robots.
    payload = _worst_case_sim_tick(count).encode()
    assert len(payload) <= proto.sim_tick_payload_limit(count)
    assert proto.sim_tick_payload_limit(count) < len(payload) + 400 + 10 * count


# --------------------------------------------------------------------------------------
# Construction-time validation
# --------------------------------------------------------------------------------------


def test_construction_coerces_numbers() -> None:
    pose = Pose("db01", 1, "world", 2, 3, 0, "mocap")
    assert (type(pose.stamp_s), type(pose.x_m), pose.tick) == (float, float, None)
    tick = SimTick(1, 0.0, 0.0, [pose])  # type: ignore[arg-type]
    assert tick.poses == (pose,)
    assert hash(tick) == hash(SimTick(1, 0.0, 0.0, (pose,)))


@pytest.mark.parametrize(
    ("build", "name"),
    [
        (lambda: Pose("db01", -1.0, "world", 0.0, 0.0, 0.0, "sim"), "stamp_s"),
        (lambda: Pose("db01", 0.0, "world", math.nan, 0.0, 0.0, "sim"), "x_m"),
        (lambda: Pose("db01", 0.0, "world", 0.0, 0.0, math.inf, "sim"), "theta_rad"),
        (lambda: Pose("db01", 0.0, "world", 0.0, 0.0, 0.0, "gps"), "source"),
        (lambda: Pose("db01", 0.0, "wo rld", 0.0, 0.0, 0.0, "sim"), "frame"),
        (lambda: Pose("db/01", 0.0, "world", 0.0, 0.0, 0.0, "sim"), "robot"),
        (lambda: Pose("sim", 0.0, "world", 0.0, 0.0, 0.0, "sim"), "robot"),
        (lambda: Pose("db01", 0.0, "world", 0.0, 0.0, 0.0, "sim", -1), "tick"),
        (lambda: Pose("db01", 0.0, "world", 0.0, 0.0, 0.0, "sim", True), "tick"),
        (lambda: Pose("db01", 0.0, "world", 0.0, 0.0, 0.0, "sim", 1.0), "tick"),  # type: ignore[arg-type]
        (lambda: Pose("db01", 0.0, "world", True, 0.0, 0.0, "sim"), "x_m"),
        (lambda: Pose("db01", 0.0, "world", 0.0, 0.0, 0.0, "sim", 2**63), "tick"),
        (lambda: Pose("db01", 0.0, "world", 10**400, 0.0, 0.0, "sim"), "x_m"),
        (lambda: WheelCommand("db01", 0.0, 1.5, 0.0, 0.0, 0.0), "left"),
        (lambda: WheelCommand("db01", 0.0, 0.0, -1.01, 0.0, 0.0), "right"),
        (lambda: Goal("db01", 0.0, 0.0, math.nan, 0.0, "op"), "heading_rad"),
        (lambda: Goal("db01", 0.0, 0.0, None, 0.0, "o*p"), "issuer"),
        (lambda: GoalAck("db01", 1, "", 0.0, "op"), "accepted"),  # type: ignore[arg-type]
        (lambda: GoalAck("db01", True, "x" * (MAX_TEXT_LEN + 1), 0.0, "op"), "reason"),
        (lambda: GoalAck("db01", True, "\ud800", 0.0, "op"), "reason"),
        (lambda: AgentStatus(robot="db01", stamp_s=0.0, tick=0, filter_status=""), "filter_status"),
        (
            lambda: AgentStatus(
                robot="db01", stamp_s=0.0, tick=0, filter_status="ok", solve_time_s=-1e-3
            ),
            "solve_time_s",
        ),
        (lambda: SafeVelocity("db01", 0.0, 0, 0.0, 0.0, 3), "status"),  # type: ignore[arg-type]
        (lambda: SimTick(0, 0.0, 0.0, (_valid_pose(), _valid_pose())), "poses"),
        (lambda: SimTick(0, 0.0, 0.0, ("not a pose",)), "poses"),  # type: ignore[arg-type]
        (lambda: SimTick(0, 0.0, 0.0, None), "poses"),  # type: ignore[arg-type]
    ],
)
def test_construction_rejects_invalid_values(build: Any, name: str) -> None:
    with pytest.raises(InvalidParameterError) as info:
        build()
    assert info.value.name == name
    assert isinstance(info.value, ValueError)
    assert len(str(info.value)) < 400


def test_construction_error_keeps_original_value_but_short_message() -> None:
    reason = "x" * 5000
    with pytest.raises(InvalidParameterError) as info:
        GoalAck("db01", False, reason, 0.0, "op")
    assert info.value.value == reason
    assert len(str(info.value)) < 300


def test_messages_are_frozen() -> None:
    pose = _valid_pose()
    with pytest.raises(AttributeError):
        pose.x_m = 3.0  # type: ignore[misc]


# --------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("build", "topic"),
    [
        (proto.pose_key, "pose"),
        (proto.wheels_key, "wheels"),
        (proto.goal_key, "goal"),
        (proto.goal_ack_key, "goal_ack"),
        (proto.status_key, "status"),
        (proto.desired_key, "desired"),
        (proto.safe_velocity_key, "safe_velocity"),
        (proto.alive_key, "alive"),
    ],
)
def test_robot_keys(build: Any, topic: str) -> None:
    assert build("lab", "db01") == f"cbfswarm/lab/db01/{topic}"
    assert build("lab", "*") == f"cbfswarm/lab/*/{topic}"
    assert build("*", "*") == f"cbfswarm/*/*/{topic}"
    assert parse_robot_key(build("lab", "db01")) == RobotKey("lab", "db01", topic)
    assert proto.robot_key("lab", "db01", topic) == build("lab", "db01")


def test_swarm_keys() -> None:
    assert proto.sim_tick_key("lab") == "cbfswarm/lab/sim/tick"
    assert proto.swarm_key("lab") == "cbfswarm/lab/**"
    assert proto.sim_tick_key("*") == "cbfswarm/*/sim/tick"


@SETTINGS
@given(swarm=ids, robot=robot_ids, topic=st.sampled_from(sorted(proto.ROBOT_TOPICS)))
def test_key_round_trip(swarm: str, robot: str, topic: str) -> None:
    key = proto.robot_key(swarm, robot, topic)
    swarm_out, robot_out, topic_out = parse_robot_key(key)
    assert (swarm_out, robot_out, topic_out) == (swarm, robot, topic)


BAD_IDS = [
    "",
    "a/b",
    "a*",
    "**",
    "a$b",
    "$*",
    "a?b",
    "a#b",
    "a b",
    "db01\n",
    "é",
    "x" * 65,
    "@admin",
]


@pytest.mark.parametrize("bad", [*BAD_IDS, None, 3, b"db01"])
def test_bad_ids_rejected_when_building_keys(bad: Any) -> None:
    with pytest.raises(InvalidParameterError) as info:
        proto.pose_key("lab", bad)
    assert info.value.name == "robot"
    with pytest.raises(InvalidParameterError) as info:
        proto.pose_key(bad, "db01")
    assert info.value.name == "swarm"
    with pytest.raises(InvalidParameterError):
        proto.sim_tick_key(bad)
    assert not proto.is_valid_id(bad)


def test_reserved_robot_id_and_unknown_topic_rejected() -> None:
    with pytest.raises(InvalidParameterError):
        proto.pose_key("lab", "sim")
    with pytest.raises(InvalidParameterError):
        proto.robot_key("lab", "db01", "tick")
    with pytest.raises(InvalidParameterError):
        proto.robot_key("lab", "db01", ["pose"])  # type: ignore[arg-type]
    assert proto.validate_id("swarm", "lab") == "lab"
    assert proto.is_valid_id("x" * 64)


@pytest.mark.parametrize(
    "key",
    [
        "cbfswarm/lab/db01",
        "cbfswarm/lab/db01/pose/extra",
        "other/lab/db01/pose",
        "cbfswarm/lab/*/pose",
        "cbfswarm/*/db01/pose",
        "cbfswarm/lab/db01/unknown",
        "cbfswarm/lab/sim/tick",
        "cbfswarm/lab//pose",
        "cbfswarm/l$b/db01/pose",
        "",
    ],
)
def test_parse_robot_key_rejects(key: str) -> None:
    error = _decode_error(parse_robot_key, key)
    assert error.kind == "key"


def test_parse_robot_key_rejects_non_str() -> None:
    assert _decode_error(parse_robot_key, b"cbfswarm/lab/db01/pose").kind == "key"


# --------------------------------------------------------------------------------------
# Decoding garbage: only DecodeError
# --------------------------------------------------------------------------------------

DECODERS = [decode_any, *(cls.decode for cls in MESSAGE_TYPES.values())]


@SETTINGS
@given(payload=st.binary(max_size=256))
def test_random_bytes_raise_only_decode_error(payload: bytes) -> None:
    for decode in DECODERS:
        with contextlib.suppress(DecodeError):
            decode(payload)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(value=msgpack_values)
def test_random_msgpack_values_raise_only_decode_error(value: object) -> None:
    payload = _pack(value)
    for decode in DECODERS:
        with contextlib.suppress(DecodeError):
            decode(payload)


@settings(
    derandomize=True, max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(data=st.data(), message=messages, value=msgpack_values)
def test_mutated_valid_messages_decode_or_raise_decode_error(
    data: st.DataObject, message: Message, value: object
) -> None:
    raw = _wire(message)
    key = data.draw(st.sampled_from(sorted(raw)))
    raw[key] = value
    payload = _pack(raw)
    for decode in (decode_any, type(message).decode):
        try:
            decoded = decode(payload)
        except DecodeError:
            continue
        assert type(decoded) is type(message)
        # Whatever was accepted must re-encode into something that decodes the same.
        assert type(message).decode(decoded.encode()) == decoded


@SETTINGS
@given(payload=st.binary(min_size=1, max_size=64))
def test_truncated_and_appended_payloads(payload: bytes) -> None:
    valid = _valid_pose().encode()
    for candidate in (valid[: len(payload) % len(valid)], valid + payload, payload + valid):
        with contextlib.suppress(DecodeError):
            Pose.decode(candidate)


# --------------------------------------------------------------------------------------
# Structurally valid but wrong messages
# --------------------------------------------------------------------------------------


def _pose_wire(**changes: object) -> bytes:
    raw = _wire(_valid_pose())
    for key, value in changes.items():
        if value is _DELETE:
            del raw[key]
        else:
            raw[key] = value
    return _pack(raw)


_DELETE = object()


@pytest.mark.parametrize(
    ("payload", "reason_part"),
    [
        (_pose_wire(v=2), "unsupported protocol version 2"),
        (_pose_wire(v=0), "unsupported protocol version 0"),
        (_pose_wire(v=True), "'v' must be an int, got bool"),
        (_pose_wire(v="1"), "'v' must be an int, got str"),
        (_pose_wire(v=_DELETE), "missing protocol version"),
        (_pose_wire(t="goal"), "type tag mismatch: expected 'pose', got 'goal'"),
        (_pose_wire(t=_DELETE), "missing type tag"),
        (_pose_wire(t=1), "type tag 't' must be a str"),
        (_pose_wire(th=_DELETE), "missing field(s) ['th']"),
        (_pose_wire(k=_DELETE), "missing field(s) ['k']"),
        (_pose_wire(extra=1), "unknown field(s) 'extra'"),
        (_pose_wire(x=math.nan), "field 'x' (x_m): must be finite, got nan"),
        (_pose_wire(y=math.inf), "field 'y' (y_m): must be finite, got inf"),
        (_pose_wire(th=-math.inf), "field 'th' (theta_rad): must be finite"),
        (_pose_wire(x=True), "field 'x' (x_m): must be a number, got bool"),
        (_pose_wire(x="1.0"), "field 'x' (x_m): must be a number, got str"),
        (_pose_wire(x=None), "field 'x' (x_m): must be a number, got NoneType"),
        (_pose_wire(k=True), "field 'k' (tick): must be an int, got bool"),
        (_pose_wire(k=7.0), "field 'k' (tick): must be an int, got float"),
        (_pose_wire(k=-1), "field 'k' (tick): must be in [0, 2**63 - 1]"),
        (_pose_wire(k=2**64 - 1), "field 'k' (tick): must be in [0, 2**63 - 1]"),
        (_pose_wire(s=-0.5), "field 's' (stamp_s): must be in [0.0, "),
        (_pose_wire(r="db/01"), "field 'r' (robot): 'db/01' does not match"),
        (_pose_wire(r="*"), "field 'r' (robot): '*' does not match"),
        (_pose_wire(r="x" * 65), "does not match"),
        (_pose_wire(r=""), "does not match"),
        (_pose_wire(r="sim"), "field 'r' (robot): 'sim' is reserved"),
        (_pose_wire(r=b"db01"), "field 'r' (robot): must be a str, got bytes"),
        (_pose_wire(f="f" * 65), "field 'f' (frame)"),
        (_pose_wire(src="gps"), "field 'src' (source): must be one of"),
        (_pack([1, 2]), "top level must be a map, got list"),
        (_pack(3), "top level must be a map, got int"),
        (b"", "empty payload"),
        (b"\xc1", "not valid msgpack"),
        (_valid_pose().encode()[:-1], "not valid msgpack"),
        (_valid_pose().encode() + b"\x00", "not valid msgpack"),
        (_pack({1: 2}), "not valid msgpack"),
        (b"\xa2\xff\xfe", "not valid msgpack"),  # invalid UTF-8 str
        (b"\x00" * (MAX_PAYLOAD_BYTES + 1), f"limit is {MAX_PAYLOAD_BYTES}"),
    ],
)
def test_wrong_pose_payloads(payload: bytes, reason_part: str) -> None:
    error = _decode_error(Pose.decode, payload)
    assert error.kind == "pose"
    assert reason_part in error.reason
    assert reason_part in str(error)
    assert isinstance(error, ProtocolError)
    assert isinstance(error, CbfSwarmError)
    assert isinstance(error, ValueError)


@pytest.mark.parametrize("payload", ["text", None, 12, [1], {"v": 1}])
def test_non_bytes_payload(payload: Any) -> None:
    assert "payload must be bytes" in _decode_error(Pose.decode, payload).reason
    assert "payload must be bytes" in _decode_error(decode_any, payload).reason


def _wire_of(message: Message, **changes: object) -> bytes:
    raw = _wire(message)
    raw.update(changes)
    return _pack(raw)


@pytest.mark.parametrize(
    ("decode", "payload", "reason_part"),
    [
        (
            WheelCommand.decode,
            _wire_of(WheelCommand("db01", 0.0, 0.0, 0.0, 0.0, 0.0), dl=1.5),
            "field 'dl' (left): must be in [-1.0, 1.0], got 1.5",
        ),
        (
            WheelCommand.decode,
            _wire_of(WheelCommand("db01", 0.0, 0.0, 0.0, 0.0, 0.0), dr=-1.0001),
            "field 'dr' (right): must be in [-1.0, 1.0]",
        ),
        (
            WheelCommand.decode,
            _wire_of(WheelCommand("db01", 0.0, 0.0, 0.0, 0.0, 0.0), ang=math.nan),
            "field 'ang' (omega_radps): must be finite",
        ),
        (
            GoalAck.decode,
            _wire_of(GoalAck("db01", True, "", 0.0, "op"), ok=1),
            "field 'ok' (accepted): must be a bool, got int",
        ),
        (
            GoalAck.decode,
            _wire_of(GoalAck("db01", True, "", 0.0, "op"), why="x" * (MAX_TEXT_LEN + 1)),
            f"field 'why' (reason): must be at most {MAX_TEXT_LEN} characters",
        ),
        (
            Goal.decode,
            _wire_of(Goal("db01", 0.0, 0.0, None, 0.0, "op"), i="op/x"),
            "field 'i' (issuer)",
        ),
        (
            Goal.decode,
            _wire_of(Goal("db01", 0.0, 0.0, None, 0.0, "op"), h=math.inf),
            "field 'h' (heading_rad): must be finite",
        ),
        (
            AgentStatus.decode,
            _wire_of(AgentStatus(robot="db01", stamp_s=0.0, tick=0, filter_status="ok"), nb=True),
            "field 'nb' (neighbors_seen): must be an int, got bool",
        ),
        (
            AgentStatus.decode,
            _wire_of(
                AgentStatus(robot="db01", stamp_s=0.0, tick=0, filter_status="ok"),
                err="e" * (MAX_TEXT_LEN + 1),
            ),
            "field 'err' (last_error): must be at most",
        ),
        (
            DesiredVelocity.decode,
            _wire_of(DesiredVelocity("db01", 0.0, 0, 0.0, 0.0), vx=math.nan),
            "field 'vx' (vx_mps): must be finite",
        ),
        (
            SafeVelocity.decode,
            _wire_of(SafeVelocity("db01", 0.0, 0, 0.0, 0.0, "ok"), fs=""),
            "field 'fs' (status)",
        ),
        (
            SimTick.decode,
            _wire_of(SimTick(0, 0.0, 0.0), p={}),
            "field 'p' (poses): must be an array, got dict",
        ),
        (
            SimTick.decode,
            _wire_of(SimTick(0, 0.0, 0.0), p=[1]),
            "field 'p' (poses): item 0 must be a map, got int",
        ),
        (
            SimTick.decode,
            _wire_of(SimTick(0, 0.0, 0.0), p=[_wire(_valid_pose())]),
            "field 'p' (poses): item 0: unknown field(s) 't', 'v'",
        ),
    ],
)
def test_wrong_messages(decode: Any, payload: bytes, reason_part: str) -> None:
    error = _decode_error(decode, payload)
    assert reason_part in error.reason
    assert _decode_error(decode_any, payload).reason == error.reason


def test_sim_tick_nested_pose_error_and_duplicates() -> None:
    nested = {k: v for k, v in _wire(_valid_pose()).items() if k not in "vt"}
    bad = _wire_of(SimTick(0, 0.0, 0.0), p=[nested, {**nested, "x": math.nan}])
    assert "item 1: field 'x' (x_m): must be finite" in _decode_error(SimTick.decode, bad).reason
    duplicate = _wire_of(SimTick(0, 0.0, 0.0), p=[nested, nested])
    assert "duplicate robot 'db01'" in _decode_error(SimTick.decode, duplicate).reason


def test_sim_tick_too_many_poses() -> None:
    nested = {k: v for k, v in _wire(_valid_pose()).items() if k not in "vt"}
    pose_maps = [{**nested, "r": f"r{i}"} for i in range(MAX_SIM_TICK_POSES + 1)]
    payload = _wire_of(SimTick(0, 0.0, 0.0), p=pose_maps)
    assert len(payload) <= proto.MAX_SIM_TICK_PAYLOAD_BYTES
    assert f"at most {MAX_SIM_TICK_POSES} poses" in _decode_error(SimTick.decode, payload).reason
    with pytest.raises(InvalidParameterError):
        SimTick(0, 0.0, 0.0, (_valid_pose(),) * (MAX_SIM_TICK_POSES + 1))


def test_size_limits_are_per_type() -> None:
    # A pose-sized limit applies to poses even through decode_any; sim ticks get more room.
    padding = "p" * (MAX_PAYLOAD_BYTES + 10)
    oversized_pose = _pose_wire(pad=padding)
    error = _decode_error(decode_any, oversized_pose)
    assert error.kind == "pose"
    assert "limit is" in error.reason
    oversized_tick = _wire_of(SimTick(0, 0.0, 0.0), pad=padding)
    assert "unknown field(s) 'pad'" in _decode_error(decode_any, oversized_tick).reason
    huge = _wire_of(SimTick(0, 0.0, 0.0), pad="p" * proto.MAX_SIM_TICK_PAYLOAD_BYTES)
    assert "limit is" in _decode_error(SimTick.decode, huge).reason
    assert "limit is" in _decode_error(decode_any, huge).reason


def test_decode_any_unknown_tag() -> None:
    error = _decode_error(decode_any, _pack({"v": 1, "t": "teleport"}))
    assert error.kind == "cbfswarm"
    assert "unknown type tag 'teleport'" in error.reason


@pytest.mark.parametrize("message", _valid_examples(), ids=lambda m: type(m).__name__)
@pytest.mark.parametrize("other", sorted(MESSAGE_TYPES))
def test_each_decoder_rejects_other_types(message: Message, other: str) -> None:
    if other == type(message).TYPE_TAG:
        return
    error = _decode_error(MESSAGE_TYPES[other].decode, message.encode())
    assert "type tag mismatch" in error.reason


# --------------------------------------------------------------------------------------
# Absurd magnitudes and payload bombs
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [proto.MAX_ABS_POSITION_M * 1.0001, -1e300, 1e200])
@pytest.mark.parametrize("wire_key", ["x", "y"])
def test_absurd_positions_are_rejected(value: float, wire_key: str) -> None:
    limit = f"must be in [-{proto.MAX_ABS_POSITION_M}, {proto.MAX_ABS_POSITION_M}]"
    assert limit in _decode_error(Pose.decode, _pose_wire(**{wire_key: value})).reason
    goal = _wire_of(Goal("db01", 0.0, 0.0, None, 0.0, "op"), **{wire_key: value})
    assert limit in _decode_error(Goal.decode, goal).reason
    nested = {k: v for k, v in _wire(_valid_pose()).items() if k not in "vt"}
    tick = _wire_of(SimTick(0, 0.0, 0.0), p=[{**nested, wire_key: value}])
    assert limit in _decode_error(SimTick.decode, tick).reason
    with pytest.raises(InvalidParameterError):
        Pose("db01", 0.0, "world", value, 0.0, 0.0, "sim")
    # The bound itself is a valid position.
    edge = proto.MAX_ABS_POSITION_M
    assert Pose.decode(_pose_wire(**{wire_key: -edge})).x_m in (1.0, -edge)


def _empty_maps(count: int) -> bytes:
    return b"\xdd" + count.to_bytes(4, "big") + b"\x80" * count


@pytest.mark.parametrize(
    ("decode", "count"),
    [
        (Pose.decode, MAX_PAYLOAD_BYTES - 5),
        (SimTick.decode, proto.MAX_SIM_TICK_PAYLOAD_BYTES - 5),
        (decode_any, proto.MAX_SIM_TICK_PAYLOAD_BYTES - 5),
    ],
)
def test_payload_of_empty_maps_fails_fast(decode: Any, count: int) -> None:
    # 4 MiB of empty maps would otherwise be 4 million dicts (~0.7 s, ~300 MB). The
    # time is this thread's CPU time, which other jobs on a loaded machine do not
    # stretch (the wall time, bounded before, took 0.26 s once under load).
    payload = _empty_maps(count)
    start = time.thread_time()
    error = _decode_error(decode, payload)
    assert "maps / arrays" in error.reason or "limit is" in error.reason
    assert time.thread_time() - start < 0.1


def test_container_budget_allows_a_full_sim_tick_but_no_nesting_elsewhere() -> None:
    assert Pose.decode(_valid_pose().encode()) == _valid_pose()
    nested_lists = _pose_wire(x=[[[[[[[[[1]]]]]]]]])
    assert "more than 8 maps / arrays" in _decode_error(Pose.decode, nested_lists).reason
    assert "must be a number, got list" in _decode_error(Pose.decode, _pose_wire(x=[1])).reason


# --------------------------------------------------------------------------------------
# Goal.decode_for_reply: answering goals that fail validation
# --------------------------------------------------------------------------------------


def _goal_wire(**changes: object) -> bytes:
    raw = _wire(Goal("db01", 1.0, 2.0, None, 3.0, "operator"))
    for key, value in changes.items():
        if value is _DELETE:
            del raw[key]
        else:
            raw[key] = value
    return _pack(raw)


def test_decode_for_reply_of_a_valid_goal() -> None:
    goal = Goal("db01", 1.0, 2.0, None, 3.0, "operator")
    assert Goal.decode_for_reply(goal.encode()) == proto.GoalReply(goal, "operator", 3.0, "")


@pytest.mark.parametrize(
    ("payload", "stamp", "reason_part"),
    [
        (_goal_wire(x=math.nan), 3.0, "field 'x' (x_m): must be finite, got nan"),
        (_goal_wire(y=-math.inf), 3.0, "field 'y' (y_m): must be finite"),
        (_goal_wire(x=1e300), 3.0, "field 'x' (x_m): must be in"),
        (_goal_wire(h=math.nan), 3.0, "field 'h' (heading_rad): must be finite"),
        (_goal_wire(x="1"), 3.0, "must be a number, got str"),
        (_goal_wire(s=math.nan), None, "field 's' (stamp_s)"),
        (_goal_wire(s=-1.0), None, "field 's' (stamp_s)"),
        (_goal_wire(s=True), None, "field 's' (stamp_s)"),
        (_goal_wire(v=2), 3.0, "unsupported protocol version 2"),
        (_goal_wire(t="pose"), 3.0, "type tag mismatch"),
        (_goal_wire(r="sim"), 3.0, "'sim' is reserved"),
        (_goal_wire(extra=1), 3.0, "unknown field(s) 'extra'"),
        (_goal_wire(h=_DELETE), 3.0, "missing field(s) ['h']"),
    ],
)
def test_decode_for_reply_of_an_invalid_goal(
    payload: bytes, stamp: float | None, reason_part: str
) -> None:
    reply = Goal.decode_for_reply(payload)
    assert reply.goal is None and reply.issuer == "operator"
    assert reply.goal_stamp_s == stamp
    assert reason_part in reply.reason and reply.reason.startswith("cannot decode goal")
    # What the agent builds from it is a valid ack.
    ack = GoalAck("db01", False, reply.reason, 4.0, reply.issuer, reply.goal_stamp_s)
    assert GoalAck.decode(ack.encode()) == ack


@pytest.mark.parametrize(
    "payload",
    [
        b"\xc1garbage",
        _pack([1, 2]),
        _goal_wire(i=_DELETE, x=math.nan),
        _goal_wire(i="op/x", x=math.nan),
        _goal_wire(i=7),
        b"\x00" * (MAX_PAYLOAD_BYTES + 1),
    ],
)
def test_decode_for_reply_raises_when_it_cannot_be_answered(payload: bytes) -> None:
    with pytest.raises(DecodeError) as info:
        Goal.decode_for_reply(payload)
    assert info.value.kind == "goal"


def test_decode_for_reply_bounds_the_reason() -> None:
    reply = Goal.decode_for_reply(_goal_wire(**{f"k{i:04d}": 0 for i in range(400)}))
    assert reply.goal is None and 0 < len(reply.reason) <= MAX_TEXT_LEN


@SETTINGS
@given(data=st.data(), goal=goals, value=msgpack_values)
def test_decode_for_reply_fuzz(data: st.DataObject, goal: Goal, value: object) -> None:
    raw = _wire(goal)
    key = data.draw(st.sampled_from(sorted(raw)))
    raw[key] = value
    try:
        reply = Goal.decode_for_reply(_pack(raw))
    except DecodeError as error:
        # Unanswerable: no valid issuer, or a payload bomb (too many nested containers).
        assert (key == "i" and not proto.is_valid_id(value)) or "maps / arrays" in error.reason
        return
    assert proto.is_valid_id(reply.issuer) and len(reply.reason) <= MAX_TEXT_LEN
    if reply.goal is None:
        assert reply.reason
        with pytest.raises(DecodeError):
            Goal.decode(_pack(raw))
    else:
        assert reply.reason == "" and reply.goal == Goal.decode(_pack(raw))


@SETTINGS
@given(payload=st.binary(max_size=256))
def test_decode_for_reply_of_random_bytes_raises_only_decode_error(payload: bytes) -> None:
    with contextlib.suppress(DecodeError):
        Goal.decode_for_reply(payload)


# --------------------------------------------------------------------------------------
# ShareClaims (adaptive responsibility)
# --------------------------------------------------------------------------------------

_SHARES = {
    "v": 1,
    "t": "shares",
    "r": "db01",
    "k": 7,
    "s": 1.0,
    "n": ["db02"],
    "q": [0.25],
    "e": [],
}


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"q": [float("nan")]}, "finite"),
        ({"q": [float("inf")]}, "finite"),
        ({"q": [1e9]}, "must be in"),
        ({"q": [True]}, "number"),
        ({"q": ["0.1"]}, "number"),
        ({"q": [0.1, 0.2]}, "1 neighbours but 2 claims"),
        ({"n": ["db02", "db02"], "q": [0.1, 0.2]}, "duplicate"),
        ({"n": ["db01"]}, "addresses itself"),
        ({"n": ["sim"]}, "reserved"),
        ({"n": ["a/b"]}, "does not match"),
        ({"k": -1}, "tick"),
        ({"n": "db02"}, "array"),
    ],
)
def test_bad_share_claims_are_rejected(changes: dict[str, Any], reason: str) -> None:
    error = _decode_error(ShareClaims.decode, _pack({**_SHARES, **changes}))
    assert error.kind == "shares"
    assert reason in str(error)


def test_share_claims_are_read_per_receiver() -> None:
    message = ShareClaims.decode(_pack(_SHARES))
    assert message.claim_for("db02") == 0.25
    assert message.claim_for("db03") is None
    with pytest.raises(InvalidParameterError):
        ShareClaims("db01", 0, 0.0, ("db02",), ())
    with pytest.raises(InvalidParameterError):
        ShareClaims("db01", 0, 0.0, ("db02",), (2e3,))
    assert proto.shares_key("s", "db01") == "cbfswarm/s/db01/shares"
    assert proto.parse_robot_key("cbfswarm/s/db01/shares").topic == "shares"


def test_protocol_doc_lists_every_field_of_every_message() -> None:
    """docs/protocol.md is the contract for non-Python clients: every message's tag and
    every wire key appear in its section."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    for tag, cls in MESSAGE_TYPES.items():
        heading = f"### {cls.__name__}"
        assert heading in doc, heading
        section = doc.split(heading, 1)[1].split("\n### ", 1)[0].split("\n## ", 1)[0]
        assert f'`"{tag}"`' in section, (cls.__name__, tag)
        for field in cls.FIELDS:
            assert f"| `{field.wire}` | `{field.attr}` |" in section, (cls.__name__, field.wire)
