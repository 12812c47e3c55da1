"""Wire protocol of cbfswarm: every Zenoh key expression and every message schema.

Everything that travels between processes (simulator, mocap relay, agents, coordinator,
operator tools) is defined here, so this module *is* the protocol; ``docs/protocol.md``
describes the same thing for people who do not use Python.

Key expressions follow the rmw_zenoh / zenoh-bridge-ros2dds layout, one namespace per
swarm and one per robot::

    cbfswarm/<swarm>/<robot>/pose            Pose           simulator / mocap -> all
    cbfswarm/<swarm>/<robot>/wheels          WheelCommand   agent -> simulator / driver
    cbfswarm/<swarm>/<robot>/goal            Goal           coordinator / operator -> agent
    cbfswarm/<swarm>/<robot>/goal_ack        GoalAck        agent -> goal issuer
    cbfswarm/<swarm>/<robot>/status          AgentStatus    agent -> operator
    cbfswarm/<swarm>/<robot>/desired         DesiredVelocity  agent -> coordinator
    cbfswarm/<swarm>/<robot>/safe_velocity   SafeVelocity   coordinator -> agent
    cbfswarm/<swarm>/<robot>/alive           liveliness token of the agent
    cbfswarm/<swarm>/sim/tick                SimTick        simulator -> all (lockstep)

Swarm and robot ids match ``[A-Za-z0-9_-]{1,64}``: no ``/``, ``*``, ``$``, ``?`` or ``#``,
so an id can never widen or redirect a key expression. ``"sim"`` is reserved and cannot
be a robot id (it names the simulator namespace).

Payloads are msgpack maps with short string field names plus ``"v"`` (the protocol
version, :data:`PROTOCOL_VERSION`) and ``"t"`` (the type tag, e.g. ``"pose"``). Every
field listed in a schema must be present (optional values are sent as nil); unknown
fields are rejected. Floats must be finite; msgpack integers are accepted for float
fields (some encoders write ``1.0`` as ``1``) but booleans are never accepted as
numbers, and floats never as integers. Positions are bounded by
:data:`MAX_ABS_POSITION_M`, and a payload may hold at most :data:`MAX_CONTAINERS` maps
and arrays (one more per pose in a :class:`SimTick`).

Decoding is strict: any malformed payload raises :class:`~cbfswarm.errors.DecodeError`
and nothing else, so a Zenoh callback only has to catch that one exception.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, NamedTuple, Self, TypeAlias

import msgpack

from cbfswarm.errors import ConfigError, DecodeError, InvalidParameterError

__all__ = [
    "ALIVE_TOPIC",
    "DEFAULT_ARENA_HALF_SIZE_M",
    "DESIRED_TOPIC",
    "GOAL_ACK_TOPIC",
    "GOAL_TOPIC",
    "ID_PATTERN",
    "KEY_PREFIX",
    "MAX_ABS_POSITION_M",
    "MAX_CONTAINERS",
    "MAX_FUTURE_STAMP_S",
    "MAX_ID_LEN",
    "MAX_INT",
    "MAX_PAYLOAD_BYTES",
    "MAX_SIM_TICK_PAYLOAD_BYTES",
    "MAX_SIM_TICK_POSES",
    "MAX_TEXT_LEN",
    "MAX_TOKEN_LEN",
    "MESSAGE_TYPES",
    "POSE_SOURCES",
    "POSE_TOPIC",
    "PROTOCOL_VERSION",
    "RESERVED_ROBOT_IDS",
    "ROBOT_TOPICS",
    "SAFE_VELOCITY_TOPIC",
    "SIM_NAMESPACE",
    "SIM_TICK_TOPIC",
    "STATUS_TOPIC",
    "WHEELS_TOPIC",
    "WILDCARD",
    "AgentStatus",
    "DesiredVelocity",
    "Goal",
    "GoalAck",
    "GoalReply",
    "Message",
    "Pose",
    "RobotKey",
    "SafeVelocity",
    "SimTick",
    "WheelCommand",
    "alive_key",
    "config_robot_id",
    "decode_any",
    "desired_key",
    "goal_ack_key",
    "goal_key",
    "is_valid_id",
    "parse_robot_key",
    "pose_key",
    "robot_key",
    "safe_velocity_key",
    "sim_cell_key",
    "sim_tick_key",
    "status_key",
    "swarm_key",
    "validate_id",
    "wheels_key",
]

PROTOCOL_VERSION = 1
"""Version carried in every payload (``"v"``); decoders accept exactly this value."""

MAX_PAYLOAD_BYTES = 1 << 20
"""Largest accepted payload (1 MiB) for every message except :class:`SimTick`."""

MAX_SIM_TICK_PAYLOAD_BYTES = 4 << 20
"""Largest accepted :class:`SimTick` payload (4 MiB; a valid tick always fits)."""

MAX_SIM_TICK_POSES = 10_000
"""Largest number of poses in one :class:`SimTick`."""

MAX_ID_LEN = 64
"""Longest swarm / robot / issuer id, in characters."""

MAX_TOKEN_LEN = 64
"""Longest token string (frame name, filter status), in characters."""

MAX_TEXT_LEN = 1024
"""Longest free-text string (goal rejection reason, last error), in characters."""

MAX_INT = (1 << 63) - 1
"""Largest integer field value (fits a signed 64-bit integer in every language)."""

MAX_ABS_POSITION_M = 1e6
"""Largest accepted ``|x|`` / ``|y|`` of a position (:class:`Pose`, :class:`Goal`), metres.

1000 km is far beyond any arena; larger values are absurd and overflow squared
distances (``(1e200) ** 2`` is ``inf``), so decoders reject them."""

MAX_CONTAINERS = 8
"""Most msgpack maps + arrays accepted in one payload (every message but :class:`SimTick`,
which may hold one more per pose). Bounds the memory and time a hostile payload costs:
1 MiB of empty maps would otherwise become a million Python dicts."""

MAX_FUTURE_STAMP_S = 2.0
"""Receiver rule: an agent drops a message stamped more than this many seconds ahead
of its own wall clock (clocks of one swarm must agree to better than that, e.g. NTP).
A pose from the future would otherwise shadow every genuine later pose of its robot
(receivers keep the newest stamp). Sim-time stamps are always in the past."""

DEFAULT_ARENA_HALF_SIZE_M = 100.0
"""Default arena of an agent: it rejects goals with ``|x|`` or ``|y|`` beyond this (m)."""

ID_PATTERN = r"[A-Za-z0-9_-]{1,64}"
"""Regular expression a swarm, robot or issuer id must match in full."""

_TOKEN_PATTERN = r"[A-Za-z0-9_./-]{1,64}"


class _ShortRepr:
    """Stands in for a long value in an error message."""

    __slots__ = ("text",)

    def __init__(self, value: object) -> None:
        text = repr(value)
        self.text = text if len(text) <= 120 else f"{text[:100]}...<{len(text)} chars>"

    def __repr__(self) -> str:
        return self.text


def _invalid_parameter(name: str, value: object, reason: str) -> InvalidParameterError:
    """InvalidParameterError with a bounded message; ``.value`` keeps the original."""
    error = InvalidParameterError(name, _ShortRepr(value), reason)
    error.value = value
    return error


# --------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------

KEY_PREFIX = "cbfswarm"
"""First chunk of every key expression of the project."""

WILDCARD = "*"
"""Accepted in place of a swarm or robot id to build a subscription key (never publish)."""

SIM_NAMESPACE = "sim"
"""Namespace of the simulator inside a swarm (``cbfswarm/<swarm>/sim/...``)."""

RESERVED_ROBOT_IDS = frozenset({SIM_NAMESPACE})
"""Ids that cannot name a robot because they name another namespace."""

POSE_TOPIC = "pose"
WHEELS_TOPIC = "wheels"
GOAL_TOPIC = "goal"
GOAL_ACK_TOPIC = "goal_ack"
STATUS_TOPIC = "status"
DESIRED_TOPIC = "desired"
SAFE_VELOCITY_TOPIC = "safe_velocity"
ALIVE_TOPIC = "alive"
SIM_TICK_TOPIC = "tick"

ROBOT_TOPICS = frozenset(
    {
        POSE_TOPIC,
        WHEELS_TOPIC,
        GOAL_TOPIC,
        GOAL_ACK_TOPIC,
        STATUS_TOPIC,
        DESIRED_TOPIC,
        SAFE_VELOCITY_TOPIC,
        ALIVE_TOPIC,
    }
)
"""Last chunk of every per-robot key expression."""

_id_match = re.compile(ID_PATTERN).fullmatch
_token_match = re.compile(_TOKEN_PATTERN).fullmatch


def is_valid_id(value: object) -> bool:
    """Whether ``value`` is a valid swarm / robot / issuer id (``[A-Za-z0-9_-]{1,64}``)."""
    return type(value) is str and _id_match(value) is not None


def validate_id(name: str, value: object, *, allow_wildcard: bool = False) -> str:
    """Return ``value`` if it is a valid id, else raise.

    Args:
        name: Parameter name used in the error (``"swarm"``, ``"robot"``, ...).
        value: Candidate id.
        allow_wildcard: Also accept :data:`WILDCARD` (``"*"``), for subscription keys.

    Raises:
        InvalidParameterError: ``value`` is not a string matching :data:`ID_PATTERN`.
    """
    if allow_wildcard and value == WILDCARD:
        return WILDCARD
    if not isinstance(value, str):
        raise _invalid_parameter(name, value, f"must be a str, got {type(value).__name__}")
    if _id_match(value) is None:
        raise _invalid_parameter(name, value, f"must match {ID_PATTERN}")
    return value


def _robot_id(value: object, *, allow_wildcard: bool) -> str:
    robot = validate_id("robot", value, allow_wildcard=allow_wildcard)
    if robot in RESERVED_ROBOT_IDS:
        raise _invalid_parameter("robot", value, "is reserved")
    return robot


def config_robot_id(value: object, where: str, field: str = "robot") -> str:
    """A robot id read from a configuration file, or ConfigError naming ``where``."""
    if not is_valid_id(value) or value in RESERVED_ROBOT_IDS:
        raise ConfigError(
            f"{where}: {field} must be an id of 1-64 letters, digits, '_' or '-' "
            f"(not {sorted(RESERVED_ROBOT_IDS)}), got {value!r}"
        )
    assert isinstance(value, str)
    return value


def robot_key(swarm: str, robot: str, topic: str) -> str:
    """Key expression ``cbfswarm/<swarm>/<robot>/<topic>``.

    ``swarm`` and ``robot`` may be :data:`WILDCARD` to build a subscription key.

    Raises:
        InvalidParameterError: invalid or reserved id, or unknown topic.
    """
    swarm = validate_id("swarm", swarm, allow_wildcard=True)
    robot = _robot_id(robot, allow_wildcard=True)
    if not isinstance(topic, str) or topic not in ROBOT_TOPICS:
        raise _invalid_parameter("topic", topic, f"must be one of {sorted(ROBOT_TOPICS)}")
    return f"{KEY_PREFIX}/{swarm}/{robot}/{topic}"


def pose_key(swarm: str, robot: str) -> str:
    """Key of a robot's :class:`Pose`: ``cbfswarm/<swarm>/<robot>/pose``."""
    return robot_key(swarm, robot, POSE_TOPIC)


def wheels_key(swarm: str, robot: str) -> str:
    """Key of a robot's :class:`WheelCommand`: ``cbfswarm/<swarm>/<robot>/wheels``."""
    return robot_key(swarm, robot, WHEELS_TOPIC)


def goal_key(swarm: str, robot: str) -> str:
    """Key of a robot's :class:`Goal`: ``cbfswarm/<swarm>/<robot>/goal``."""
    return robot_key(swarm, robot, GOAL_TOPIC)


def goal_ack_key(swarm: str, robot: str) -> str:
    """Key of a robot's :class:`GoalAck`: ``cbfswarm/<swarm>/<robot>/goal_ack``."""
    return robot_key(swarm, robot, GOAL_ACK_TOPIC)


def status_key(swarm: str, robot: str) -> str:
    """Key of a robot's :class:`AgentStatus`: ``cbfswarm/<swarm>/<robot>/status``."""
    return robot_key(swarm, robot, STATUS_TOPIC)


def desired_key(swarm: str, robot: str) -> str:
    """Key of a robot's :class:`DesiredVelocity`: ``cbfswarm/<swarm>/<robot>/desired``."""
    return robot_key(swarm, robot, DESIRED_TOPIC)


def safe_velocity_key(swarm: str, robot: str) -> str:
    """Key of a robot's :class:`SafeVelocity`: ``cbfswarm/<swarm>/<robot>/safe_velocity``."""
    return robot_key(swarm, robot, SAFE_VELOCITY_TOPIC)


def alive_key(swarm: str, robot: str) -> str:
    """Liveliness token key of a robot's agent: ``cbfswarm/<swarm>/<robot>/alive``."""
    return robot_key(swarm, robot, ALIVE_TOPIC)


def sim_tick_key(swarm: str) -> str:
    """Key of the simulator's :class:`SimTick`: ``cbfswarm/<swarm>/sim/tick``."""
    swarm = validate_id("swarm", swarm, allow_wildcard=True)
    return f"{KEY_PREFIX}/{swarm}/{SIM_NAMESPACE}/{SIM_TICK_TOPIC}"


SIM_CELL_TOPIC = "cell"

MAX_CELL_INDEX = 1_000_000
"""Largest grid cell index magnitude in a cell key."""


def sim_cell_key(swarm: str, cell_size_m: float, cell_x: int, cell_y: int) -> str:
    """Key of the simulator's frame for one grid cell (a :class:`SimTick` holding the
    poses of every robot within one cell size of that cell's square):
    ``cbfswarm/<swarm>/sim/cell/<L in mm>/<cell_x>/<cell_y>``. Cell (i, j) is the square
    ``[i L, (i + 1) L) x [j L, (j + 1) L)`` of the world frame, L the cell size (m), see
    :mod:`cbfswarm.cells`. L is part of the key so that an agent and a simulator that
    disagree on it never hear each other (the agent then brakes: no frame)."""
    swarm = validate_id("swarm", swarm, allow_wildcard=True)
    size_mm = round(1000.0 * cell_size_m) if math.isfinite(cell_size_m) else 0
    if not 0 < size_mm <= MAX_CELL_SIZE_MM:
        raise _invalid_parameter("cell_size_m", cell_size_m, "must be in (0, 1000] m")
    for name, value in (("cell_x", cell_x), ("cell_y", cell_y)):
        if type(value) is not int or abs(value) > MAX_CELL_INDEX:
            raise _invalid_parameter(name, value, f"must be an int within +/-{MAX_CELL_INDEX}")
    return f"{KEY_PREFIX}/{swarm}/{SIM_NAMESPACE}/{SIM_CELL_TOPIC}/{size_mm}/{cell_x}/{cell_y}"


MAX_CELL_SIZE_MM = 1_000_000


def swarm_key(swarm: str) -> str:
    """Subscription key matching everything of a swarm: ``cbfswarm/<swarm>/**``."""
    swarm = validate_id("swarm", swarm, allow_wildcard=True)
    return f"{KEY_PREFIX}/{swarm}/**"


class RobotKey(NamedTuple):
    """A parsed per-robot key expression."""

    swarm: str
    robot: str
    topic: str


def parse_robot_key(key: object) -> RobotKey:
    """Split ``cbfswarm/<swarm>/<robot>/<topic>`` into ``(swarm, robot, topic)``.

    Only concrete keys are accepted (no wildcard), as received in ``sample.key_expr``;
    pass ``str(sample.key_expr)``.

    Raises:
        DecodeError: (kind ``"key"``) not a per-robot key of this protocol.
    """
    if not isinstance(key, str):
        raise DecodeError("key", f"must be a str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) != 4:
        raise DecodeError(
            "key", f"{key[:200]!r} must have 4 chunks <prefix>/<swarm>/<robot>/<topic>"
        )
    prefix, swarm, robot, topic = parts
    if prefix != KEY_PREFIX:
        raise DecodeError("key", f"{key[:200]!r} does not start with {KEY_PREFIX!r}")
    if _id_match(swarm) is None:
        raise DecodeError("key", f"swarm id {swarm[:80]!r} does not match {ID_PATTERN}")
    if _id_match(robot) is None:
        raise DecodeError("key", f"robot id {robot[:80]!r} does not match {ID_PATTERN}")
    if robot in RESERVED_ROBOT_IDS:
        raise DecodeError("key", f"{robot!r} is a reserved namespace, not a robot id")
    if topic not in ROBOT_TOPICS:
        raise DecodeError("key", f"unknown topic {topic[:80]!r}")
    return RobotKey(swarm, robot, topic)


# --------------------------------------------------------------------------------------
# Field checks: each returns the normalized value or raises _FieldError(reason). They are
# shared by construction (__post_init__) and decoding, so both accept the same values.
# --------------------------------------------------------------------------------------


class _FieldError(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


_Check: TypeAlias = Callable[[Any], Any]


def _type_name(value: object) -> str:
    return type(value).__name__


def _as_float(value: object) -> float:
    """Coerce a number (not bool) to a finite float, else raise _FieldError."""
    if type(value) is float:
        if math.isfinite(value):
            return value
        raise _FieldError(f"must be finite, got {value!r}")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _FieldError(f"must be a number, got {_type_name(value)}")
    try:
        value_f = float(value)
    except (OverflowError, TypeError, ValueError):
        raise _FieldError(f"must be a finite number, got {_ShortRepr(value)!r}") from None
    if not math.isfinite(value_f):
        raise _FieldError(f"must be finite, got {_ShortRepr(value)!r}")
    return value_f


def _float(lo: float | None = None, hi: float | None = None) -> _Check:
    if lo is None and hi is None:
        return _as_float

    lo_v = -math.inf if lo is None else lo
    hi_v = math.inf if hi is None else hi
    if hi is None:
        bounds = f">= {lo_v}"
    elif lo is None:
        bounds = f"<= {hi_v}"
    else:
        bounds = f"in [{lo_v}, {hi_v}]"

    def check(value: object) -> float:
        value_f = _as_float(value)
        if not lo_v <= value_f <= hi_v:
            raise _FieldError(f"must be {bounds}, got {value_f!r}")
        return value_f

    return check


def _int(value: object) -> int:
    """A non-negative integer (not bool, not float) <= MAX_INT."""
    if type(value) is not int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _FieldError(f"must be an int, got {_type_name(value)}")
        value = int(value)
    if not 0 <= value <= MAX_INT:
        raise _FieldError(f"must be in [0, 2**63 - 1], got {_ShortRepr(value)!r}")
    return value


def _bool(value: object) -> bool:
    if type(value) is not bool:
        raise _FieldError(f"must be a bool, got {_type_name(value)}")
    return value


def _optional(check: _Check) -> _Check:
    def optional(value: object) -> object:
        return None if value is None else check(value)

    return optional


def _identifier(*, robot: bool) -> _Check:
    def check(value: object) -> str:
        if not isinstance(value, str):
            raise _FieldError(f"must be a str, got {_type_name(value)}")
        if _id_match(value) is None:
            raise _FieldError(f"{value[:80]!r} does not match {ID_PATTERN}")
        if robot and value in RESERVED_ROBOT_IDS:
            raise _FieldError(f"{value!r} is reserved")
        return str(value)

    return check


def _token(value: object) -> str:
    if not isinstance(value, str):
        raise _FieldError(f"must be a str, got {_type_name(value)}")
    if _token_match(value) is None:
        raise _FieldError(f"{value[:80]!r} does not match {_TOKEN_PATTERN}")
    return str(value)


def _text(value: object) -> str:
    if not isinstance(value, str):
        raise _FieldError(f"must be a str, got {_type_name(value)}")
    if len(value) > MAX_TEXT_LEN:
        raise _FieldError(f"must be at most {MAX_TEXT_LEN} characters, got {len(value)}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise _FieldError("must be encodable as UTF-8") from None
    return str(value)


def _choice(options: frozenset[str]) -> _Check:
    def check(value: object) -> str:
        if not isinstance(value, str) or value not in options:
            raise _FieldError(f"must be one of {sorted(options)}, got {value!r}"[:200])
        return str(value)

    return check


_ROBOT = _identifier(robot=True)
_ISSUER = _identifier(robot=False)
_FINITE = _float()
_NON_NEGATIVE = _float(0.0)
_DUTY = _float(-1.0, 1.0)
_POSITION = _float(-MAX_ABS_POSITION_M, MAX_ABS_POSITION_M)


def _identity(value: object) -> object:
    return value


@dataclass(frozen=True, slots=True)
class _Field:
    attr: str
    wire: str
    check: _Check
    # Decoding a wire value (defaults to ``check``) and encoding an attribute (defaults to
    # identity); only nested messages need them.
    from_wire: _Check | None = None
    to_wire: _Check = _identity


# --------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------


def _nbytes(payload: bytes | bytearray | memoryview) -> int:
    return payload.nbytes if isinstance(payload, memoryview) else len(payload)


class _TooManyContainersError(Exception):
    pass


def _unpack(
    kind: str, payload: object, limit: int, max_containers: int = MAX_CONTAINERS
) -> dict[Any, Any]:
    """Bytes -> top-level msgpack map, or DecodeError.

    At most ``max_containers`` maps + arrays are built: the hooks run as each one is
    completed, so a payload packed with empty maps fails after that many, not after a
    million allocations.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        hint = " (use sample.payload.to_bytes())" if _type_name(payload) == "ZBytes" else ""
        raise DecodeError(kind, f"payload must be bytes, got {_type_name(payload)}{hint}")
    size = _nbytes(payload)
    if size == 0:
        raise DecodeError(kind, "empty payload")
    if size > limit:
        raise DecodeError(kind, f"payload is {size} bytes, limit is {limit}")
    budget = max_containers

    def count(container: Any) -> Any:
        nonlocal budget
        budget -= 1
        if budget < 0:
            raise _TooManyContainersError
        return container

    try:
        data = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            timestamp=0,
            object_hook=count,
            list_hook=count,
        )
    except _TooManyContainersError:
        raise DecodeError(kind, f"more than {max_containers} maps / arrays") from None
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ...)
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise DecodeError(kind, f"not valid msgpack ({detail})"[:300]) from None
    if type(data) is not dict:
        raise DecodeError(kind, f"top level must be a map, got {_type_name(data)}")
    return data


def _check_version(kind: str, data: dict[Any, Any]) -> str:
    """Check ``"v"`` and return the ``"t"`` type tag."""
    version = data.get("v")
    if type(version) is not int:
        if "v" not in data:
            raise DecodeError(kind, "missing protocol version field 'v'")
        raise DecodeError(kind, f"protocol version 'v' must be an int, got {_type_name(version)}")
    if version != PROTOCOL_VERSION:
        raise DecodeError(
            kind, f"unsupported protocol version {version}, expected {PROTOCOL_VERSION}"
        )
    tag = data.get("t")
    if type(tag) is not str:
        if "t" not in data:
            raise DecodeError(kind, "missing type tag field 't'")
        raise DecodeError(kind, f"type tag 't' must be a str, got {_type_name(tag)}")
    return tag


_HEADER_KEYS = frozenset({"v", "t"})


class _MessageBase:
    """Shared encode / decode / validation of the message dataclasses."""

    __slots__ = ()

    version: ClassVar[int] = PROTOCOL_VERSION
    """Protocol version this class encodes (:data:`PROTOCOL_VERSION`)."""
    TYPE_TAG: ClassVar[str]
    """Value of the ``"t"`` field."""
    MAX_PAYLOAD_BYTES: ClassVar[int] = MAX_PAYLOAD_BYTES
    """Largest payload :meth:`decode` accepts."""
    MAX_CONTAINERS: ClassVar[int] = MAX_CONTAINERS
    """Most msgpack maps + arrays :meth:`decode` accepts in one payload."""
    _FIELDS: ClassVar[tuple[_Field, ...]]
    _WIRE_KEYS: ClassVar[frozenset[str]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "_FIELDS" in cls.__dict__:
            wire_keys = [f.wire for f in cls._FIELDS]
            if len(set(wire_keys)) != len(wire_keys) or _HEADER_KEYS & set(wire_keys):
                raise TypeError(f"{cls.__name__}: wire field names collide: {wire_keys}")
            cls._WIRE_KEYS = frozenset(wire_keys)

    def __post_init__(self) -> None:
        for f in self._FIELDS:
            value = getattr(self, f.attr)
            try:
                checked = f.check(value)
            except _FieldError as exc:
                raise _invalid_parameter(f.attr, value, exc.reason) from None
            if checked is not value:
                object.__setattr__(self, f.attr, checked)

    def _to_wire(self) -> dict[str, Any]:
        return {f.wire: f.to_wire(getattr(self, f.attr)) for f in self._FIELDS}

    @classmethod
    def _from_wire(cls, data: dict[Any, Any], n_header: int) -> Self:
        """Build from a wire map (header already checked); raises _FieldError."""
        fields = cls._FIELDS
        if len(data) != len(fields) + n_header:
            wire_keys = cls._WIRE_KEYS
            missing = sorted(wire_keys - data.keys())
            if missing:
                raise _FieldError(f"missing field(s) {missing}")
            header = _HEADER_KEYS if n_header else frozenset()
            unknown = sorted(repr(k) for k in data.keys() - wire_keys - header)
            raise _FieldError(f"unknown field(s) {', '.join(unknown)}"[:300])
        obj = object.__new__(cls)
        for f in fields:
            try:
                raw = data[f.wire]
            except KeyError:
                raise _FieldError(f"missing field {f.wire!r} ({f.attr})") from None
            try:
                value = (f.from_wire or f.check)(raw)
            except _FieldError as exc:
                raise _FieldError(f"field {f.wire!r} ({f.attr}): {exc.reason}") from None
            object.__setattr__(obj, f.attr, value)
        return obj

    def encode(self) -> bytes:
        """Serialize to a msgpack payload (``{"v": 1, "t": TYPE_TAG, ...fields}``)."""
        data: dict[str, Any] = {"v": PROTOCOL_VERSION, "t": self.TYPE_TAG}
        data.update(self._to_wire())
        payload: bytes = msgpack.packb(data)
        return payload

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse and validate a payload produced by :meth:`encode` (or any other client).

        Raises:
            DecodeError: anything wrong with the payload (and no other exception).
        """
        kind = cls.TYPE_TAG
        data = _unpack(kind, payload, cls.MAX_PAYLOAD_BYTES, cls.MAX_CONTAINERS)
        tag = _check_version(kind, data)
        if tag != kind:
            raise DecodeError(kind, f"type tag mismatch: expected {kind!r}, got {tag[:80]!r}")
        try:
            return cls._from_wire(data, 2)
        except _FieldError as exc:
            raise DecodeError(kind, exc.reason) from None


POSE_SOURCES = frozenset({"sim", "mocap", "odometry"})
"""Allowed values of :attr:`Pose.source`."""


@dataclass(frozen=True, slots=True)
class Pose(_MessageBase):
    """Planar pose of one robot (topic ``pose``, type tag ``"pose"``).

    Attributes:
        robot: Robot id.
        stamp_s: Time the pose was measured, seconds (>= 0; wall clock or sim time).
        frame: Reference frame name (``[A-Za-z0-9_./-]{1,64}``, e.g. ``"world"``).
        x_m: Position x in ``frame``, metres (``|x_m| <= MAX_ABS_POSITION_M``).
        y_m: Position y in ``frame``, metres (same bound).
        theta_rad: Heading, radians, counter-clockwise from the x axis (any finite value).
        source: Who measured it: ``"sim"``, ``"mocap"`` or ``"odometry"``.
        tick: Simulation tick index in lockstep mode, else ``None``.
    """

    TYPE_TAG: ClassVar[str] = "pose"
    _FIELDS: ClassVar[tuple[_Field, ...]] = (
        _Field("robot", "r", _ROBOT),
        _Field("stamp_s", "s", _NON_NEGATIVE),
        _Field("frame", "f", _token),
        _Field("x_m", "x", _POSITION),
        _Field("y_m", "y", _POSITION),
        _Field("theta_rad", "th", _FINITE),
        _Field("source", "src", _choice(POSE_SOURCES)),
        _Field("tick", "k", _optional(_int)),
    )

    robot: str
    stamp_s: float
    frame: str
    x_m: float
    y_m: float
    theta_rad: float
    source: str
    tick: int | None = None


@dataclass(frozen=True, slots=True)
class WheelCommand(_MessageBase):
    """Wheel command of one robot (topic ``wheels``, type tag ``"wheels"``).

    Carries both the duty cycles a Duckiebot driver applies and the unicycle command they
    were computed from, so a simulator can apply ``v_mps`` / ``omega_radps`` exactly.

    Attributes:
        robot: Robot id.
        stamp_s: Time the command was computed, seconds (>= 0).
        left: Left wheel duty cycle, in [-1, 1] (positive drives forward).
        right: Right wheel duty cycle, in [-1, 1].
        v_mps: Forward speed, m/s.
        omega_radps: Yaw rate, rad/s (counter-clockwise positive).
        tick: Simulation tick this command answers in lockstep mode, else ``None``.
        vx_mps: Planar velocity x (world frame), m/s, for simulated holonomic
            (single-integrator) robots; ``None`` for wheeled robots.
        vy_mps: Planar velocity y, m/s, or ``None``.
        pose_stamp_s: ``Pose.stamp_s`` of the own pose the command was computed from, so
            the receiver can measure pose-to-command latency; ``None`` if unknown.
    """

    TYPE_TAG: ClassVar[str] = "wheels"
    _FIELDS: ClassVar[tuple[_Field, ...]] = (
        _Field("robot", "r", _ROBOT),
        _Field("stamp_s", "s", _NON_NEGATIVE),
        _Field("left", "dl", _DUTY),
        _Field("right", "dr", _DUTY),
        _Field("v_mps", "lin", _FINITE),
        _Field("omega_radps", "ang", _FINITE),
        _Field("tick", "k", _optional(_int)),
        _Field("vx_mps", "vx", _optional(_FINITE)),
        _Field("vy_mps", "vy", _optional(_FINITE)),
        _Field("pose_stamp_s", "ps", _optional(_NON_NEGATIVE)),
    )

    robot: str
    stamp_s: float
    left: float
    right: float
    v_mps: float
    omega_radps: float
    tick: int | None = None
    vx_mps: float | None = None
    vy_mps: float | None = None
    pose_stamp_s: float | None = None


@dataclass(frozen=True, slots=True)
class Goal(_MessageBase):
    """Navigation goal of one robot (topic ``goal``, type tag ``"goal"``).

    Attributes:
        robot: Robot id the goal is for.
        x_m: Goal x in the pose frame, metres (``|x_m| <= MAX_ABS_POSITION_M``; the
            agent's arena is usually much smaller).
        y_m: Goal y in the pose frame, metres (same bound).
        heading_rad: Final heading, radians, or ``None`` for "any heading".
        stamp_s: Time the goal was issued, seconds (>= 0); echoed in :class:`GoalAck`.
        issuer: Id of whoever sent it (``[A-Za-z0-9_-]{1,64}``), echoed in the ack.
    """

    TYPE_TAG: ClassVar[str] = "goal"
    _FIELDS: ClassVar[tuple[_Field, ...]] = (
        _Field("robot", "r", _ROBOT),
        _Field("x_m", "x", _POSITION),
        _Field("y_m", "y", _POSITION),
        _Field("heading_rad", "h", _optional(_FINITE)),
        _Field("stamp_s", "s", _NON_NEGATIVE),
        _Field("issuer", "i", _ISSUER),
    )

    robot: str
    x_m: float
    y_m: float
    heading_rad: float | None
    stamp_s: float
    issuer: str

    @classmethod
    def decode_for_reply(cls, payload: bytes) -> GoalReply:
        """Decode a goal payload, or at least enough of it to answer it.

        A goal that fails strict validation (NaN coordinate, wrong type, unknown field,
        wrong version, ...) still deserves a rejection its issuer can see: if the payload
        is a readable msgpack map whose ``"i"`` is a valid id, the returned
        :class:`GoalReply` has ``goal=None``, that issuer, the ``"s"`` stamp if it is a
        valid stamp (else ``None``) and the decoder's reason.

        Raises:
            DecodeError: the payload cannot even be addressed (not a map, no valid
                issuer); the error of strict decoding.
        """
        try:
            goal = cls.decode(payload)
        except DecodeError as error:
            try:
                data = _unpack(cls.TYPE_TAG, payload, cls.MAX_PAYLOAD_BYTES, cls.MAX_CONTAINERS)
            except DecodeError:
                raise error from None
            issuer = data.get("i")
            if not is_valid_id(issuer):
                raise error from None
            try:
                stamp_s: float | None = _NON_NEGATIVE(data.get("s"))
            except _FieldError:
                stamp_s = None
            return GoalReply(None, str(issuer), stamp_s, str(error)[:MAX_TEXT_LEN])
        return GoalReply(goal, goal.issuer, goal.stamp_s, "")


class GoalReply(NamedTuple):
    """What :meth:`Goal.decode_for_reply` found in a goal payload.

    Attributes:
        goal: The goal, or ``None`` if the payload failed strict validation.
        issuer: Id of the issuer, to put in the :class:`GoalAck`.
        goal_stamp_s: Stamp of the goal, for :attr:`GoalAck.goal_stamp_s` (``None`` if
            the payload had no valid one).
        reason: Why strict validation failed (at most :data:`MAX_TEXT_LEN` characters);
            empty when ``goal`` is set.
    """

    goal: Goal | None
    issuer: str
    goal_stamp_s: float | None
    reason: str


@dataclass(frozen=True, slots=True)
class GoalAck(_MessageBase):
    """Agent's reply to a :class:`Goal` (topic ``goal_ack``, type tag ``"goal_ack"``).

    Attributes:
        robot: Robot id that received the goal.
        accepted: Whether the goal was accepted.
        reason: Why it was rejected (free text, at most 1024 characters; may be empty).
        stamp_s: Time of the reply, seconds (>= 0).
        issuer: Issuer of the goal being answered (copied from :attr:`Goal.issuer`).
        goal_stamp_s: :attr:`Goal.stamp_s` of the goal being answered, or ``None``.
    """

    TYPE_TAG: ClassVar[str] = "goal_ack"
    _FIELDS: ClassVar[tuple[_Field, ...]] = (
        _Field("robot", "r", _ROBOT),
        _Field("accepted", "ok", _bool),
        _Field("reason", "why", _text),
        _Field("stamp_s", "s", _NON_NEGATIVE),
        _Field("issuer", "i", _ISSUER),
        _Field("goal_stamp_s", "gs", _optional(_NON_NEGATIVE)),
    )

    robot: str
    accepted: bool
    reason: str
    stamp_s: float
    issuer: str
    goal_stamp_s: float | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentStatus(_MessageBase):
    """Telemetry of one agent for operators (topic ``status``, type tag ``"status"``).

    Keyword-only. Optional values are ``None`` when unknown (no pose yet, no goal, no
    neighbor in range, ...).

    Attributes:
        robot: Robot id.
        stamp_s: Time of the report, seconds (>= 0).
        tick: Control-loop iteration (the sim tick in lockstep mode), >= 0.
        filter_status: Outcome of the last step, a token (``[A-Za-z0-9_./-]{1,64}``):
            ``"optimal"``, ``"infeasible"``, ``"solver_failed"``, ``"no_answer"``,
            ``"idle"``, ``"stale_pose"``, ``"awaiting_cell"`` or ``"error"`` (see
            docs/protocol.md).
        active_constraints: Number of CBF constraints active at the last solution.
        solve_time_s: Duration of the last QP solve, seconds (>= 0).
        neighbors_seen: Number of neighbors with a fresh pose.
        last_error: Last error message (free text), or ``None``.
        desired_vx_mps: Desired (nominal) velocity x, m/s.
        desired_vy_mps: Desired velocity y, m/s.
        safe_vx_mps: Filtered (safe) velocity x, m/s.
        safe_vy_mps: Filtered velocity y, m/s.
        wheel_left: Last left duty cycle sent, in [-1, 1].
        wheel_right: Last right duty cycle sent, in [-1, 1].
        infeasible_count: Number of infeasible filter steps since start.
        dropped_messages: Number of messages dropped (stale, out of order, queue full).
        decode_errors: Number of messages dropped as bad input (rejected by the decoder
            or by the receiver's checks, e.g. a pose on another robot's key).
        pose_age_s: Age of the robot's own pose, seconds (>= 0), or ``None``.
        x_m: Own position x, metres, or ``None``.
        y_m: Own position y, metres, or ``None``.
        theta_rad: Own heading, radians, or ``None``.
        goal_x_m: Current goal x, metres, or ``None`` (no goal).
        goal_y_m: Current goal y, metres, or ``None``.
        min_neighbor_distance_m: Distance to the closest neighbor, metres, or ``None``.
        min_barrier: Smallest barrier value h(x) over the constraints (< 0 means the
            safety set is violated), or ``None``.
        uptime_s: Seconds since the agent started (>= 0).
        deadlock_events: Times the deadlock rule found this robot blocked (>= 0).
        stale_neighbors: Neighbours in range whose pose is older than the stale
            threshold: their safety distance is inflated (>= 0).
        uncooperative_neighbors: Neighbours in range this robot takes full
            responsibility for (agent dead or frozen, no liveliness token, or pose
            older than the static threshold) (>= 0).
    """

    TYPE_TAG: ClassVar[str] = "status"
    _FIELDS: ClassVar[tuple[_Field, ...]] = (
        _Field("robot", "r", _ROBOT),
        _Field("stamp_s", "s", _NON_NEGATIVE),
        _Field("tick", "k", _int),
        _Field("filter_status", "fs", _token),
        _Field("active_constraints", "ac", _int),
        _Field("solve_time_s", "st", _NON_NEGATIVE),
        _Field("neighbors_seen", "nb", _int),
        _Field("last_error", "err", _optional(_text)),
        _Field("desired_vx_mps", "dvx", _FINITE),
        _Field("desired_vy_mps", "dvy", _FINITE),
        _Field("safe_vx_mps", "svx", _FINITE),
        _Field("safe_vy_mps", "svy", _FINITE),
        _Field("wheel_left", "wl", _DUTY),
        _Field("wheel_right", "wr", _DUTY),
        _Field("infeasible_count", "inf", _int),
        _Field("dropped_messages", "drop", _int),
        _Field("decode_errors", "derr", _int),
        _Field("pose_age_s", "pa", _optional(_NON_NEGATIVE)),
        _Field("x_m", "x", _optional(_FINITE)),
        _Field("y_m", "y", _optional(_FINITE)),
        _Field("theta_rad", "th", _optional(_FINITE)),
        _Field("goal_x_m", "gx", _optional(_FINITE)),
        _Field("goal_y_m", "gy", _optional(_FINITE)),
        _Field("min_neighbor_distance_m", "dmin", _optional(_NON_NEGATIVE)),
        _Field("min_barrier", "hmin", _optional(_FINITE)),
        _Field("uptime_s", "up", _NON_NEGATIVE),
        _Field("deadlock_events", "dl", _int),
        _Field("stale_neighbors", "stn", _int),
        _Field("uncooperative_neighbors", "unc", _int),
    )

    robot: str
    stamp_s: float
    tick: int
    filter_status: str
    active_constraints: int = 0
    solve_time_s: float = 0.0
    neighbors_seen: int = 0
    last_error: str | None = None
    desired_vx_mps: float = 0.0
    desired_vy_mps: float = 0.0
    safe_vx_mps: float = 0.0
    safe_vy_mps: float = 0.0
    wheel_left: float = 0.0
    wheel_right: float = 0.0
    infeasible_count: int = 0
    dropped_messages: int = 0
    decode_errors: int = 0
    pose_age_s: float | None = None
    x_m: float | None = None
    y_m: float | None = None
    theta_rad: float | None = None
    goal_x_m: float | None = None
    goal_y_m: float | None = None
    min_neighbor_distance_m: float | None = None
    min_barrier: float | None = None
    uptime_s: float = 0.0
    deadlock_events: int = 0
    stale_neighbors: int = 0
    uncooperative_neighbors: int = 0


@dataclass(frozen=True, slots=True)
class DesiredVelocity(_MessageBase):
    """Desired velocity for a centralized filter (topic ``desired``, tag ``"desired"``).

    Attributes:
        robot: Robot id.
        stamp_s: Time it was computed, seconds (>= 0).
        tick: Control-loop iteration (sim tick in lockstep mode), echoed in
            :class:`SafeVelocity` so the agent can match the answer.
        vx_mps: Desired velocity x (world frame), m/s.
        vy_mps: Desired velocity y (world frame), m/s.
    """

    TYPE_TAG: ClassVar[str] = "desired"
    _FIELDS: ClassVar[tuple[_Field, ...]] = (
        _Field("robot", "r", _ROBOT),
        _Field("stamp_s", "s", _NON_NEGATIVE),
        _Field("tick", "k", _int),
        _Field("vx_mps", "vx", _FINITE),
        _Field("vy_mps", "vy", _FINITE),
    )

    robot: str
    stamp_s: float
    tick: int
    vx_mps: float
    vy_mps: float


@dataclass(frozen=True, slots=True)
class SafeVelocity(_MessageBase):
    """Filtered velocity from the coordinator (topic ``safe_velocity``, tag ``"safe_velocity"``).

    Attributes:
        robot: Robot id it is for (check it against the key).
        stamp_s: Time it was computed, seconds (>= 0).
        tick: :attr:`DesiredVelocity.tick` it answers.
        vx_mps: Safe velocity x (world frame), m/s.
        vy_mps: Safe velocity y (world frame), m/s.
        status: Filter outcome token (``"optimal"``, ``"infeasible"``, ...).
        active_rows: Binding pair rows that involve this robot (>= 0).
        solve_time_s: Wall time of the centralized solve, seconds (>= 0).
    """

    TYPE_TAG: ClassVar[str] = "safe_velocity"
    _FIELDS: ClassVar[tuple[_Field, ...]] = (
        _Field("robot", "r", _ROBOT),
        _Field("stamp_s", "s", _NON_NEGATIVE),
        _Field("tick", "k", _int),
        _Field("vx_mps", "vx", _FINITE),
        _Field("vy_mps", "vy", _FINITE),
        _Field("status", "fs", _token),
        _Field("active_rows", "ac", _int),
        _Field("solve_time_s", "st", _NON_NEGATIVE),
    )

    robot: str
    stamp_s: float
    tick: int
    vx_mps: float
    vy_mps: float
    status: str
    active_rows: int = 0
    solve_time_s: float = 0.0


def _check_poses(value: object) -> tuple[Pose, ...]:
    if not isinstance(value, tuple | list):
        raise _FieldError(f"must be a tuple of Pose, got {_type_name(value)}")
    if len(value) > MAX_SIM_TICK_POSES:
        raise _FieldError(f"at most {MAX_SIM_TICK_POSES} poses, got {len(value)}")
    for i, pose in enumerate(value):
        if not isinstance(pose, Pose):
            raise _FieldError(f"item {i} must be a Pose, got {_type_name(pose)}")
    _check_unique_robots(value)
    return value if type(value) is tuple else tuple(value)


def _check_unique_robots(poses: tuple[Pose, ...] | list[Pose]) -> None:
    if len({pose.robot for pose in poses}) == len(poses):
        return
    seen: set[str] = set()
    for pose in poses:
        if pose.robot in seen:
            raise _FieldError(f"duplicate robot {pose.robot!r}")
        seen.add(pose.robot)


def _poses_from_wire(value: object) -> tuple[Pose, ...]:
    if type(value) is not list:
        raise _FieldError(f"must be an array, got {_type_name(value)}")
    if len(value) > MAX_SIM_TICK_POSES:
        raise _FieldError(f"at most {MAX_SIM_TICK_POSES} poses, got {len(value)}")
    poses = []
    for i, item in enumerate(value):
        if type(item) is not dict:
            raise _FieldError(f"item {i} must be a map, got {_type_name(item)}")
        try:
            poses.append(Pose._from_wire(item, 0))
        except _FieldError as exc:
            raise _FieldError(f"item {i}: {exc.reason}") from None
    _check_unique_robots(poses)
    return tuple(poses)


def _poses_to_wire(poses: tuple[Pose, ...]) -> list[dict[str, Any]]:
    return [pose._to_wire() for pose in poses]


@dataclass(frozen=True, slots=True)
class SimTick(_MessageBase):
    """One lockstep simulation step (key ``cbfswarm/<swarm>/sim/tick``, tag ``"sim_tick"``).

    Attributes:
        tick: Tick index k (>= 0).
        sim_time_s: Simulated time at this tick, seconds (>= 0).
        stamp_s: Wall-clock time of publication, seconds (>= 0).
        poses: Poses of all robots at this tick (at most :data:`MAX_SIM_TICK_POSES`,
            distinct robot ids). On the wire, each pose is a pose map without
            ``"v"`` / ``"t"``.
    """

    TYPE_TAG: ClassVar[str] = "sim_tick"
    MAX_PAYLOAD_BYTES: ClassVar[int] = MAX_SIM_TICK_PAYLOAD_BYTES
    MAX_CONTAINERS: ClassVar[int] = MAX_CONTAINERS + MAX_SIM_TICK_POSES
    _FIELDS: ClassVar[tuple[_Field, ...]] = (
        _Field("tick", "k", _int),
        _Field("sim_time_s", "st", _NON_NEGATIVE),
        _Field("stamp_s", "s", _NON_NEGATIVE),
        _Field("poses", "p", _check_poses, _poses_from_wire, _poses_to_wire),
    )

    tick: int
    sim_time_s: float
    stamp_s: float
    poses: tuple[Pose, ...] = field(default=())


Message: TypeAlias = (
    Pose | WheelCommand | Goal | GoalAck | AgentStatus | DesiredVelocity | SafeVelocity | SimTick
)
"""Any message of the protocol."""

MESSAGE_TYPES: Mapping[str, type[Message]] = MappingProxyType(
    {
        cls.TYPE_TAG: cls
        for cls in (
            Pose,
            WheelCommand,
            Goal,
            GoalAck,
            AgentStatus,
            DesiredVelocity,
            SafeVelocity,
            SimTick,
        )
    }
)
"""Message class of each type tag."""

_ANY_KIND = "cbfswarm"  # DecodeError.kind of decode_any before the type tag is known

_MAX_ANY_PAYLOAD_BYTES = max(cls.MAX_PAYLOAD_BYTES for cls in MESSAGE_TYPES.values())
_MAX_ANY_CONTAINERS = max(cls.MAX_CONTAINERS for cls in MESSAGE_TYPES.values())


def decode_any(payload: bytes) -> Message:
    """Decode a payload of any message type, dispatching on its ``"t"`` type tag.

    Raises:
        DecodeError: anything wrong with the payload (and no other exception); ``kind``
            is the type tag once it is known, ``"cbfswarm"`` before.
    """
    data = _unpack(_ANY_KIND, payload, _MAX_ANY_PAYLOAD_BYTES, _MAX_ANY_CONTAINERS)
    tag = _check_version(_ANY_KIND, data)
    cls = MESSAGE_TYPES.get(tag)
    if cls is None:
        raise DecodeError(_ANY_KIND, f"unknown type tag {tag[:80]!r}")
    size = _nbytes(payload)
    if size > cls.MAX_PAYLOAD_BYTES:
        raise DecodeError(tag, f"payload is {size} bytes, limit is {cls.MAX_PAYLOAD_BYTES}")
    try:
        return cls._from_wire(data, 2)
    except _FieldError as exc:
        raise DecodeError(tag, exc.reason) from None
