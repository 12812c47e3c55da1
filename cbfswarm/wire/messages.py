"""The messages of the wire protocol, each field declared once (see
:mod:`cbfswarm.wire.schema`).

Everything that travels between processes (simulator, mocap relay, agents, coordinator,
operator tools) is a message defined here; ``docs/protocol.md`` describes the same
thing for people who do not use Python (a test keeps the two in step).

Over 600 lines on purpose: one declaration per wire message, each with its field
documentation and its own checks, and the tables of them all; splitting it would scatter
the protocol that ``docs/protocol.md`` mirrors in one place.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, NamedTuple, TypeAlias

import msgpack

from cbfswarm.errors import DecodeError
from cbfswarm.wire.checks import (
    ANGLE,
    BARRIER,
    DEADLINE,
    DISTANCE,
    DURATION,
    DUTY,
    GOAL_POSITION,
    ISSUER,
    MAX_STAMP_S,
    MAX_TEXT_LEN,
    POSITION,
    ROBOT,
    SPEED,
    STAMP,
    TURN_RATE,
    CheckInfo,
    FieldError,
    bool_check,
    choice,
    float_check,
    format_number,
    int_check,
    optional,
    register_check,
    text,
    token,
    type_name,
)
from cbfswarm.wire.keys import (
    DESIRED_TOPIC,
    GOAL_ACK_TOPIC,
    GOAL_TOPIC,
    KEY_PREFIX,
    POSE_TOPIC,
    SAFE_VELOCITY_TOPIC,
    SHARES_TOPIC,
    SIM_CELL_TOPIC,
    SIM_NAMESPACE,
    SIM_TICK_TOPIC,
    STATUS_TOPIC,
    WHEELS_TOPIC,
    invalid_parameter,
    is_valid_id,
)
from cbfswarm.wire.schema import (
    MAX_CONTAINERS,
    MessageBase,
    check_version,
    json_schema,
    message,
    payload_size,
    unpack,
    wire_field,
)

__all__ = [
    "GOAL_SUPERSEDED",
    "MAX_SHARE_CLAIMS",
    "MAX_SHARE_CLAIM_M2PS",
    "MAX_SHARE_ROWS",
    "MAX_SIM_TICK_PAYLOAD_BYTES",
    "MAX_SIM_TICK_POSES",
    "MESSAGE_TYPES",
    "POSE_SOURCES",
    "TOPIC_TYPES",
    "AgentStatus",
    "DesiredVelocity",
    "Goal",
    "GoalAck",
    "GoalReply",
    "Message",
    "Pose",
    "SafeVelocity",
    "ShareClaims",
    "SimTick",
    "WheelCommand",
    "decode_any",
    "message_json_schema",
    "message_type_of_key",
    "sim_tick_payload_limit",
]

MAX_SIM_TICK_PAYLOAD_BYTES = 4 << 20
"""Largest accepted :class:`SimTick` payload (4 MiB; a valid tick always fits)."""

MAX_SIM_TICK_POSES = 10_000
"""Largest number of poses in one :class:`SimTick`."""

MAX_SHARE_ROWS = 10_000
"""Most rows one :class:`SafeVelocity` may carry (one per other robot at most)."""
MAX_SHARE_CLAIMS = 1024
"""Most neighbours one :class:`ShareClaims` message may address."""

MAX_SHARE_CLAIM_M2PS = 1e3
"""Largest accepted ``|q|`` of a share claim (m^2/s). Physical values are below
``2 * 2 * alpha * exchange radius`` (about 1 m^2/s); anything beyond is corrupt."""

POSE_SOURCES = frozenset({"sim", "mocap", "odometry"})
"""Allowed values of :attr:`Pose.source`."""

GOAL_SUPERSEDED = "superseded"
"""How the ``why`` of a :class:`GoalAck` starts when the agent did not take the goal
because it already follows a newer one (a larger ``stamp_s``, from any issuer): not an
error, a live goal change. An issuer that sees it stops sending that robot goals."""


@message("pose")
class Pose(MessageBase):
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

    robot: str = wire_field("r", ROBOT)
    stamp_s: float = wire_field("s", STAMP)
    frame: str = wire_field("f", token)
    x_m: float = wire_field("x", POSITION)
    y_m: float = wire_field("y", POSITION)
    theta_rad: float = wire_field("th", ANGLE)
    source: str = wire_field("src", choice(POSE_SOURCES))
    tick: int | None = wire_field("k", optional(int_check), default=None)


@message("wheels")
class WheelCommand(MessageBase):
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
        valid_until_s: The latest time the command may act, on the clock of the pose
            stamps (``pose_stamp_s`` plus the agent's hold time): the simulator and the
            wheel driver brake the robot from then on unless a newer command came;
            ``None``: no deadline (the receiver's own watchdog applies).
    """

    robot: str = wire_field("r", ROBOT)
    stamp_s: float = wire_field("s", STAMP)
    left: float = wire_field("dl", DUTY)
    right: float = wire_field("dr", DUTY)
    v_mps: float = wire_field("lin", SPEED)
    omega_radps: float = wire_field("ang", TURN_RATE)
    tick: int | None = wire_field("k", optional(int_check), default=None)
    vx_mps: float | None = wire_field("vx", optional(SPEED), default=None)
    vy_mps: float | None = wire_field("vy", optional(SPEED), default=None)
    pose_stamp_s: float | None = wire_field("ps", optional(STAMP), default=None)
    valid_until_s: float | None = wire_field("vu", optional(DEADLINE), default=None)


@message("goal")
class Goal(MessageBase):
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

    robot: str = wire_field("r", ROBOT)
    x_m: float = wire_field("x", GOAL_POSITION)
    y_m: float = wire_field("y", GOAL_POSITION)
    heading_rad: float | None = wire_field("h", optional(ANGLE))
    stamp_s: float = wire_field("s", STAMP)
    issuer: str = wire_field("i", ISSUER)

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
                data = unpack(cls.TYPE_TAG, payload, cls.MAX_PAYLOAD_BYTES, cls.MAX_CONTAINERS)
            except DecodeError:
                raise error from None
            issuer = data.get("i")
            if not is_valid_id(issuer):
                raise error from None
            try:
                stamp_s: float | None = STAMP(data.get("s"))
            except FieldError:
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


@message("goal_ack")
class GoalAck(MessageBase):
    """Agent's reply to a :class:`Goal` (topic ``goal_ack``, type tag ``"goal_ack"``).

    Attributes:
        robot: Robot id that received the goal.
        accepted: Whether the goal was accepted.
        reason: Why it was rejected (free text, at most 1024 characters; may be empty).
        stamp_s: Time of the reply, seconds (>= 0).
        issuer: Issuer of the goal being answered (copied from :attr:`Goal.issuer`).
        goal_stamp_s: :attr:`Goal.stamp_s` of the goal being answered, or ``None``.
    """

    robot: str = wire_field("r", ROBOT)
    accepted: bool = wire_field("ok", bool_check)
    reason: str = wire_field("why", text)
    stamp_s: float = wire_field("s", STAMP)
    issuer: str = wire_field("i", ISSUER)
    goal_stamp_s: float | None = wire_field("gs", optional(STAMP), default=None)


@message("status", kw_only=True)
class AgentStatus(MessageBase):
    """Telemetry of one agent for operators (topic ``status``, type tag ``"status"``).

    Keyword-only. Optional values are ``None`` when unknown (no pose yet, no goal, no
    neighbor in range, ...).

    Attributes:
        robot: Robot id.
        stamp_s: Time of the report, seconds (>= 0).
        tick: Control-loop iteration (the sim tick in lockstep mode), >= 0.
        filter_status: Outcome of the last step, a token (``[A-Za-z0-9_./-]{1,64}``):
            ``"optimal"``, ``"infeasible"``, ``"solver_failed"``, ``"no_answer"``,
            ``"idle"``, ``"stale_pose"``, ``"awaiting_cell"``, ``"overrun"``,
            ``"clock_jump"`` or ``"error"`` (see docs/protocol.md).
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
        share_messages: Adaptive responsibility: scalars this agent has published
            (one per exchange neighbour per tick) (>= 0).
        share_fallbacks: Pair-ticks it took its share's lower end for lack of the
            neighbour's message of the previous tick (>= 0).
        share_stale: Of those, messages that came but carried another tick (>= 0).
    """

    robot: str = wire_field("r", ROBOT)
    stamp_s: float = wire_field("s", STAMP)
    tick: int = wire_field("k", int_check)
    filter_status: str = wire_field("fs", token)
    active_constraints: int = wire_field("ac", int_check, default=0)
    solve_time_s: float = wire_field("st", DURATION, default=0.0)
    neighbors_seen: int = wire_field("nb", int_check, default=0)
    last_error: str | None = wire_field("err", optional(text), default=None)
    desired_vx_mps: float = wire_field("dvx", SPEED, default=0.0)
    desired_vy_mps: float = wire_field("dvy", SPEED, default=0.0)
    safe_vx_mps: float = wire_field("svx", SPEED, default=0.0)
    safe_vy_mps: float = wire_field("svy", SPEED, default=0.0)
    wheel_left: float = wire_field("wl", DUTY, default=0.0)
    wheel_right: float = wire_field("wr", DUTY, default=0.0)
    infeasible_count: int = wire_field("inf", int_check, default=0)
    dropped_messages: int = wire_field("drop", int_check, default=0)
    decode_errors: int = wire_field("derr", int_check, default=0)
    pose_age_s: float | None = wire_field("pa", optional(DURATION), default=None)
    x_m: float | None = wire_field("x", optional(POSITION), default=None)
    y_m: float | None = wire_field("y", optional(POSITION), default=None)
    theta_rad: float | None = wire_field("th", optional(ANGLE), default=None)
    goal_x_m: float | None = wire_field("gx", optional(GOAL_POSITION), default=None)
    goal_y_m: float | None = wire_field("gy", optional(GOAL_POSITION), default=None)
    min_neighbor_distance_m: float | None = wire_field("dmin", optional(DISTANCE), default=None)
    min_barrier: float | None = wire_field("hmin", optional(BARRIER), default=None)
    uptime_s: float = wire_field("up", DURATION, default=0.0)
    deadlock_events: int = wire_field("dl", int_check, default=0)
    stale_neighbors: int = wire_field("stn", int_check, default=0)
    uncooperative_neighbors: int = wire_field("unc", int_check, default=0)
    share_messages: int = wire_field("shm", int_check, default=0)
    share_fallbacks: int = wire_field("shf", int_check, default=0)
    share_stale: int = wire_field("shx", int_check, default=0)


@message("desired")
class DesiredVelocity(MessageBase):
    """Desired velocity for a centralized filter (topic ``desired``, tag ``"desired"``).

    Attributes:
        robot: Robot id.
        stamp_s: Time it was computed, seconds (>= 0).
        tick: Control-loop iteration (sim tick in lockstep mode), echoed in
            :class:`SafeVelocity` so the agent can match the answer.
        vx_mps: Desired velocity x (world frame), m/s.
        vy_mps: Desired velocity y (world frame), m/s.
    """

    robot: str = wire_field("r", ROBOT)
    stamp_s: float = wire_field("s", STAMP)
    tick: int = wire_field("k", int_check)
    vx_mps: float = wire_field("vx", SPEED)
    vy_mps: float = wire_field("vy", SPEED)


def _check_share_rows(value: object) -> tuple[float, ...]:
    if not isinstance(value, tuple | list):
        raise FieldError(f"must be an array of numbers, got {type_name(value)}")
    if len(value) % 3:
        raise FieldError(f"must hold (a_x, a_y, b) triples, got {len(value)} numbers")
    if len(value) > 3 * MAX_SHARE_ROWS:
        raise FieldError(f"at most {MAX_SHARE_ROWS} rows, got {len(value) // 3}")
    rows = tuple(BARRIER(item) for item in value)  # |a| and |b| far below 1e14
    return value if type(value) is tuple and rows == value else rows


register_check(
    _check_share_rows,
    CheckInfo("array of float", f"[-1e14, 1e14] each, at most {MAX_SHARE_ROWS} triples"),
)


@message("safe_velocity")
class SafeVelocity(MessageBase):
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
        share_rows: This robot's shares of the pair rows, split with the solve
            (lockstep unicycles: what the agent certifies its wheels' motion against),
            flattened ``(a_x, a_y, b)`` triples meaning ``a_x w_x + a_y w_y <= b`` (a in
            m, b in m^2/s); empty when not sent.
        valid_until_s: The latest time the agent may act on it, on the clock of the
            pose stamps (the stamp of the oldest pose of the solve plus the hold time):
            past it the agent brakes instead; ``None``: no deadline.
    """

    robot: str = wire_field("r", ROBOT)
    stamp_s: float = wire_field("s", STAMP)
    tick: int = wire_field("k", int_check)
    vx_mps: float = wire_field("vx", SPEED)
    vy_mps: float = wire_field("vy", SPEED)
    status: str = wire_field("fs", token)
    active_rows: int = wire_field("ac", int_check, default=0)
    solve_time_s: float = wire_field("st", DURATION, default=0.0)
    share_rows: tuple[float, ...] = wire_field("sr", _check_share_rows, default=(), to_wire=list)
    valid_until_s: float | None = wire_field("vu", optional(DEADLINE), default=None)


def _worst_pose_item_bytes() -> int:
    """Largest msgpack size of one pose inside a :class:`SimTick` (longest strings,
    9-byte numbers)."""
    worst = {
        "r": "r" * 64,
        "s": 1.5,
        "f": "f" * 64,
        "x": 1.5,
        "y": 1.5,
        "th": 1.5,
        "src": max(POSE_SOURCES, key=len),
        "k": (1 << 63) - 1,
    }
    return len(msgpack.packb(worst))


SIM_TICK_HEADER_BYTES = 128
"""Bound on a :class:`SimTick`'s bytes besides its poses (header, tick, times)."""


def sim_tick_payload_limit(n_poses: int) -> int:
    """Largest valid :class:`SimTick` payload with at most ``n_poses`` poses (bytes): a
    receiver that knows the swarm's roster drops bigger frames before decoding them, so
    a hostile frame costs it microseconds, never the time its own pose needs."""
    return min(MAX_SIM_TICK_PAYLOAD_BYTES, SIM_TICK_HEADER_BYTES + n_poses * _POSE_ITEM_BYTES)


def _check_poses(value: object) -> tuple[Pose, ...]:
    if not isinstance(value, tuple | list):
        raise FieldError(f"must be a tuple of Pose, got {type_name(value)}")
    if len(value) > MAX_SIM_TICK_POSES:
        raise FieldError(f"at most {MAX_SIM_TICK_POSES} poses, got {len(value)}")
    for i, pose in enumerate(value):
        if not isinstance(pose, Pose):
            raise FieldError(f"item {i} must be a Pose, got {type_name(pose)}")
    check_unique_robots(value)
    return value if type(value) is tuple else tuple(value)


def check_unique_robots(poses: tuple[Pose, ...] | list[Pose]) -> None:
    if len({pose.robot for pose in poses}) == len(poses):
        return
    seen: set[str] = set()
    for pose in poses:
        if pose.robot in seen:
            raise FieldError(f"duplicate robot {pose.robot!r}")
        seen.add(pose.robot)


def _poses_from_wire(value: object) -> tuple[Pose, ...]:
    if type(value) is not list:
        raise FieldError(f"must be an array, got {type_name(value)}")
    if len(value) > MAX_SIM_TICK_POSES:
        raise FieldError(f"at most {MAX_SIM_TICK_POSES} poses, got {len(value)}")
    poses = []
    for i, item in enumerate(value):
        if type(item) is not dict:
            raise FieldError(f"item {i} must be a map, got {type_name(item)}")
        try:
            poses.append(Pose.from_wire(item, 0))
        except FieldError as exc:
            raise FieldError(f"item {i}: {exc.reason}") from None
    check_unique_robots(poses)
    return tuple(poses)


_POSE_ITEM_BYTES = _worst_pose_item_bytes()

register_check(_check_poses, CheckInfo("array of maps", f"at most {MAX_SIM_TICK_POSES} poses"))


def _poses_to_wire(poses: tuple[Pose, ...]) -> list[dict[str, Any]]:
    return [pose.to_wire() for pose in poses]


@message(
    "sim_tick",
    max_payload_bytes=MAX_SIM_TICK_PAYLOAD_BYTES,
    max_containers=MAX_CONTAINERS + MAX_SIM_TICK_POSES,
)
class SimTick(MessageBase):
    """One lockstep simulation step (key ``cbfswarm/<swarm>/sim/tick``, tag ``"sim_tick"``).

    Attributes:
        tick: Tick index k (>= 0).
        sim_time_s: Simulated time at this tick, seconds (>= 0).
        stamp_s: Wall-clock time of publication, seconds (>= 0).
        poses: Poses of all robots at this tick (at most :data:`MAX_SIM_TICK_POSES`,
            distinct robot ids). On the wire, each pose is a pose map without
            ``"v"`` / ``"t"``.
    """

    tick: int = wire_field("k", int_check)
    sim_time_s: float = wire_field("st", DURATION)
    stamp_s: float = wire_field("s", STAMP)
    poses: tuple[Pose, ...] = wire_field(
        "p", _check_poses, default=(), from_wire=_poses_from_wire, to_wire=_poses_to_wire
    )


def _check_neighbours(value: object) -> tuple[str, ...]:
    if not isinstance(value, tuple | list):
        raise FieldError(f"must be an array of robot ids, got {type_name(value)}")
    if len(value) > MAX_SHARE_CLAIMS:
        raise FieldError(f"at most {MAX_SHARE_CLAIMS} neighbours, got {len(value)}")
    ids = tuple(ROBOT(v) for v in value)
    if len(set(ids)) != len(ids):
        raise FieldError("duplicate neighbour id")
    return ids


def _check_claims(value: object) -> tuple[float, ...]:
    if not isinstance(value, tuple | list):
        raise FieldError(f"must be an array of numbers, got {type_name(value)}")
    if len(value) > MAX_SHARE_CLAIMS:
        raise FieldError(f"at most {MAX_SHARE_CLAIMS} claims, got {len(value)}")
    claims = tuple(SHARE_CLAIM(v) for v in value)
    return claims


def _check_epochs(value: object) -> tuple[float, ...]:
    if not isinstance(value, tuple | list):
        raise FieldError(f"must be an array of numbers, got {type_name(value)}")
    if len(value) > MAX_SHARE_CLAIMS:
        raise FieldError(f"at most {MAX_SHARE_CLAIMS} epochs, got {len(value)}")
    return tuple(EPOCH(v) for v in value)


EPOCH = float_check(0.0, MAX_STAMP_S)
SHARE_CLAIM = float_check(-MAX_SHARE_CLAIM_M2PS, MAX_SHARE_CLAIM_M2PS)
register_check(
    _check_neighbours, CheckInfo("array of str", f"at most {MAX_SHARE_CLAIMS} distinct ids")
)
register_check(
    _check_epochs, CheckInfo("array of float", f"[0, {format_number(MAX_STAMP_S)}] each")
)
register_check(
    _check_claims,
    CheckInfo("array of float", f"[-{MAX_SHARE_CLAIM_M2PS:g}, {MAX_SHARE_CLAIM_M2PS:g}] each"),
)


@message("shares")
class ShareClaims(MessageBase):
    """One robot's adaptive-responsibility messages of one tick (topic ``shares``, type
    tag ``"shares"``; see :mod:`cbfswarm.agent.shares`).

    One scalar per neighbour in the exchange set: ``claims[k]`` is robot ``robot``'s
    message ``q`` (m^2/s) to ``neighbors[k]`` for the pair's split at ``tick + 1``. A
    receiver reads only its own entry and drops the message (counted) if the key's
    robot is not ``robot``, the sender is not on the roster, or a value is out of range.

    Attributes:
        robot: Sender's id (must be the key's robot).
        tick: Tick the messages were computed at (the simulator's tick), >= 0.
        stamp_s: Time of publication, seconds (>= 0).
        neighbors: Ids of the neighbours addressed (distinct, not ``robot``).
        claims: One ``q`` per neighbour, finite, ``|q| <=`` :data:`MAX_SHARE_CLAIM_M2PS`.
        epochs: Realtime agreed splits (:mod:`cbfswarm.agent.splits`): one epoch per
            neighbour (s, the proposing robot's clock), ``claims`` then holding the
            fraction proposed (to a neighbour whose id sorts after ``robot``) or the
            usage ``-2 dᵀû`` (m^2/s, to one whose id sorts before); empty in lockstep.
    """

    robot: str = wire_field("r", ROBOT)
    tick: int = wire_field("k", int_check)
    stamp_s: float = wire_field("s", STAMP)
    neighbors: tuple[str, ...] = wire_field("n", _check_neighbours, default=())
    claims: tuple[float, ...] = wire_field("q", _check_claims, default=())
    epochs: tuple[float, ...] = wire_field("e", _check_epochs, default=(), to_wire=list)

    def __post_init__(self) -> None:
        MessageBase.__post_init__(self)
        try:
            _check_share_entries(self.robot, self.neighbors, self.claims, self.epochs)
        except FieldError as error:
            raise invalid_parameter("claims", self.claims, error.reason) from None

    @classmethod
    def from_wire(cls, data: dict[Any, Any], n_header: int) -> ShareClaims:
        # (the slotted dataclass is a new class: zero-argument super() would not find it)
        message = super(ShareClaims, cls).from_wire(data, n_header)  # noqa: UP008
        _check_share_entries(message.robot, message.neighbors, message.claims, message.epochs)
        return message

    def claim_for(self, robot: str) -> float | None:
        """The message for ``robot``, or None if it is not addressed."""
        try:
            return self.claims[self.neighbors.index(robot)]
        except ValueError:
            return None


def _check_share_entries(
    robot: str,
    neighbors: tuple[str, ...],
    claims: tuple[float, ...],
    epochs: tuple[float, ...] = (),
) -> None:
    if len(neighbors) != len(claims):
        raise FieldError(f"{len(neighbors)} neighbours but {len(claims)} claims")
    if epochs and len(epochs) != len(neighbors):
        raise FieldError(f"{len(neighbors)} neighbours but {len(epochs)} epochs")
    if robot in neighbors:
        raise FieldError(f"robot {robot!r} addresses itself")


Message: TypeAlias = (
    Pose
    | WheelCommand
    | Goal
    | GoalAck
    | AgentStatus
    | DesiredVelocity
    | SafeVelocity
    | SimTick
    | ShareClaims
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
            ShareClaims,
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
    data = unpack(_ANY_KIND, payload, _MAX_ANY_PAYLOAD_BYTES, _MAX_ANY_CONTAINERS)
    tag = check_version(_ANY_KIND, data)
    cls = MESSAGE_TYPES.get(tag)
    if cls is None:
        raise DecodeError(_ANY_KIND, f"unknown type tag {tag[:80]!r}")
    size = payload_size(payload)
    if size > cls.MAX_PAYLOAD_BYTES:
        raise DecodeError(tag, f"payload is {size} bytes, limit is {cls.MAX_PAYLOAD_BYTES}")
    try:
        return cls.from_wire(data, 2)
    except FieldError as exc:
        raise DecodeError(tag, exc.reason) from None


TOPIC_TYPES: Mapping[str, type[Message]] = MappingProxyType(
    {
        POSE_TOPIC: Pose,
        WHEELS_TOPIC: WheelCommand,
        GOAL_TOPIC: Goal,
        GOAL_ACK_TOPIC: GoalAck,
        STATUS_TOPIC: AgentStatus,
        DESIRED_TOPIC: DesiredVelocity,
        SAFE_VELOCITY_TOPIC: SafeVelocity,
        SHARES_TOPIC: ShareClaims,
    }
)
"""Message class of each per-robot topic (the ``alive`` topic carries no message)."""


def message_type_of_key(key: str) -> type[Message] | None:
    """The message class a concrete key carries (``cbfswarm/<swarm>/<robot>/status`` ->
    :class:`AgentStatus`, ``.../sim/tick`` and ``.../sim/cell/...`` -> :class:`SimTick`),
    or ``None`` for a key of no message (liveliness, another protocol). Ids are not
    checked here: the receiver checks the key when it decodes."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != KEY_PREFIX:
        return None
    if parts[2] == SIM_NAMESPACE:
        if parts[3:] == [SIM_TICK_TOPIC] or (len(parts) == 7 and parts[3] == SIM_CELL_TOPIC):
            return SimTick
        return None
    return TOPIC_TYPES.get(parts[3]) if len(parts) == 4 else None


def message_json_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema of a message's payload map (see
    :func:`cbfswarm.wire.schema.json_schema`)."""
    return json_schema(cls, nested={"Pose": Pose})
