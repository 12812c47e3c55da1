"""Key expressions of the wire protocol: ids, per-robot keys, simulator keys.

Key expressions follow the rmw_zenoh / zenoh-bridge-ros2dds layout, one namespace per
swarm and one per robot::

    cbfswarm/<swarm>/<robot>/pose            Pose           simulator / mocap -> all
    cbfswarm/<swarm>/<robot>/wheels          WheelCommand   agent -> simulator / driver
    cbfswarm/<swarm>/<robot>/goal            Goal           coordinator / operator -> agent
    cbfswarm/<swarm>/<robot>/goal_ack        GoalAck        agent -> goal issuer
    cbfswarm/<swarm>/<robot>/status          AgentStatus    agent -> operator
    cbfswarm/<swarm>/<robot>/desired         DesiredVelocity  agent -> coordinator
    cbfswarm/<swarm>/<robot>/safe_velocity   SafeVelocity   coordinator -> agent
    cbfswarm/<swarm>/<robot>/shares          ShareClaims    agent -> its neighbours' agents
    cbfswarm/<swarm>/<robot>/alive           liveliness token of the agent
    cbfswarm/<swarm>/sim/tick                SimTick        simulator -> all
    cbfswarm/<swarm>/sim/cell/<mm>/<i>/<j>   SimTick        simulator -> agents in cell
    cbfswarm/<swarm>/sim/ready               liveliness token: the swarm is running

Swarm and robot ids match ``[A-Za-z0-9_-]{1,64}``: no ``/``, ``*``, ``$``, ``?`` or ``#``,
so an id can never widen or redirect a key expression. ``"sim"`` is reserved and cannot
be a robot id (it names the simulator namespace).
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

from cbfswarm.errors import ConfigError, DecodeError, InvalidParameterError

__all__ = [
    "ALIVE_TOPIC",
    "DEFAULT_SWARM",
    "DESIRED_TOPIC",
    "GOAL_ACK_TOPIC",
    "GOAL_TOPIC",
    "ID_PATTERN",
    "KEY_PREFIX",
    "MAX_CELL_INDEX",
    "MAX_ID_LEN",
    "POSE_TOPIC",
    "RESERVED_ROBOT_IDS",
    "ROBOT_TOPICS",
    "SAFE_VELOCITY_TOPIC",
    "SHARES_TOPIC",
    "SIM_CELL_TOPIC",
    "SIM_NAMESPACE",
    "SIM_READY_TOPIC",
    "SIM_TICK_TOPIC",
    "STATUS_TOPIC",
    "WHEELS_TOPIC",
    "WILDCARD",
    "RobotKey",
    "alive_key",
    "config_robot_id",
    "desired_key",
    "goal_ack_key",
    "goal_key",
    "is_valid_id",
    "parse_robot_key",
    "pose_key",
    "robot_key",
    "safe_velocity_key",
    "shares_key",
    "sim_cell_key",
    "sim_ready_key",
    "sim_tick_key",
    "status_key",
    "swarm_key",
    "validate_id",
    "wheels_key",
]

DEFAULT_SWARM = "swarm"
"""Swarm id every process uses unless told otherwise (``--swarm``)."""

MAX_ID_LEN = 64
"""Longest swarm / robot / issuer id, in characters."""

ID_PATTERN = r"[A-Za-z0-9_-]{1,64}"
"""Regular expression a swarm, robot or issuer id must match in full."""


class ShortRepr:
    """Stands in for a long value in an error message."""

    __slots__ = ("text",)

    def __init__(self, value: object) -> None:
        text = repr(value)
        self.text = text if len(text) <= 120 else f"{text[:100]}...<{len(text)} chars>"

    def __repr__(self) -> str:
        return self.text


def invalid_parameter(name: str, value: object, reason: str) -> InvalidParameterError:
    """InvalidParameterError with a bounded message; ``.value`` keeps the original."""
    error = InvalidParameterError(name, ShortRepr(value), reason)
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
SHARES_TOPIC = "shares"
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
        SHARES_TOPIC,
        ALIVE_TOPIC,
    }
)
"""Last chunk of every per-robot key expression."""

id_match = re.compile(ID_PATTERN).fullmatch


def is_valid_id(value: object) -> bool:
    """Whether ``value`` is a valid swarm / robot / issuer id (``[A-Za-z0-9_-]{1,64}``)."""
    return type(value) is str and id_match(value) is not None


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
        raise invalid_parameter(name, value, f"must be a str, got {type(value).__name__}")
    if id_match(value) is None:
        raise invalid_parameter(name, value, f"must match {ID_PATTERN}")
    return value


def _robot_id(value: object, *, allow_wildcard: bool) -> str:
    robot = validate_id("robot", value, allow_wildcard=allow_wildcard)
    if robot in RESERVED_ROBOT_IDS:
        raise invalid_parameter("robot", value, "is reserved")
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
        raise invalid_parameter("topic", topic, f"must be one of {sorted(ROBOT_TOPICS)}")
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


def shares_key(swarm: str, robot: str) -> str:
    """Key of a robot's :class:`ShareClaims`: ``cbfswarm/<swarm>/<robot>/shares``."""
    return robot_key(swarm, robot, SHARES_TOPIC)


def alive_key(swarm: str, robot: str) -> str:
    """Liveliness token key of a robot's agent: ``cbfswarm/<swarm>/<robot>/alive``."""
    return robot_key(swarm, robot, ALIVE_TOPIC)


def sim_tick_key(swarm: str) -> str:
    """Key of the simulator's :class:`SimTick`: ``cbfswarm/<swarm>/sim/tick``."""
    swarm = validate_id("swarm", swarm, allow_wildcard=True)
    return f"{KEY_PREFIX}/{swarm}/{SIM_NAMESPACE}/{SIM_TICK_TOPIC}"


SIM_READY_TOPIC = "ready"


def sim_ready_key(swarm: str) -> str:
    """Liveliness token key of a running swarm: ``cbfswarm/<swarm>/sim/ready``.

    The simulator declares it once every robot's agent is alive, subscribed and has a
    goal (tick 0 follows), and withdraws it when the run ends: a client may rely on
    goals it sends while the token is there."""
    swarm = validate_id("swarm", swarm, allow_wildcard=True)
    return f"{KEY_PREFIX}/{swarm}/{SIM_NAMESPACE}/{SIM_READY_TOPIC}"


SIM_CELL_TOPIC = "cell"

MAX_CELL_INDEX = 1_000_000
"""Largest grid cell index magnitude in a cell key."""

MAX_CELL_SIZE_MM = 1_000_000
"""Largest cell size in a cell key (mm)."""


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
        raise invalid_parameter("cell_size_m", cell_size_m, "must be in (0, 1000] m")
    for name, value in (("cell_x", cell_x), ("cell_y", cell_y)):
        if type(value) is not int or abs(value) > MAX_CELL_INDEX:
            raise invalid_parameter(name, value, f"must be an int within +/-{MAX_CELL_INDEX}")
    return f"{KEY_PREFIX}/{swarm}/{SIM_NAMESPACE}/{SIM_CELL_TOPIC}/{size_mm}/{cell_x}/{cell_y}"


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
    if id_match(swarm) is None:
        raise DecodeError("key", f"swarm id {swarm[:80]!r} does not match {ID_PATTERN}")
    if id_match(robot) is None:
        raise DecodeError("key", f"robot id {robot[:80]!r} does not match {ID_PATTERN}")
    if robot in RESERVED_ROBOT_IDS:
        raise DecodeError("key", f"{robot!r} is a reserved namespace, not a robot id")
    if topic not in ROBOT_TOPICS:
        raise DecodeError("key", f"unknown topic {topic[:80]!r}")
    return RobotKey(swarm, robot, topic)
