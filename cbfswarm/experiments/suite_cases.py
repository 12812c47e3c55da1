"""The cases of ``cbfswarm suite`` (:mod:`cbfswarm.experiments.suite`): the default mix,
the named extra cases, and the case record that rebuilds any of them.

Case ``i`` of a suite with seed ``s`` is drawn from its own generator
``numpy.random.default_rng([s, i])``, so the first 20 cases of a 200-case suite are
exactly a 20-case suite. The mix:

- ``random`` (40 %): N = 2..24 robots with random starts and random goals in a square
  arena whose size follows a random density (share of the arena covered by safety
  discs, 0.04..0.22); starts pairwise at least ``SPACING_FACTOR * Ds`` apart, goals
  pairwise ``GOAL_SPACING_FACTOR * Ds`` (``--goal-spacing``; see that constant for why);
- ``circle`` (25 %): the seed's circle swap, N = 2..24, radius leaving at least
  ``1.25 Ds`` between neighbours, start noise 0 (exact symmetry), 1 mm or 1 cm;
- ``head_on`` (10 %): two robots on a line through the origin in a random direction,
  0.6..3 m apart, swapping; lateral offset 0 (exactly symmetric, the seed's trap), 1 mm
  or 1 cm;
- ``antipodal`` (15 %): N = 3..16 robots at random angles on a circle, each sent to the
  exact antipode of its start (point-symmetric goals; optional start noise);
- ``crossing`` (10 %): two groups crossing at right angles (N = 4..16).

Every even-numbered case is a unicycle (Duckiebot) case, so there are at least as many
unicycle as single-integrator cases: its mapper is Algorithm 1 or near-identity, its
gain gamma one of :data:`UNICYCLE_GAMMAS` (up to 3 1/s) and its step dt one of
:data:`UNICYCLE_STEPS_S` (up to 0.05 s), each drawn uniformly; single-integrator cases
keep gamma = 1 1/s and dt = 0.033 s. Each case's step budget is ``SLACK_S`` plus
``BUDGET_FACTOR`` times its longest straight-line trip at full speed.
Named extra cases (not part of the randomized count, reported apart) add the dense
circle of 64 robots on a 2 m radius and the exactly symmetric head-on pair and circle
swaps.

``--mix hard`` draws issue 13's harder families instead (grid permutations at pitches
down to 1.3 Ds, random goals 1.6 Ds apart, circle swaps, grid-to-circle formation changes;
N up to 48, gamma 0.1-3 1/s, dt 0.01-0.05 s; see :mod:`.suite_families`), as
:func:`draw_hard_case`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation
from cbfswarm.config import MAPPERS
from cbfswarm.errors import InvalidParameterError
from cbfswarm.experiments import suite_families as hard
from cbfswarm.sim.runner import SimConfig
from cbfswarm.sim.scenarios import Scenario, circle_swap, crossing_groups, head_on

__all__ = [
    "ALL_KINDS",
    "BUDGET_FACTOR",
    "DEFAULT_COUNT",
    "DYNAMICS_CHOICES",
    "GOAL_SPACING_FACTOR",
    "KINDS",
    "MAX_AGENTS",
    "MIXES",
    "SAFETY_DISTANCE_M",
    "SPEED_MPS",
    "UNICYCLE_GAMMAS",
    "UNICYCLE_STEPS_S",
    "SuiteCase",
    "draw_case",
    "draw_hard_case",
    "draw_suite",
    "named_cases",
    "random_start_goal",
    "with_dynamics",
]

FloatArray = NDArray[np.float64]
Kind = Literal[
    "random",
    "circle",
    "head_on",
    "antipodal",
    "crossing",
    "grid_perm",
    "grid_circle",
    "parked_perm",
]
Dynamics = Literal["single", "unicycle"]
Mix = Literal["default", "hard"]
DynamicsChoice = Literal["single", "unicycle", "both"]

KINDS: tuple[Kind, ...] = ("random", "circle", "head_on", "antipodal", "crossing")
"""Kinds of the default mix."""
ALL_KINDS: tuple[Kind, ...] = (*KINDS, "grid_perm", "grid_circle", "parked_perm")
MIXES: tuple[Mix, ...] = ("default", "hard")
DYNAMICS_CHOICES: tuple[DynamicsChoice, ...] = ("single", "unicycle", "both")
MAPPER_SHORT = {"algorithm1": "a1", "near_identity": "ni"}
"""Suffix of a hard case's unicycle twin, by mapper."""
KIND_WEIGHTS = (0.40, 0.25, 0.10, 0.15, 0.10)
SAFETY_DISTANCE_M = 0.17
"""Ds of every suite run (the default of :class:`~cbfswarm.sim.runner.SimConfig`)."""
SPACING_FACTOR = 1.05
"""Starts (and circle or antipodal goals) are drawn at least this many times Ds apart."""
GOAL_SPACING_FACTOR = 2.2
"""``random`` goals are drawn at least this many times Ds apart by default. Robots that
have arrived stay put, and two parked robots closer than 2 Ds form a wall nobody can
pass between; goals packed tighter can wall a goal in (a trap the deadlock rule, which
only steers robots that are still travelling, does not undo). ``--goal-spacing 1.05``
measures that harder variant."""
GOAL_COVERAGE = 0.35
"""The ``random`` arena is at least large enough for discs of diameter goal spacing
around the goals to cover this share of it (so that rejection sampling succeeds)."""
SPEED_MPS = 0.2
SLACK_S = 30.0
BUDGET_FACTOR = 8.0
"""Step budget of a case: ``SLACK_S`` plus ``BUDGET_FACTOR`` times the longest
straight-line trip at full speed, times ``max(1, 1 / gamma)`` (a pair may close in on
each other only as fast as ``gamma h`` allows, so a crowd passes more slowly at a low
gain), in steps of dt."""
MAX_AGENTS = 24
DEFAULT_COUNT = 200
UNICYCLE_GAMMAS = (0.5, 1.0, 2.0, 3.0)
"""CBF gains of the unicycle cases (1/s)."""
UNICYCLE_STEPS_S = (0.01, 0.02, 0.033, 0.05)
"""Control steps of the unicycle cases (s): gamma * dt stays <= 0.15."""
DEFAULT_STEP_S = 0.033


@dataclass(frozen=True)
class SuiteCase:
    """One scenario of the suite: everything needed to rebuild and run it.

    Attributes:
        name: Unique name, e.g. ``017-circle12``.
        kind: One of :data:`KINDS`.
        agents: N.
        seed: Seed of the scenario's own randomness (starts, goals, noise).
        dynamics: ``single`` or ``unicycle``.
        mapper: Unicycles: ``algorithm1`` or ``near_identity``.
        gamma_per_s: CBF gain of the case (1/s); ``None``: SimConfig's default.
        dt_s: Control step of the case (s); ``None``: SimConfig's default.
        max_steps: Step limit; the case finished if every robot arrived before it.
        arena_m: ``random``: side of the square arena (m).
        radius_m: ``circle``/``antipodal``: circle radius; ``head_on``: half the
            distance between the robots (m).
        noise_m: ``circle``/``antipodal``: std of the start noise; ``head_on``: lateral
            offset of the second robot (m). 0 keeps exact symmetry.
        angle_rad: ``head_on``: direction of the line (rad); ``crossing``: unused.
        spacing_m: ``crossing``: spacing within a group; ``random``: spacing of the
            goals (m).
        distance_m: ``crossing``: distance of each group from the origin (m).
        named: A named extra case, reported apart from the randomized ones.
        pitch_m: ``grid_perm``/``grid_circle``/``parked_perm``: grid pitch (m).
    """

    name: str
    kind: Kind
    agents: int
    seed: int
    dynamics: Dynamics = "single"
    mapper: str = "algorithm1"
    gamma_per_s: float | None = None
    dt_s: float | None = None
    max_steps: int = 3000
    arena_m: float = 0.0
    radius_m: float = 0.0
    noise_m: float = 0.0
    angle_rad: float = 0.0
    spacing_m: float = 0.0
    distance_m: float = 0.0
    named: bool = False
    pitch_m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ALL_KINDS:
            raise InvalidParameterError("kind", self.kind, f"must be one of {ALL_KINDS}")
        if self.dynamics not in ("single", "unicycle"):
            raise InvalidParameterError("dynamics", self.dynamics, "must be single or unicycle")
        if self.mapper not in MAPPERS:
            raise InvalidParameterError("mapper", self.mapper, f"must be one of {MAPPERS}")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise InvalidParameterError("max_steps", self.max_steps, "must be an integer >= 1")
        _validation.non_negative("noise_m", self.noise_m)

    def build(self) -> Scenario:
        """The case's scenario (deterministic)."""
        rng = np.random.default_rng(self.seed)
        if self.kind == "random":
            starts, goals = random_start_goal(
                rng, self.agents, self.arena_m, SPACING_FACTOR * SAFETY_DISTANCE_M, self.spacing_m
            )
            scenario = _scenario(self.name, starts, goals)
        elif self.kind == "circle":
            scenario = circle_swap(self.agents, self.radius_m, self.noise_m, seed=self.seed)
        elif self.kind == "head_on":
            line = head_on(2.0 * self.radius_m, self.noise_m)
            cos, sin = math.cos(self.angle_rad), math.sin(self.angle_rad)
            turn = np.array([[cos, sin], [-sin, cos]])
            scenario = _scenario(self.name, line.start_positions @ turn, line.goals @ turn)
        elif self.kind == "grid_perm":
            starts, goals = hard.grid_permutation_points(rng, self.agents, self.pitch_m)
            scenario = _scenario(self.name, starts, goals)
        elif self.kind == "parked_perm":
            starts, goals = hard.parked_permutation_points(rng, self.agents, self.pitch_m)
            scenario = _scenario(self.name, starts, goals)
        elif self.kind == "grid_circle":
            starts, goals = hard.grid_circle_points(
                rng, self.agents, self.pitch_m, SAFETY_DISTANCE_M
            )
            scenario = _scenario(self.name, starts, goals)
        elif self.kind == "antipodal":
            starts = _antipodal_starts(rng, self.agents, self.radius_m)
            goals = -starts  # exact antipodes (negation is exact in floating point)
            if self.noise_m > 0:
                starts = starts + rng.normal(scale=self.noise_m, size=starts.shape)
            scenario = _scenario(self.name, starts, goals)
        else:
            scenario = crossing_groups(self.agents, self.spacing_m, self.distance_m, self.seed)
        return Scenario(
            self.name,
            scenario.start_positions,
            scenario.start_headings,
            scenario.goals,
            scenario.robot_ids,
        )

    def config(
        self,
        filter_name: str = "local",
        deadlock: str = "right_hand",
        responsibility: str = "adaptive",
        speed_limit: str = "box",
        certificate: str = "turn",
    ) -> SimConfig:
        """The simulator settings of the case (defaults apart from these)."""
        defaults = SimConfig()
        return SimConfig(
            filter=filter_name,  # type: ignore[arg-type]
            responsibility=responsibility,  # type: ignore[arg-type]
            speed_limit=speed_limit,  # type: ignore[arg-type]
            gamma_per_s=defaults.gamma_per_s if self.gamma_per_s is None else self.gamma_per_s,
            dt_s=defaults.dt_s if self.dt_s is None else self.dt_s,
            dynamics=self.dynamics,
            mapper=self.mapper,  # type: ignore[arg-type]
            max_steps=self.max_steps,
            deadlock=deadlock,  # type: ignore[arg-type]
            certificate=certificate,  # type: ignore[arg-type]
        )


def random_start_goal(
    rng: np.random.Generator,
    count: int,
    arena_m: float,
    spacing_m: float,
    goal_spacing_m: float | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Random starts and independent random goals in a square arena of side ``arena_m``
    centred on the origin: starts pairwise ``spacing_m`` apart, goals pairwise
    ``goal_spacing_m`` apart (default ``spacing_m``) (m).

    Raises:
        InvalidParameterError: the robots do not fit at that spacing.
    """
    arena_m = _validation.positive("arena_m", arena_m)
    spacing_m = _validation.positive("spacing_m", spacing_m)
    goal_spacing = spacing_m if goal_spacing_m is None else goal_spacing_m
    goal_spacing = _validation.positive("goal_spacing_m", goal_spacing)
    return (
        _spread(rng, count, arena_m, spacing_m),
        _spread(rng, count, arena_m, goal_spacing),
    )


def _spread(rng: np.random.Generator, count: int, arena_m: float, spacing_m: float) -> FloatArray:
    points = np.empty((0, 2))
    for _ in range(500 * count + 1000):
        candidate = rng.uniform(-arena_m / 2.0, arena_m / 2.0, size=2)
        if len(points) == 0 or np.min(np.linalg.norm(points - candidate, axis=1)) >= spacing_m:
            points = np.vstack([points, candidate])
            if len(points) == count:
                return points
    raise InvalidParameterError(
        "arena_m", arena_m, f"cannot place {count} robots {spacing_m:.3f} m apart in it"
    )


def _antipodal_starts(rng: np.random.Generator, count: int, radius_m: float) -> FloatArray:
    """``count`` points at random angles on a circle, pairwise at least
    ``SPACING_FACTOR * Ds`` apart (m)."""
    chord = SPACING_FACTOR * SAFETY_DISTANCE_M
    min_angle = 2.0 * math.asin(min(1.0, chord / (2.0 * radius_m)))
    angles: list[float] = []
    for _ in range(500 * count + 1000):
        candidate = float(rng.uniform(0.0, 2.0 * math.pi))
        if all(_angle_gap(candidate, a) >= min_angle * 1.0001 for a in angles):
            angles.append(candidate)
            if len(angles) == count:
                ring = np.array(angles)
                return radius_m * np.column_stack([np.cos(ring), np.sin(ring)])
    raise InvalidParameterError(
        "radius_m", radius_m, f"cannot place {count} robots {chord:.3f} m apart on it"
    )


def _angle_gap(a: float, b: float) -> float:
    gap = abs(a - b) % (2.0 * math.pi)
    return min(gap, 2.0 * math.pi - gap)


def _scenario(name: str, starts: FloatArray, goals: FloatArray) -> Scenario:
    gap = goals - starts
    headings = np.arctan2(gap[:, 1], gap[:, 0])
    ids = tuple(f"r{i}" for i in range(len(starts)))
    return Scenario(name, starts, headings, goals, ids)


def _budget(starts: FloatArray, goals: FloatArray, dt_s: float, gamma_per_s: float = 1.0) -> int:
    longest = float(np.max(np.linalg.norm(goals - starts, axis=1)))
    slowdown = max(1.0, 1.0 / gamma_per_s)
    return math.ceil((SLACK_S + BUDGET_FACTOR * slowdown * longest / SPEED_MPS) / dt_s)


def draw_case(
    suite_seed: int, index: int, goal_spacing_factor: float = GOAL_SPACING_FACTOR
) -> SuiteCase:
    """Case ``index`` of the suite with seed ``suite_seed`` (its own generator).

    Args:
        suite_seed: Seed of the suite.
        index: Position of the case in the suite (>= 0).
        goal_spacing_factor: ``random`` cases: goals at least this many times Ds apart.
    """
    if not goal_spacing_factor >= 1.0:
        raise InvalidParameterError("goal_spacing", goal_spacing_factor, "must be >= 1 (x Ds)")
    rng = np.random.default_rng([suite_seed, index])
    kind: Kind = KINDS[int(rng.choice(len(KINDS), p=KIND_WEIGHTS))]
    seed = int(rng.integers(0, 2**31 - 1))
    ds = SAFETY_DISTANCE_M
    noise = float(rng.choice([0.0, 0.001, 0.01]))
    if kind == "random":
        agents = int(rng.integers(2, MAX_AGENTS + 1))
        density = float(rng.uniform(0.04, 0.22))
        goal_spacing = round(goal_spacing_factor * ds, 6)
        arena = max(
            1.0,
            math.sqrt(agents * math.pi * (ds / 2.0) ** 2 / density),
            math.sqrt(agents * math.pi * (goal_spacing / 2.0) ** 2 / GOAL_COVERAGE),
        )
        case = SuiteCase("", kind, agents, seed, arena_m=round(arena, 4), spacing_m=goal_spacing)
    elif kind == "circle":
        agents = int(rng.integers(2, MAX_AGENTS + 1))
        smallest = max(0.5, 1.25 * ds / (2.0 * math.sin(math.pi / agents)))
        radius = round(smallest + float(rng.uniform(0.0, 0.6)), 4)
        case = SuiteCase("", kind, agents, seed, radius_m=radius, noise_m=noise)
    elif kind == "head_on":
        half = round(float(rng.uniform(0.3, 1.5)), 4)
        angle = round(float(rng.uniform(0.0, 2.0 * math.pi)), 6)
        case = SuiteCase("", kind, 2, seed, radius_m=half, noise_m=noise, angle_rad=angle)
    elif kind == "antipodal":
        agents = int(rng.integers(3, 17))
        radius = round(max(0.6, agents * 1.3 * ds / math.pi) + float(rng.uniform(0.0, 0.6)), 4)
        case = SuiteCase("", kind, agents, seed, radius_m=radius, noise_m=noise)
    else:
        agents = int(rng.integers(4, 17))
        spacing = round(float(rng.uniform(1.3 * ds, 0.4)), 4)
        # The groups' ends must not meet at the start: the corner robots of the west
        # column and the south row are sqrt(2) * (distance - half extent) apart.
        extent = (agents - agents // 2 - 1) / 2.0 * spacing
        distance = round(max(float(rng.uniform(1.0, 2.0)), extent + 2.0 * ds), 4)
        case = SuiteCase("", kind, agents, seed, spacing_m=spacing, distance_m=distance)
    name = f"{index:03d}-{kind}{case.agents}"
    if index % 2 == 0:  # unicycles: at least half the suite
        case = _with(
            case,
            name=name,
            dynamics="unicycle",
            mapper=MAPPERS[int(rng.integers(len(MAPPERS)))],
            gamma_per_s=float(rng.choice(UNICYCLE_GAMMAS)),
            dt_s=float(rng.choice(UNICYCLE_STEPS_S)),
        )
    else:
        case = _with(case, name=name, gamma_per_s=1.0, dt_s=DEFAULT_STEP_S)
    scenario = case.build()
    for _ in range(100):
        # Start noise can bring two robots closer than Ds: draw the noise again.
        if _apart(scenario.start_positions) and _apart(scenario.goals):
            break
        case = _with(case, seed=int(rng.integers(0, 2**31 - 1)))
        scenario = case.build()
    else:  # pragma: no cover - the radii above leave room for the noise
        raise InvalidParameterError("case", case.name, "no valid draw in 100 tries")
    dt = DEFAULT_STEP_S if case.dt_s is None else case.dt_s
    gamma = 1.0 if case.gamma_per_s is None else case.gamma_per_s
    budget = _budget(scenario.start_positions, scenario.goals, dt, gamma)
    return _with(case, max_steps=budget)


def _apart(points: FloatArray, spacing_m: float = SAFETY_DISTANCE_M) -> bool:
    """Whether every pair of points is at least ``spacing_m`` apart (m)."""
    if len(points) < 2:
        return True
    first, second = np.triu_indices(len(points), k=1)
    gaps = points[first] - points[second]
    return bool(np.sqrt(np.einsum("pk,pk->p", gaps, gaps)).min() >= spacing_m)


def _with(case: SuiteCase, **changes: Any) -> SuiteCase:
    return SuiteCase(**{**asdict(case), **changes})


def draw_hard_case(suite_seed: int, index: int) -> SuiteCase:
    """Case ``index`` of the hard mix (:mod:`.suite_families`), from
    ``default_rng([suite_seed, 13, index])``."""
    rng = np.random.default_rng([suite_seed, 13, index])
    drawn = hard.draw_hard_parameters(rng)
    kind: Kind = drawn["kind"]  # type: ignore[assignment]
    agents = int(drawn["agents"])
    gamma, dt = float(drawn["gamma"]), float(drawn["dt"])
    ds = SAFETY_DISTANCE_M
    seed = int(rng.integers(0, 2**31 - 1))
    name = f"h{index:03d}-{kind}{agents}"
    common: dict[str, Any] = {"gamma_per_s": gamma, "dt_s": dt}
    if kind in ("grid_perm", "grid_circle", "parked_perm"):
        pitch = round(float(rng.uniform(*hard.PITCH_RANGE_DS)) * ds, 5)
        case = SuiteCase(name, kind, agents, seed, pitch_m=pitch, **common)
    elif kind == "random":
        goal_spacing = round(hard.HARD_GOAL_SPACING_DS * ds, 6)
        density = float(rng.uniform(0.04, 0.22))
        arena = max(
            1.0,
            math.sqrt(agents * math.pi * (ds / 2.0) ** 2 / density),
            math.sqrt(agents * math.pi * (goal_spacing / 2.0) ** 2 / GOAL_COVERAGE),
        )
        case = SuiteCase(
            name, kind, agents, seed, arena_m=round(arena, 4), spacing_m=goal_spacing, **common
        )
    else:
        noise = float(rng.choice([0.0, 0.001, 0.01]))
        smallest = max(0.5, 1.25 * ds / (2.0 * math.sin(math.pi / agents)))
        radius = round(smallest + float(rng.uniform(0.0, 0.6)), 4)
        case = SuiteCase(name, kind, agents, seed, radius_m=radius, noise_m=noise, **common)
    scenario = case.build()
    for _ in range(100):
        if _apart(scenario.start_positions) and _apart(scenario.goals):
            break
        case = _with(case, seed=int(rng.integers(0, 2**31 - 1)))
        scenario = case.build()
    else:  # pragma: no cover - the spacings above leave room
        raise InvalidParameterError("case", case.name, "no valid draw in 100 tries")
    return _with(case, max_steps=_budget(scenario.start_positions, scenario.goals, dt))


def draw_suite(
    count: int = DEFAULT_COUNT,
    seed: int = 0,
    goal_spacing_factor: float = GOAL_SPACING_FACTOR,
    mix: Mix = "default",
) -> list[SuiteCase]:
    """The randomized suite: cases ``0 .. count-1`` of the suite with this seed (``mix``:
    ``default`` or issue 13's ``hard`` families)."""
    if not isinstance(count, int) or isinstance(count, bool) or count < 1:
        raise InvalidParameterError("count", count, "must be an integer >= 1")
    if mix not in MIXES:
        raise InvalidParameterError("mix", mix, f"must be one of {MIXES}")
    if mix == "hard":
        return [draw_hard_case(seed, index) for index in range(count)]
    return [draw_case(seed, index, goal_spacing_factor) for index in range(count)]


def with_dynamics(cases: Sequence[SuiteCase], dynamics: DynamicsChoice) -> list[SuiteCase]:
    """Hard-mix cases as ``dynamics`` asks: ``single`` as drawn; ``unicycle`` each case's
    unicycle twin (the same starts, goals, gain and step; Algorithm 1 for even
    positions, near-identity for odd ones, so both mappers get half the cases; the
    name gets ``-a1`` or ``-ni``); ``both`` each case followed by its twin (the summary
    compares their makespans pairwise)."""
    if dynamics not in DYNAMICS_CHOICES:
        raise InvalidParameterError("dynamics", dynamics, f"must be one of {DYNAMICS_CHOICES}")
    out: list[SuiteCase] = []
    for index, case in enumerate(cases):
        mapper = MAPPERS[index % len(MAPPERS)]
        twin = _with(
            case,
            name=f"{case.name}-{MAPPER_SHORT[mapper]}",
            dynamics="unicycle",
            mapper=mapper,
        )
        if dynamics in ("single", "both"):
            out.append(case)
        if dynamics in ("unicycle", "both"):
            out.append(twin)
    return out


def named_cases() -> list[SuiteCase]:
    """Named extra cases: the seed's symmetric traps and the dense 64-robot circle."""
    return [
        SuiteCase("head_on-exact", "head_on", 2, 0, radius_m=1.0, max_steps=1500, named=True),
        SuiteCase("circle8-noise0", "circle", 8, 0, radius_m=1.0, max_steps=3000, named=True),
        SuiteCase("circle32-noise0", "circle", 32, 0, radius_m=1.0, max_steps=6000, named=True),
        SuiteCase(
            "circle64-r2", "circle", 64, 0, radius_m=2.0, noise_m=0.001, max_steps=6000, named=True
        ),
        SuiteCase("circle64-r2-noise0", "circle", 64, 0, radius_m=2.0, max_steps=6000, named=True),
        *(
            SuiteCase(
                f"circle16-unicycle-{short}",
                "circle",
                16,
                0,
                dynamics="unicycle",
                mapper=mapper,
                radius_m=1.0,
                noise_m=0.001,
                max_steps=6000,
                named=True,
            )
            for short, mapper in (("a1", "algorithm1"), ("ni", "near_identity"))
        ),
    ]
