"""Waypoint files: where each robot of a live swarm goes, in order (TOML)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from cbfswarm import _validation
from cbfswarm.errors import ConfigError
from cbfswarm.wire import config_robot_id

__all__ = ["Point", "Waypoints", "finite_number", "load_waypoints"]

Point = tuple[float, float]
"""A position (x, y) in the world frame, m."""


@dataclass(frozen=True)
class Waypoints:
    """A waypoint file.

    Attributes:
        plan: Waypoints of each robot, in file order.
        tolerance_m: The file's ``tolerance`` (m), or ``None`` if it has none.
    """

    plan: dict[str, list[Point]]
    tolerance_m: float | None = None


def finite_number(value: object) -> bool:
    """Whether ``value`` is a finite int or float (not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def load_waypoints(path: str | Path) -> Waypoints:
    """Load a waypoint file (TOML).

    Format::

        tolerance = 0.05           # m, optional
        [[robot]]
        id = "db1"
        waypoints = [[0.5, 0.0], [1.0, 0.5]]   # m, visited in order

    Raises:
        ConfigError: missing file, invalid TOML, unknown keys, no robots, a bad or
            duplicate id, an empty waypoint list, a waypoint that is not ``[x, y]`` of
            finite numbers, or a tolerance that is not a number > 0.
    """
    path = Path(path)
    data = _validation.load_toml(path, "waypoint file")
    unknown = set(data) - {"robot", "tolerance", "name"}
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)} (known: robot, tolerance)")
    tolerance = data.get("tolerance")
    if tolerance is not None and (not finite_number(tolerance) or tolerance <= 0):
        raise ConfigError(f"{path}: tolerance must be a number > 0 (m), got {tolerance!r}")
    robots = data.get("robot")
    if not isinstance(robots, list) or not robots:
        raise ConfigError(f"{path}: needs at least one [[robot]] table with id and waypoints")
    plan: dict[str, list[Point]] = {}
    for index, robot in enumerate(robots):
        where = f"{path}: robot #{index}"
        if not isinstance(robot, dict):
            raise ConfigError(f"{where}: must be a table")
        unknown = set(robot) - {"id", "waypoints"}
        if unknown:
            raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (known: id, waypoints)")
        robot_id = config_robot_id(robot.get("id"), where, "id")
        if robot_id in plan:
            raise ConfigError(f"{where}: duplicate id {robot_id!r}")
        where = f"{path}: robot {robot_id!r}"
        waypoints = robot.get("waypoints")
        if not isinstance(waypoints, list) or not waypoints:
            raise ConfigError(f"{where}: waypoints must be a non-empty list of [x, y]")
        points: list[Point] = []
        for number, point in enumerate(waypoints):
            if not (isinstance(point, list) and len(point) == 2 and all(map(finite_number, point))):
                raise ConfigError(
                    f"{where}: waypoint #{number} must be [x, y] in metres, got {point!r}"
                )
            points.append((float(point[0]), float(point[1])))
        plan[robot_id] = points
    return Waypoints(plan, None if tolerance is None else float(tolerance))
