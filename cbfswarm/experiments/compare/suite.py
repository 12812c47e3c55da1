"""The comparison suite: what one run is (:class:`RunSpec`) and the standard suites.

:func:`default_suite` is the full comparison behind ``cbfswarm compare``,
:func:`quick_suite` the seconds-long one behind ``--quick``; :func:`sorted_runs` puts
the runs of one case together and checks that run ids are unique.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

from cbfswarm.errors import InvalidParameterError
from cbfswarm.sim.runner import SimConfig
from cbfswarm.sim.scenarios import Scenario, build_scenario

__all__ = [
    "CIRCLE_RADIUS_M",
    "GAP_TARGET_PAIRS",
    "SMALL_SENSING_RADIUS_M",
    "FilterKind",
    "RunSpec",
    "default_suite",
    "quick_suite",
    "sorted_runs",
]

FilterKind = Literal["none", "central", "local", "local-mp"]

GAP_TARGET_PAIRS = 500
"""Automatic ``gap_every``: the centralized QP is solved every step up to 32 robots
(496 pairs) and every ``ceil(pairs / 500)``-th step beyond (N = 64: every 5th)."""
CIRCLE_RADIUS_M = {64: 2.0}
"""Circle radius for large N: at 1 m, 64 robots start 0.098 m apart, closer than Ds."""
SMALL_SENSING_RADIUS_M = 0.5


@dataclass(frozen=True)
class RunSpec:
    """One run of the suite.

    Attributes:
        scenario: ``circle``, ``swaps`` or ``crossing`` (see :mod:`cbfswarm.sim.scenarios`).
        agents: N.
        filter: ``none``, ``central``, ``local`` (in-process, batched) or ``local-mp``
            (``cbfswarm launch``: one process per robot, lockstep clock).
        gamma_per_s: CBF gain (1/s).
        dynamics: ``single`` or ``unicycle``.
        seed: Scenario seed (start noise, random spots).
        radius_m: Circle radius (m), circle only.
        sensing_radius_m: Local filters: neighbours beyond are ignored (m); ``None``
            means the no-bind radius.
        max_steps: Step limit of the run.
        gap_every: Optimality gap every this many steps; ``None``: automatic (every step
            up to N = 32, see :data:`GAP_TARGET_PAIRS`).
        responsibility: Local filters: ``adaptive`` (the default) or ``half``
            (variant name ``local-half``), run side by side on every case.
        speed_limit: ``box`` or ``disc``, the same for every filter of the suite.
    """

    scenario: str
    agents: int
    filter: FilterKind
    gamma_per_s: float = 1.0
    dynamics: Literal["single", "unicycle"] = "single"
    seed: int = 0
    radius_m: float = 1.0
    sensing_radius_m: float | None = None
    max_steps: int = 6000
    gap_every: int | None = None
    responsibility: Literal["adaptive", "half"] = "adaptive"
    speed_limit: Literal["box", "disc"] = "box"

    def __post_init__(self) -> None:
        if self.filter not in ("none", "central", "local", "local-mp"):
            raise InvalidParameterError(
                "filter", self.filter, "must be none, central, local or local-mp"
            )
        if self.scenario not in ("circle", "swaps", "crossing"):
            raise InvalidParameterError(
                "scenario", self.scenario, "must be circle, swaps or crossing"
            )
        if self.sensing_radius_m is not None and not self.is_local:
            raise InvalidParameterError(
                "sensing_radius_m", self.sensing_radius_m, "only local filters sense"
            )
        if self.responsibility == "half" and not self.is_local:
            raise InvalidParameterError(
                "responsibility", self.responsibility, "only local filters share rows"
            )
        if self.gap_every is not None and self.gap_every < 1:
            raise InvalidParameterError("gap_every", self.gap_every, "must be >= 1")
        self.config()  # validates gamma, dynamics, steps, radius

    @property
    def is_local(self) -> bool:
        """Whether the run uses the decentralized filter (in-process or not)."""
        return self.filter in ("local", "local-mp")

    @property
    def case(self) -> str:
        """The situation, independent of the filter (runs of one case are compared)."""
        radius = f"-r{self.radius_m:g}" if self.scenario == "circle" else ""
        return (
            f"{self.scenario}{self.agents}{radius}-g{self.gamma_per_s:g}-{self.dynamics}"
            f"-s{self.seed}"
        )

    @property
    def variant(self) -> str:
        """The filter (``-half`` for half-shared responsibility), with the sensing radius
        if it is not the default."""
        name = self.filter + ("-half" if self.responsibility == "half" else "")
        if self.sensing_radius_m is None:
            return name
        return f"{name}-R{self.sensing_radius_m:g}"

    @property
    def run_id(self) -> str:
        """Unique name of the run within a suite."""
        return f"{self.case}/{self.variant}"

    def config(self) -> SimConfig:
        """The simulator settings of the run."""
        return SimConfig(
            filter="local" if self.is_local else self.filter,  # type: ignore[arg-type]
            dynamics=self.dynamics,
            gamma_per_s=self.gamma_per_s,
            sensing_radius_m=self.sensing_radius_m,
            max_steps=self.max_steps,
            responsibility=self.responsibility,
            speed_limit=self.speed_limit,
        )

    def build(self) -> Scenario:
        """The run's scenario (deterministic)."""
        scenario = build_scenario(
            self.scenario, self.agents, seed=self.seed, radius_m=self.radius_m
        )
        ds = self.config().safety_distance_m
        if scenario.min_start_distance_m() < ds:
            raise InvalidParameterError(
                "radius_m",
                self.radius_m,
                f"{self.run_id}: robots start {scenario.min_start_distance_m():.3f} m apart, "
                f"closer than Ds = {ds} m",
            )
        return scenario

    def effective_gap_every(self) -> int:
        """Steps between two optimality-gap samples."""
        if self.gap_every is not None:
            return self.gap_every
        pairs = self.agents * (self.agents - 1) // 2
        return max(1, math.ceil(pairs / GAP_TARGET_PAIRS))


def _circle_radius(count: int) -> float:
    return CIRCLE_RADIUS_M.get(count, 1.0)


def _case(
    scenario: str,
    agents: int,
    filters: Sequence[FilterKind] = ("none", "central", "local"),
    **options: Any,
) -> list[RunSpec]:
    if scenario == "circle":
        options.setdefault("radius_m", _circle_radius(agents))
    runs = [RunSpec(scenario, agents, kind, **options) for kind in filters]
    # Every in-process local run has its half-shared twin (same case, same limit).
    runs += [
        RunSpec(scenario, agents, kind, responsibility="half", **options)
        for kind in filters
        if kind == "local"
    ]
    return runs


def default_suite(
    seeds: int = 2, multiprocess: bool = True, speed_limit: str = "box"
) -> list[RunSpec]:
    """The full comparison (about 4 to 6 minutes on 2 cores; see ``docs/compare.md``).

    - circle swap N = 4, 8, 16, 32, 64 at gamma = 1 (scaling; seeds for N <= 16);
    - circle 16 and 32 at gamma = 0.45 and 3 1/s;
    - unicycles: circle 8 and 16 (gamma 1 and 3), crossing 16;
    - random swaps and crossing groups, 16 robots, every seed;
    - the local filter with a 0.5 m sensing radius (below the no-bind radius) on
      circle 32, swaps 16 and crossing 16;
    - multi-process local runs (``cbfswarm launch``) of circle 4 and 8;
    - every in-process local run twice: adaptive and half-shared responsibility;
    - every run with the same speed limit (``box`` or ``disc``).
    """
    if seeds < 1:
        raise InvalidParameterError("seeds", seeds, "must be >= 1")
    runs: list[RunSpec] = []
    for count in (4, 8, 16, 32, 64):
        for seed in range(seeds if count <= 16 else 1):
            runs += _case("circle", count, seed=seed)
    for count in (16, 32):
        for gamma in (0.45, 3.0):
            runs += _case("circle", count, gamma_per_s=gamma)
    runs += _case("circle", 8, dynamics="unicycle")
    runs += _case("circle", 16, dynamics="unicycle")
    runs += _case("circle", 16, dynamics="unicycle", gamma_per_s=3.0)
    runs += _case("crossing", 16, dynamics="unicycle")
    for seed in range(seeds):
        runs += _case("swaps", 16, seed=seed)
        runs += _case("crossing", 16, seed=seed)
    small = {"sensing_radius_m": SMALL_SENSING_RADIUS_M}
    runs += _case("circle", 32, ("local",), **small)
    runs += _case("swaps", 16, ("local",), **small)
    runs += _case("crossing", 16, ("local",), **small)
    if multiprocess:
        runs += _case("circle", 4, ("local-mp",))
        runs += _case("circle", 8, ("local-mp",))
    return sorted_runs(_with_limit(runs, speed_limit))


def _with_limit(runs: list[RunSpec], speed_limit: str) -> list[RunSpec]:
    if speed_limit == "box":
        return runs
    return [dataclasses.replace(spec, speed_limit=speed_limit) for spec in runs]  # type: ignore[arg-type]


def quick_suite(
    seeds: int = 1, multiprocess: bool = False, speed_limit: str = "box"
) -> list[RunSpec]:
    """A small suite that finishes in seconds: circle 4 and 8 at gamma = 1, single
    integrators, plus the local filter with a 0.5 m sensing radius on circle 8."""
    if seeds < 1:
        raise InvalidParameterError("seeds", seeds, "must be >= 1")
    runs: list[RunSpec] = []
    for seed in range(seeds):
        runs += _case("circle", 4, seed=seed)
        runs += _case("circle", 8, seed=seed)
    runs += _case("circle", 8, ("local",), sensing_radius_m=SMALL_SENSING_RADIUS_M)
    if multiprocess:
        runs += _case("circle", 4, ("local-mp",))
    return sorted_runs(_with_limit(runs, speed_limit))


def sorted_runs(runs: list[RunSpec]) -> list[RunSpec]:
    """Runs of a case together, in the order none, central, local, local-mp."""
    order = {"none": 0, "central": 1, "local": 2, "local-mp": 3}
    cases: dict[str, int] = {}
    for spec in runs:
        cases.setdefault(spec.case, len(cases))
    ids = [spec.run_id for spec in runs]
    if len(set(ids)) != len(ids):
        raise InvalidParameterError("runs", sorted(ids), "run ids must be unique")
    return sorted(
        runs,
        key=lambda s: (
            cases[s.case],
            order[s.filter],
            s.responsibility != "adaptive",
            s.sensing_radius_m is not None,
            s.sensing_radius_m or 0.0,
        ),
    )
