"""Scenarios: where robots start and where they are sent.

All builders are deterministic for a given seed. Positions are in the world ("arena")
frame in metres, headings in radians (counter-clockwise from +x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation
from cbfswarm.errors import ConfigError, InvalidParameterError

__all__ = [
    "SCENARIOS",
    "Scenario",
    "build_scenario",
    "circle_swap",
    "crossing_groups",
    "head_on",
    "load_scenario_file",
    "random_swaps",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Scenario:
    """Start poses and goals of N robots.

    Attributes:
        name: Short description (used in reports).
        start_positions: (N, 2) start positions in the world frame (m).
        start_headings: (N,) start headings (rad).
        goals: (N, 2) goal positions in the world frame (m).
        robot_ids: N robot names (``r0``, ``r1``, ... by default).
        options: Scenario-specific settings from a TOML file (filter, gamma, ...).
    """

    name: str
    start_positions: FloatArray
    start_headings: FloatArray
    goals: FloatArray
    robot_ids: tuple[str, ...]
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        count = len(self.robot_ids)
        if count == 0:
            raise ConfigError("a scenario needs at least one robot")
        _validation.finite_array("start_positions", self.start_positions, (count, 2))
        _validation.finite_array("start_headings", self.start_headings, (count,))
        _validation.finite_array("goals", self.goals, (count, 2))
        if len(set(self.robot_ids)) != count:
            raise ConfigError(f"robot ids must be unique, got {self.robot_ids}")

    @property
    def count(self) -> int:
        """Number of robots."""
        return len(self.robot_ids)

    def min_start_distance_m(self) -> float:
        """Smallest centre-to-centre distance between two robots at the start (m)."""
        if self.count < 2:
            return math.inf
        first, second = np.triu_indices(self.count, k=1)
        gaps = self.start_positions[first] - self.start_positions[second]
        return float(np.sqrt(np.einsum("pk,pk->p", gaps, gaps)).min())


def _ids(count: int) -> tuple[str, ...]:
    return tuple(f"r{i}" for i in range(count))


def _facing(positions: FloatArray, goals: FloatArray) -> FloatArray:
    gap = goals - positions
    return np.arctan2(gap[:, 1], gap[:, 0])


def circle_swap(
    count: int, radius_m: float = 1.0, noise_m: float = 0.001, seed: int = 0
) -> Scenario:
    """The seed's experiment: N robots equally spaced on a circle, each sent to the
    antipodal point. ``noise_m`` is the std of a Gaussian start perturbation (0 keeps
    perfect symmetry); goals are the exact antipodes of the unperturbed starts."""
    count = _count(count)
    radius_m = _validation.positive("radius_m", radius_m)
    noise_m = _validation.non_negative("noise_m", noise_m)
    angles = 2.0 * np.pi * np.arange(count) / count
    ring = radius_m * np.column_stack([np.cos(angles), np.sin(angles)])
    rng = np.random.default_rng(seed)
    starts = ring + (rng.normal(scale=noise_m, size=ring.shape) if noise_m > 0 else 0.0)
    goals = -ring
    return Scenario(f"circle{count}", starts, _facing(starts, goals), goals, _ids(count))


def random_swaps(
    count: int, arena_m: float = 2.0, min_spacing_m: float = 0.4, seed: int = 0
) -> Scenario:
    """Robots at random spots in a square arena of side ``arena_m``, swapped in random
    pairs (an odd robot out is sent to a random free spot)."""
    count = _count(count)
    arena_m = _validation.positive("arena_m", arena_m)
    min_spacing_m = _validation.positive("min_spacing_m", min_spacing_m)
    rng = np.random.default_rng(seed)
    spots = _spread_points(rng, count + 1, arena_m, min_spacing_m)
    starts = spots[:count]
    order = rng.permutation(count)
    goals = starts.copy()
    for a, b in zip(order[0::2], order[1::2], strict=False):
        goals[a], goals[b] = starts[b], starts[a]
    if count % 2:
        goals[order[-1]] = spots[count]
    return Scenario(f"swaps{count}", starts, _facing(starts, goals), goals, _ids(count))


def crossing_groups(
    count: int, spacing_m: float = 0.35, distance_m: float = 1.5, seed: int = 0
) -> Scenario:
    """Two groups crossing at right angles: one column from the west heading east, one
    row from the south heading north, both through the origin."""
    count = _count(count, minimum=2)
    spacing_m = _validation.positive("spacing_m", spacing_m)
    distance_m = _validation.positive("distance_m", distance_m)
    west = count // 2
    south = count - west
    offsets_w = (np.arange(west) - (west - 1) / 2.0) * spacing_m
    offsets_s = (np.arange(south) - (south - 1) / 2.0) * spacing_m
    starts = np.concatenate(
        [
            np.column_stack([np.full(west, -distance_m), offsets_w]),
            np.column_stack([offsets_s, np.full(south, -distance_m)]),
        ]
    )
    goals = np.concatenate(
        [
            np.column_stack([np.full(west, distance_m), offsets_w]),
            np.column_stack([offsets_s, np.full(south, distance_m)]),
        ]
    )
    # A tiny seeded jitter keeps the run reproducible but not artificially symmetric.
    rng = np.random.default_rng(seed)
    starts = starts + rng.normal(scale=1e-3, size=starts.shape)
    return Scenario(f"crossing{count}", starts, _facing(starts, goals), goals, _ids(count))


def head_on(distance_m: float = 1.0, offset_m: float = 0.0) -> Scenario:
    """Two robots facing each other on the x axis, each sent to the other's start.
    With ``offset_m = 0`` the problem is exactly symmetric (the seed's trap)."""
    half = _validation.positive("distance_m", distance_m) / 2.0
    starts = np.array([[-half, 0.0], [half, offset_m]])
    goals = np.array([[half, 0.0], [-half, offset_m]])
    return Scenario("head_on", starts, np.array([0.0, math.pi]), goals, _ids(2))


SCENARIOS = ("circle", "swaps", "crossing", "head_on")


def build_scenario(
    name: str, count: int, seed: int = 0, noise_m: float = 0.001, radius_m: float = 1.0
) -> Scenario:
    """Build a named scenario (one of :data:`SCENARIOS`)."""
    if name == "circle":
        return circle_swap(count, radius_m=radius_m, noise_m=noise_m, seed=seed)
    if name == "swaps":
        return random_swaps(count, seed=seed, arena_m=max(2.0, 0.5 * math.sqrt(count)))
    if name == "crossing":
        return crossing_groups(count, seed=seed)
    if name == "head_on":
        return head_on(distance_m=2.0 * radius_m, offset_m=noise_m)
    raise InvalidParameterError("scenario", name, f"must be one of {SCENARIOS}")


def load_scenario_file(path: str | Path) -> Scenario:
    """Load a scenario from TOML.

    Format::

        name = "my-run"            # optional
        [options]                  # optional: any `cbfswarm sim` option, e.g.
        gamma = 0.9
        filter = "central"
        [[robot]]
        id = "db1"                 # optional, default r<index>
        start = [0.0, 0.0]         # m
        heading = 0.0              # rad, optional (default: facing the goal)
        goal = [1.0, 0.0]          # m

    Raises:
        ConfigError: the file is missing, not TOML, or a robot entry is malformed.
    """
    path = Path(path)
    data = _validation.load_toml(path, "scenario file")
    robots = data.get("robot")
    if not isinstance(robots, list) or not robots:
        raise ConfigError(f"{path}: needs at least one [[robot]] table with start and goal")
    starts, goals, headings, ids = [], [], [], []
    for index, robot in enumerate(robots):
        where = f"{path}: robot #{index}"
        if not isinstance(robot, dict):
            raise ConfigError(f"{where}: must be a table")
        unknown = set(robot) - {"id", "start", "goal", "heading"}
        if unknown:
            raise ConfigError(f"{where}: unknown keys {sorted(unknown)}")
        starts.append(_point(robot.get("start"), f"{where}.start"))
        goals.append(_point(robot.get("goal"), f"{where}.goal"))
        heading = robot.get("heading")
        if heading is not None and (
            not isinstance(heading, int | float) or not math.isfinite(heading)
        ):
            raise ConfigError(f"{where}.heading: must be a finite number (rad)")
        headings.append(heading)
        ids.append(str(robot.get("id", f"r{index}")))
    starts_a, goals_a = np.array(starts), np.array(goals)
    facing = _facing(starts_a, goals_a)
    heading_a = np.array([facing[i] if h is None else float(h) for i, h in enumerate(headings)])
    options = data.get("options", {})
    if not isinstance(options, dict):
        raise ConfigError(f"{path}: [options] must be a table")
    return Scenario(
        str(data.get("name", path.stem)), starts_a, heading_a, goals_a, tuple(ids), dict(options)
    )


def _point(value: object, where: str) -> list[float]:
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        )
    ):
        raise ConfigError(f"{where}: must be [x, y] in metres, got {value!r}")
    return [float(value[0]), float(value[1])]


def _count(count: int, minimum: int = 1) -> int:
    if not isinstance(count, int | np.integer) or isinstance(count, bool) or count < minimum:
        raise InvalidParameterError("agents", count, f"must be an integer >= {minimum}")
    return int(count)


def _spread_points(
    rng: np.random.Generator, count: int, arena_m: float, spacing_m: float
) -> FloatArray:
    """Rejection-sample ``count`` points in the arena at least ``spacing_m`` apart."""
    points: list[FloatArray] = []
    for _ in range(200 * count + 1000):
        candidate = rng.uniform(-arena_m / 2.0, arena_m / 2.0, size=2)
        if all(np.linalg.norm(candidate - p) >= spacing_m for p in points):
            points.append(candidate)
            if len(points) == count:
                return np.array(points)
    raise InvalidParameterError(
        "agents", count, f"cannot place that many robots {spacing_m} m apart in a {arena_m} m arena"
    )
