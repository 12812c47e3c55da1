"""The bodies file of the mocap relay: which rigid body is which robot, and how the rig's
frame maps to the arena frame (see :mod:`cbfswarm.coordinator.mocap`)."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from cbfswarm import _validation
from cbfswarm.errors import ConfigError
from cbfswarm.wire import config_robot_id

__all__ = [
    "DEFAULT_FRAME",
    "UNITS_IN_M",
    "ArenaFrame",
    "BodyMapping",
    "MocapConfig",
    "load_mocap_config",
    "parse_mocap_config",
]

DEFAULT_FRAME = "world"
"""``Pose.frame`` published by default: the frame the agents' goals are given in."""

UNITS_IN_M: Mapping[str, float] = MappingProxyType({"m": 1.0, "cm": 0.01, "mm": 0.001})
"""Size in metres of each accepted rig position unit."""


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
