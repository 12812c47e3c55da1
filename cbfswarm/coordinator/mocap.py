"""Motion-capture relay: rigid bodies from a mocap rig -> one ``Pose`` per robot over Zenoh.

``cbfswarm mocap`` connects to a motion-capture system through the ``motioncapture``
package (libmotioncapture's Python bindings: ``vicon``, ``optitrack``, ``qualisys``,
``vrpn`` and a ``mock`` rig in the PyPI wheel), maps each tracked rigid body to a robot id
with a bodies file, projects its 3-D pose to a planar pose ``(x, y, theta)`` in the arena
frame and publishes :class:`~cbfswarm.protocol.Pose` (``source="mocap"``) on
``cbfswarm/<swarm>/<robot>/pose`` once per rig frame, i.e. at the rig's rate.

Frames
------
*Rig frame*: the mocap system's world frame, as ``motioncapture`` reports it (positions in
rig units, metres for libmotioncapture's backends; orientation a unit quaternion
``(w, x, y, z)`` rotating body axes into rig axes). *Arena frame*: the frame the swarm
works in (goals, the safety distance, agents' poses): z up, x and y on the floor. The
bodies file says how to get from one to the other:

1. ``units``: multiply rig positions by the unit's size in metres (``mm`` -> 0.001).
2. ``up_axis``: the rig's vertical axis. ``"z"`` keeps the axes; ``"y"`` (a Y-up rig, e.g.
   OptiTrack Motive's default) maps rig ``(x, y, z)`` to ``(x, -z, y)``, a proper rotation
   that puts the rig's up axis on z.
3. ``origin_m``, ``yaw_rad``: the arena origin in that (metric, z-up) rig frame, and the
   angle of the arena x axis counter-clockwise from the rig x axis about z. A point
   ``p`` maps to ``Rz(yaw)^T (p - origin)``.

The heading ``theta`` is the direction of the body's x axis projected on the floor,
``atan2`` of its arena y and x components (the ZYX-Euler yaw), plus the body's
``heading_offset_rad`` (how far the robot's forward direction is turned from the body's
x axis, counter-clockwise). It is undefined when the body's x axis is vertical; such a
sample is dropped and counted.

Bodies file (TOML)::

    frame = "world"              # Pose.frame on the wire [default: world]

    [arena]
    units = "m"                  # rig position unit: m, cm or mm [default: m]
    up_axis = "z"                # rig vertical axis: z or y [default: z]
    origin_m = [0.0, 0.0]        # arena origin in the rig floor plane, m [default: 0, 0]
    yaw_rad = 0.0                # arena x axis, CCW from the rig x axis, rad [default: 0]

    [[body]]
    name = "duckie01"            # rigid-body name as the rig streams it
    robot = "db1"                # cbfswarm robot id
    heading_offset_rad = 0.0     # robot forward vs body x axis, CCW, rad [default: 0]

Bodies the rig streams that are not in the file are ignored (counted); a configured body
missing from a frame is counted and nothing is published for it that frame (agents
see its pose age grow). Samples with a non-finite position or quaternion, a zero
quaternion or a vertical x axis are dropped (counted).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType, MappingProxyType
from typing import Any, Literal, Protocol

import zenoh

from cbfswarm import _validation
from cbfswarm.errors import CbfSwarmError, ConfigError, MissingExtraError
from cbfswarm.protocol import (
    Pose,
    config_robot_id,
    pose_key,
    validate_id,
)

__all__ = [
    "DEFAULT_FRAME",
    "KNOWN_SYSTEMS",
    "UNITS_IN_M",
    "ArenaFrame",
    "BodyMapping",
    "MocapConfig",
    "MocapRelay",
    "MocapUnavailableError",
    "PlanarPose",
    "RelayCounters",
    "Rig",
    "add_mocap_arguments",
    "connect_rig",
    "heading_from_quaternion",
    "load_mocap_config",
    "parse_mocap_config",
    "project_to_arena",
    "relay_frames",
    "run_mocap",
    "wrap_angle",
]

log = logging.getLogger(__name__)

DEFAULT_FRAME = "world"
"""``Pose.frame`` published by default: the frame the agents' goals are given in."""

UNITS_IN_M: Mapping[str, float] = MappingProxyType({"m": 1.0, "cm": 0.01, "mm": 0.001})
"""Size in metres of each accepted rig position unit."""

KNOWN_SYSTEMS = ("mock", "vicon", "optitrack", "qualisys", "vrpn")
"""Backends of the ``motioncapture`` PyPI wheel (other builds may have more: any name is
passed through, and the backend says if it does not know it)."""

INSTALL_HINT = "pip install 'cbfswarm[mocap]'"

_MOCK_MAX_RATE_HZ = 1000
"""The mock rig sleeps int(1000 / frequency) ms per frame: above 1000 Hz that is 0 ms."""

_MOCK_BODY = re.compile(r"([^(;]{1,99})\(([^()]*)\)")
_DEGENERATE_EPS = 1e-9


class MocapUnavailableError(MissingExtraError):
    """The ``motioncapture`` package is not installed (it is the ``mocap`` extra)."""


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ArenaFrame:
    """Where the arena frame sits in the rig frame.

    Attributes:
        rig_unit_in_m: Size of one rig position unit in metres (0.001 for mm).
        rig_up_axis: The rig's vertical axis, ``"z"`` or ``"y"`` (see the module doc).
        origin_in_rig_m: Arena origin in the rig's floor plane (after units and the
            up-axis change), metres.
        yaw_of_arena_in_rig_rad: Angle of the arena x axis, counter-clockwise from the
            rig x axis about the vertical, radians.
    """

    rig_unit_in_m: float = 1.0
    rig_up_axis: Literal["z", "y"] = "z"
    origin_in_rig_m: tuple[float, float] = (0.0, 0.0)
    yaw_of_arena_in_rig_rad: float = 0.0

    def __post_init__(self) -> None:
        if not (_is_number(self.rig_unit_in_m) and self.rig_unit_in_m > 0):
            raise ConfigError(
                f"rig_unit_in_m must be a finite number > 0, got {self.rig_unit_in_m}"
            )
        if self.rig_up_axis not in ("z", "y"):
            raise ConfigError(f"rig_up_axis must be 'z' or 'y', got {self.rig_up_axis!r}")
        if len(self.origin_in_rig_m) != 2 or not all(map(_is_number, self.origin_in_rig_m)):
            raise ConfigError(
                f"origin_in_rig_m must be 2 finite numbers, got {self.origin_in_rig_m}"
            )
        if not _is_number(self.yaw_of_arena_in_rig_rad):
            raise ConfigError(
                f"yaw_of_arena_in_rig_rad must be finite, got {self.yaw_of_arena_in_rig_rad}"
            )


@dataclass(frozen=True, slots=True)
class BodyMapping:
    """One tracked rigid body and the robot it is.

    Attributes:
        body_name: Rigid-body name as the rig streams it.
        robot: cbfswarm robot id its pose is published for.
        heading_offset_rad: Robot forward direction, counter-clockwise from the body's
            x axis about the vertical, radians (added to the projected heading).
    """

    body_name: str
    robot: str
    heading_offset_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class MocapConfig:
    """A loaded bodies file (see :func:`load_mocap_config`).

    Attributes:
        bodies: Body -> robot mappings (distinct body names, distinct robots).
        arena: Rig frame -> arena frame transform.
        frame: ``Pose.frame`` to publish.
    """

    bodies: tuple[BodyMapping, ...]
    arena: ArenaFrame = field(default_factory=ArenaFrame)
    frame: str = DEFAULT_FRAME

    @property
    def by_body_name(self) -> Mapping[str, BodyMapping]:
        """Each mapping by its rigid-body name."""
        return MappingProxyType({body.body_name: body for body in self.bodies})

    @property
    def robot_ids(self) -> tuple[str, ...]:
        """Robot ids, in file order."""
        return tuple(body.robot for body in self.bodies)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


_TOP_KEYS = {"frame", "arena", "body"}
_ARENA_KEYS = {"units", "up_axis", "origin_m", "yaw_rad"}
_BODY_KEYS = {"name", "robot", "heading_offset_rad"}
_FRAME_PATTERN = re.compile(r"[A-Za-z0-9_./-]{1,64}")


def load_mocap_config(path: str | Path) -> MocapConfig:
    """Load and check a bodies file (TOML, format in the module doc).

    Raises:
        ConfigError: missing or unreadable file, invalid TOML, unknown keys, no bodies,
            a body without a name, a bad, reserved or duplicate robot id, a duplicate
            body name, an unknown unit or up axis, or a number that is not finite.
            The message names the file and the offending entry.
    """
    path = Path(path)
    data = _validation.load_toml(path, "mocap bodies file")
    return parse_mocap_config(data, str(path))


def parse_mocap_config(data: Mapping[str, Any], where: str = "mocap config") -> MocapConfig:
    """:func:`load_mocap_config` on already-parsed TOML data."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(_TOP_KEYS)})")
    frame = data.get("frame", DEFAULT_FRAME)
    if not isinstance(frame, str) or _FRAME_PATTERN.fullmatch(frame) is None:
        raise ConfigError(f"{where}: frame must match [A-Za-z0-9_./-]{{1,64}}, got {frame!r}")
    arena = _parse_arena(data.get("arena", {}), where)
    bodies_data = data.get("body")
    if not isinstance(bodies_data, list) or not bodies_data:
        raise ConfigError(f"{where}: needs at least one [[body]] table with name and robot")
    bodies: list[BodyMapping] = []
    names: set[str] = set()
    robots: set[str] = set()
    for index, body in enumerate(bodies_data):
        entry = f"{where}: body #{index}"
        if not isinstance(body, dict):
            raise ConfigError(f"{entry}: must be a table")
        unknown = set(body) - _BODY_KEYS
        if unknown:
            raise ConfigError(
                f"{entry}: unknown keys {sorted(unknown)} (known: {sorted(_BODY_KEYS)})"
            )
        name = body.get("name")
        if not isinstance(name, str) or not name.strip() or len(name) > 99:
            raise ConfigError(
                f"{entry}: name must be a non-empty string (at most 99 characters), got {name!r}"
            )
        entry = f"{where}: body {name!r}"
        if name in names:
            raise ConfigError(f"{entry}: duplicate body name")
        robot = config_robot_id(body.get("robot"), entry)
        if robot in robots:
            raise ConfigError(f"{entry}: robot {robot!r} is already mapped to another body")
        offset = body.get("heading_offset_rad", 0.0)
        if not _is_number(offset):
            raise ConfigError(
                f"{entry}: heading_offset_rad must be a finite number, got {offset!r}"
            )
        names.add(name)
        robots.add(robot)
        bodies.append(BodyMapping(name, robot, float(offset)))
    return MocapConfig(tuple(bodies), arena, frame)


def _parse_arena(data: object, where: str) -> ArenaFrame:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: [arena] must be a table")
    unknown = set(data) - _ARENA_KEYS
    if unknown:
        raise ConfigError(
            f"{where}: [arena]: unknown keys {sorted(unknown)} (known: {sorted(_ARENA_KEYS)})"
        )
    units = data.get("units", "m")
    if units not in UNITS_IN_M:
        raise ConfigError(
            f"{where}: [arena] units must be one of {list(UNITS_IN_M)}, got {units!r}"
        )
    up_axis = data.get("up_axis", "z")
    if up_axis not in ("z", "y"):
        raise ConfigError(f"{where}: [arena] up_axis must be 'z' or 'y', got {up_axis!r}")
    origin = data.get("origin_m", [0.0, 0.0])
    if not (isinstance(origin, list) and len(origin) == 2 and all(map(_is_number, origin))):
        raise ConfigError(
            f"{where}: [arena] origin_m must be [x, y] of finite numbers (m), got {origin!r}"
        )
    yaw = data.get("yaw_rad", 0.0)
    if not _is_number(yaw):
        raise ConfigError(f"{where}: [arena] yaw_rad must be a finite number (rad), got {yaw!r}")
    return ArenaFrame(
        rig_unit_in_m=UNITS_IN_M[units],
        rig_up_axis=up_axis,
        origin_in_rig_m=(float(origin[0]), float(origin[1])),
        yaw_of_arena_in_rig_rad=float(yaw),
    )


# --------------------------------------------------------------------------------------
# Projection (pure functions)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlanarPose:
    """A rigid body's planar pose in the arena frame.

    Attributes:
        x_in_arena_m: Position x, metres.
        y_in_arena_m: Position y, metres.
        heading_in_arena_rad: Heading in (-pi, pi], counter-clockwise from the arena x axis.
    """

    x_in_arena_m: float
    y_in_arena_m: float
    heading_in_arena_rad: float


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle_rad, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def heading_from_quaternion(w: float, x: float, y: float, z: float) -> float:
    """Heading about z of a rotation quaternion ``(w, x, y, z)``, in (-pi, pi].

    The direction of the rotated x axis projected on the xy plane, ``atan2(R[1,0],
    R[0,0])`` of the rotation matrix R (the ZYX-Euler yaw). The quaternion need not be
    normalized (both matrix entries scale with its squared norm) and ``q`` and ``-q``
    give the same heading. NaN if the rotated x axis is vertical or q is zero.
    """
    r00 = w * w + x * x - y * y - z * z
    r10 = 2.0 * (x * y + w * z)
    if math.hypot(r00, r10) <= _DEGENERATE_EPS * (w * w + x * x + y * y + z * z):
        return math.nan
    return wrap_angle(math.atan2(r10, r00))


def project_to_arena(
    position_in_rig: Sequence[float],
    rotation_in_rig_wxyz: Sequence[float],
    arena: ArenaFrame,
    heading_offset_rad: float = 0.0,
) -> PlanarPose | None:
    """Project a rig-frame 3-D pose onto the arena floor (see the module doc).

    Args:
        position_in_rig: Body position ``(x, y, z)`` in rig units and rig axes.
        rotation_in_rig_wxyz: Body orientation as a quaternion ``(w, x, y, z)`` rotating
            body axes into rig axes (need not be normalized).
        arena: Rig -> arena transform.
        heading_offset_rad: Robot forward direction relative to the body's x axis.

    Returns:
        The planar pose, or ``None`` when an input is not finite, the quaternion is zero
        or the body's x axis is vertical (no heading).
    """
    px, py, pz = (float(v) for v in position_in_rig)
    w, x, y, z = (float(v) for v in rotation_in_rig_wxyz)
    if not all(map(math.isfinite, (px, py, pz, w, x, y, z))):
        return None
    norm2 = w * w + x * x + y * y + z * z
    if norm2 <= 0.0 or not math.isfinite(norm2):
        return None
    # First column of the rotation matrix: the body x axis in rig axes (times |q|^2).
    fx = w * w + x * x - y * y - z * z
    fy = 2.0 * (x * y + w * z)
    fz = 2.0 * (x * z - w * y)
    if arena.rig_up_axis == "y":  # rig (x, y, z) -> z-up (x, -z, y)
        py, pz = -pz, py
        fy, fz = -fz, fy
    if math.hypot(fx, fy) <= _DEGENERATE_EPS * norm2:
        return None
    scale = arena.rig_unit_in_m
    ox, oy = arena.origin_in_rig_m
    dx, dy = scale * px - ox, scale * py - oy
    yaw = arena.yaw_of_arena_in_rig_rad
    c, s = math.cos(yaw), math.sin(yaw)
    x_arena = c * dx + s * dy
    y_arena = -s * dx + c * dy
    heading = wrap_angle(math.atan2(fy, fx) - yaw + heading_offset_rad)
    if not (math.isfinite(x_arena) and math.isfinite(y_arena)):
        return None
    return PlanarPose(x_arena, y_arena, heading)


# --------------------------------------------------------------------------------------
# Relay
# --------------------------------------------------------------------------------------


class _Quaternion(Protocol):
    @property
    def w(self) -> float: ...
    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def z(self) -> float: ...


class _RigidBody(Protocol):
    @property
    def position(self) -> Sequence[float]: ...
    @property
    def rotation(self) -> _Quaternion: ...


class Rig(Protocol):
    """What the relay needs of a ``motioncapture.MotionCapture`` object."""

    def waitForNextFrame(self) -> None: ...  # noqa: N802 - the binding's name

    @property
    def rigidBodies(self) -> Mapping[str, _RigidBody]: ...  # noqa: N802


@dataclass(slots=True)
class RelayCounters:
    """What the relay has done so far (all counts since start).

    Attributes:
        frames: Frames received from the rig.
        poses_published: Poses put on Zenoh.
        bodies_missing: (frame, configured body) pairs where the body was not in the frame.
        unknown_bodies_ignored: (frame, body) pairs of bodies the file does not map.
        non_finite_dropped: Samples with a non-finite position or quaternion.
        degenerate_dropped: Samples with a zero quaternion or a vertical body x axis.
        publish_errors: Zenoh puts that raised.
        published_by_robot: Poses published per robot id.
        first_frame_monotonic_s: ``time.monotonic()`` of the first frame (None before).
        last_frame_monotonic_s: ``time.monotonic()`` of the latest frame (None before).
    """

    frames: int = 0
    poses_published: int = 0
    bodies_missing: int = 0
    unknown_bodies_ignored: int = 0
    non_finite_dropped: int = 0
    degenerate_dropped: int = 0
    publish_errors: int = 0
    published_by_robot: dict[str, int] = field(default_factory=dict)
    first_frame_monotonic_s: float | None = None
    last_frame_monotonic_s: float | None = None

    @property
    def measured_rate_hz(self) -> float | None:
        """Mean frame rate so far (Hz), or None before the second frame."""
        first, last = self.first_frame_monotonic_s, self.last_frame_monotonic_s
        if first is None or last is None or self.frames < 2 or last <= first:
            return None
        return (self.frames - 1) / (last - first)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready counters, with ``measured_rate_hz``."""
        data = asdict(self)
        data["measured_rate_hz"] = self.measured_rate_hz
        return data

    def describe(self) -> str:
        """One status line for operators."""
        rate = self.measured_rate_hz
        return (
            f"frames {self.frames}"
            + (f" ({rate:.1f} Hz)" if rate is not None else "")
            + f", poses {self.poses_published}, missing {self.bodies_missing}, "
            f"unknown {self.unknown_bodies_ignored}, dropped "
            f"{self.non_finite_dropped + self.degenerate_dropped}"
        )


class MocapRelay:
    """Publishes each frame's mapped rigid bodies as poses on their robots' keys.

    Declares one publisher per configured robot on the given session (never closed
    here: it belongs to the caller); :meth:`close` undeclares them. Not thread-safe:
    call :meth:`publish_frame` from one thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        config: MocapConfig,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.swarm = validate_id("swarm", swarm)
        self.config = config
        self.counters = RelayCounters(published_by_robot={r: 0 for r in config.robot_ids})
        self._clock = clock
        self._bodies = config.by_body_name
        self._unknown_seen: set[str] = set()
        self._missing_streak: dict[str, int] = {}
        self._publishers = {
            body.robot: session.declare_publisher(pose_key(self.swarm, body.robot))
            for body in config.bodies
        }

    def publish_frame(self, bodies: Mapping[str, _RigidBody]) -> int:
        """Publish one rig frame (``rig.rigidBodies`` right after ``waitForNextFrame``).

        Every pose of the frame carries the same stamp: wall-clock time (s) when this
        is called. Returns the number of poses published.
        """
        stamp_s = self._clock()
        now = time.monotonic()
        counters = self.counters
        counters.frames += 1
        if counters.first_frame_monotonic_s is None:
            counters.first_frame_monotonic_s = now
        counters.last_frame_monotonic_s = now
        for name in bodies:
            if name not in self._bodies:
                counters.unknown_bodies_ignored += 1
                if name not in self._unknown_seen and len(self._unknown_seen) < 1000:
                    self._unknown_seen.add(name)
                    log.info("ignoring rigid body %r: not in the bodies file", name)
        published = 0
        for name, mapping in self._bodies.items():
            body = bodies.get(name)
            if body is None:
                counters.bodies_missing += 1
                streak = self._missing_streak.get(name, 0) + 1
                self._missing_streak[name] = streak
                if streak == 1:
                    log.warning("rigid body %r (robot %s) not in the frame", name, mapping.robot)
                continue
            if self._missing_streak.pop(name, 0):
                log.info("rigid body %r (robot %s) is back", name, mapping.robot)
            pose = self._project(body, mapping)
            if pose is None:
                continue
            message = Pose(
                robot=mapping.robot,
                stamp_s=stamp_s,
                frame=self.config.frame,
                x_m=pose.x_in_arena_m,
                y_m=pose.y_in_arena_m,
                theta_rad=pose.heading_in_arena_rad,
                source="mocap",
                tick=None,
            )
            try:
                self._publishers[mapping.robot].put(message.encode())
            except Exception as error:  # a closed session or a transport error
                counters.publish_errors += 1
                log.debug("cannot publish the pose of %s: %s", mapping.robot, error)
                continue
            counters.poses_published += 1
            counters.published_by_robot[mapping.robot] += 1
            published += 1
        return published

    def _project(self, body: _RigidBody, mapping: BodyMapping) -> PlanarPose | None:
        try:
            position = [float(v) for v in body.position]
            q = body.rotation
            rotation = (float(q.w), float(q.x), float(q.y), float(q.z))
        except (TypeError, ValueError):
            self.counters.non_finite_dropped += 1
            return None
        if len(position) != 3 or not all(map(math.isfinite, (*position, *rotation))):
            self.counters.non_finite_dropped += 1
            return None
        pose = project_to_arena(position, rotation, self.config.arena, mapping.heading_offset_rad)
        if pose is None:
            self.counters.degenerate_dropped += 1
        return pose

    def close(self) -> None:
        """Undeclare the publishers (idempotent)."""
        publishers, self._publishers = self._publishers, {}
        for publisher in publishers.values():
            try:
                publisher.undeclare()
            except Exception:  # the session may already be closed
                log.debug("publisher undeclare failed", exc_info=True)

    def __enter__(self) -> MocapRelay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def relay_frames(
    rig: Rig,
    relay: MocapRelay,
    stop: threading.Event,
    max_frames: int | None = None,
    on_frame: Callable[[RelayCounters], None] | None = None,
) -> RelayCounters:
    """Wait for rig frames and publish them until ``stop`` is set (or ``max_frames``).

    ``rig.waitForNextFrame()`` blocks (the binding releases the GIL) until the rig sends
    a frame, so ``stop`` is seen at the next frame.
    """
    while not stop.is_set():
        if max_frames is not None and relay.counters.frames >= max_frames:
            break
        rig.waitForNextFrame()
        if stop.is_set():
            break
        relay.publish_frame(rig.rigidBodies)
        if on_frame is not None:
            on_frame(relay.counters)
    return relay.counters


# --------------------------------------------------------------------------------------
# Connecting to a rig
# --------------------------------------------------------------------------------------


def _check_mock_options(options: Mapping[str, str]) -> None:
    """The mock backend parses its options with sscanf and stops silently at the first
    malformed entry; catch that here with a clear message instead."""
    bodies = options.get("rigid_bodies", "")
    for entry in filter(None, bodies.split(";")):
        match = _MOCK_BODY.fullmatch(entry)
        numbers = match.group(2).split(",") if match else []
        ok = len(numbers) == 7
        if ok:
            try:
                ok = all(math.isfinite(float(n)) for n in numbers)
            except ValueError:
                ok = False
        if not ok:
            raise ConfigError(
                f"mock rigid_bodies entry {entry[:120]!r} must be "
                "NAME(x,y,z,qw,qx,qy,qz) with finite numbers; entries separated by ';'"
            )
    rate = options.get("frequency", "100")
    try:
        rate_hz = int(rate)
    except ValueError:
        rate_hz = 0
    if not 1 <= rate_hz <= _MOCK_MAX_RATE_HZ:
        raise ConfigError(
            f"mock frequency must be an integer in [1, {_MOCK_MAX_RATE_HZ}] (Hz), got {rate!r}"
        )


def connect_rig(system: str, host: str | None, options: Mapping[str, str] | None = None) -> Rig:
    """Connect to a motion-capture system with ``motioncapture.connect``.

    Args:
        system: Backend name (``mock``, ``vicon``, ``optitrack``, ``qualisys``, ``vrpn``).
        host: The rig's host name or address (the backend's ``hostname`` option).
        options: Further backend options, strings (e.g. ``port``, ``interface_ip``; for
            ``mock``: ``rigid_bodies`` = ``"name(x,y,z,qw,qx,qy,qz);..."`` and
            ``frequency`` in Hz).

    Blocks while the backend connects (some backends retry until the rig answers).

    Raises:
        MocapUnavailableError: ``motioncapture`` is not installed.
        ConfigError: unknown backend, or options the backend rejects.
    """
    try:
        import motioncapture
    except ImportError as error:
        raise MocapUnavailableError(
            "mocap",
            f"the motion-capture relay needs the motioncapture package: {INSTALL_HINT} ({error})",
        ) from None
    cfg = {str(k): str(v) for k, v in (options or {}).items()}
    if host is not None:
        cfg["hostname"] = host
    if system == "mock":
        _check_mock_options(cfg)
    try:
        rig: Rig = motioncapture.connect(system, cfg)
    except RuntimeError as error:
        if "Unknown motion capture type" in str(error):
            raise ConfigError(
                f"unknown motion-capture system {system!r} (the PyPI build of "
                f"motioncapture knows {', '.join(KNOWN_SYSTEMS)})"
            ) from None
        raise ConfigError(f"cannot connect to the {system} rig at {host}: {error}") from None
    except ValueError as error:  # std::stoi on a non-numeric option
        raise ConfigError(f"{system}: an option is not a valid number ({error})") from None
    return rig


# --------------------------------------------------------------------------------------
# CLI wiring
# --------------------------------------------------------------------------------------


def _rig_option(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


MOCAP_DESCRIPTION = """\
Relay a motion-capture rig to the swarm: every rig frame, each rigid body named in the
bodies file is projected to a planar pose and published as a Pose (source "mocap") on
cbfswarm/<swarm>/<robot>/pose, so poses arrive at the rig's rate. SIGINT/SIGTERM stop it.

Units and frames: the rig frame is the mocap system's world frame (libmotioncapture
reports metres; set [arena] units = "mm" or "cm" if yours streams those). The arena frame
is the swarm's frame (goals, safety distance): z up, x and y on the floor. The bodies file
gives the rig's up axis (up_axis = "z", or "y" for Y-up rigs such as OptiTrack's default),
the arena origin in the rig floor plane (origin_m = [x, y], metres) and the angle of the
arena x axis counter-clockwise from the rig x axis (yaw_rad, radians). Published x_m, y_m
are metres in the arena frame; theta_rad is the heading of the body's x axis on the floor,
counter-clockwise from the arena x axis, plus the body's heading_offset_rad.

Bodies file (TOML):
  frame = "world"
  [arena]
  units = "m"
  up_axis = "z"
  origin_m = [0.0, 0.0]
  yaw_rad = 0.0
  [[body]]
  name = "duckie01"
  robot = "db1"
  heading_offset_rad = 0.0
"""


def add_mocap_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``cbfswarm mocap`` (the Zenoh flags are the caller's)."""
    group = parser.add_argument_group("motion capture")
    group.add_argument(
        "--system",
        required=True,
        metavar="SYSTEM",
        help=f"motioncapture backend: {', '.join(KNOWN_SYSTEMS)} (mock: a simulated rig "
        "with fixed bodies, see --rig-option)",
    )
    group.add_argument(
        "--host",
        default=None,
        help="the rig's host name or IP address (required except for mock)",
    )
    group.add_argument(
        "--bodies",
        type=Path,
        required=True,
        metavar="FILE",
        help="TOML bodies file: [[body]] name -> robot, and the [arena] frame transform",
    )
    group.add_argument("--swarm", default="swarm", help="swarm id [default: swarm]")
    group.add_argument(
        "--rig-option",
        type=_rig_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="backend option passed to motioncapture.connect (repeatable), e.g. port=22222 "
        "(qualisys), interface_ip=192.0.2.5 (optitrack); mock: "
        "rigid_bodies='db1(x,y,z,qw,qx,qy,qz);db2(...)' (positions in rig units, "
        "quaternion w first) and frequency=HZ (integer, default 100)",
    )
    group.add_argument(
        "--max-frames",
        type=_positive_int,
        default=None,
        help="stop after this many rig frames [default: run until SIGINT/SIGTERM]",
    )
    group.add_argument(
        "--stats-period",
        type=_non_negative_float,
        default=5.0,
        metavar="SECONDS",
        help="print the counters to stderr this often, 0 = never [default: 5]",
    )
    group.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the final counters (JSON) here on exit",
    )
    group.add_argument("--quiet", action="store_true", help="no periodic or final counters")


def run_mocap(args: argparse.Namespace, session: zenoh.Session) -> int:
    """Run the relay for the CLI until SIGINT/SIGTERM, ``--max-frames`` or a rig error.

    The rig is read on a worker thread (its calls block in C++); the main thread
    handles signals, so a stop is honoured even while the rig is silent or connecting.

    Returns:
        0 on a clean stop, 1 if the rig failed while running.

    Raises:
        ConfigError: bad bodies file, bad options, unknown system.
        MocapUnavailableError: ``motioncapture`` is not installed.
        InvalidParameterError: bad swarm id.
    """
    config = load_mocap_config(args.bodies)
    validate_id("swarm", args.swarm)
    if args.system != "mock" and not args.host:
        raise ConfigError(f"--host is required for --system {args.system}")
    options = dict(args.rig_option)
    if args.system == "mock":
        _check_mock_options(options)  # before the session and the thread: a plain error
    quiet = bool(args.quiet)
    stop = threading.Event()
    failure: list[BaseException] = []
    last_stats = [time.monotonic()]

    def on_frame(counters: RelayCounters) -> None:
        if quiet or args.stats_period <= 0:
            return
        now = time.monotonic()
        if now - last_stats[0] >= args.stats_period:
            last_stats[0] = now
            print(f"mocap: {counters.describe()}", file=sys.stderr, flush=True)

    with MocapRelay(session, args.swarm, config) as relay:

        def work() -> None:
            try:
                if not quiet:
                    where = f" at {args.host}" if args.host else ""
                    print(f"mocap: connecting to {args.system}{where}", file=sys.stderr, flush=True)
                rig = connect_rig(args.system, args.host, options)
                if stop.is_set():
                    return
                if not quiet:
                    robots = ", ".join(f"{b.body_name}->{b.robot}" for b in config.bodies)
                    print(
                        f"mocap: relaying {robots} to swarm {args.swarm}",
                        file=sys.stderr,
                        flush=True,
                    )
                relay_frames(rig, relay, stop, args.max_frames, on_frame)
            except BaseException as error:  # re-raised on the main thread
                failure.append(error)
            finally:
                stop.set()

        worker = threading.Thread(target=work, name="mocap-rig", daemon=True)
        with _stop_on_signals(stop):
            worker.start()
            while not stop.wait(0.2):
                pass
        # A rig that stopped streaming keeps the worker in waitForNextFrame: give it a
        # frame period or two, then leave it (a daemon thread) and exit anyway.
        worker.join(2.0)
        if worker.is_alive():
            log.warning("the rig did not return a frame within 2 s of the stop; exiting anyway")
        counters = relay.counters
    if args.report is not None:
        args.report.write_text(json.dumps(counters.to_dict(), indent=2) + "\n", encoding="utf-8")
    if not quiet:
        print(f"mocap: stopped; {counters.describe()}", file=sys.stderr, flush=True)
    if failure:
        error = failure[0]
        if isinstance(error, CbfSwarmError):
            raise error
        print(f"mocap: the rig failed: {type(error).__name__}: {error}", file=sys.stderr)
        return 1
    return 0


class _stop_on_signals:  # noqa: N801 - used like a function
    """Context manager: SIGINT/SIGTERM set ``stop`` (previous handlers restored)."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.previous: dict[int, Any] = {}

    def __enter__(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def handler(signum: int, frame: FrameType | None) -> None:
            self.stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            self.previous[sig] = signal.signal(sig, handler)

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self.previous.items():
            signal.signal(sig, previous)
