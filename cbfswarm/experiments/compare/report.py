"""``cbfswarm compare``: the decentralized filter measured against the centralized one.

A suite of runs (:class:`RunSpec`) is simulated under the filters ``none``, ``central``
and ``local`` (in-process), plus a ``local-mp`` subset through ``cbfswarm launch`` (one
process per robot, lockstep clock). For every local run, every step, two analyses run on
the state the robots were in (the simulator's observer hook, or the recorded trajectory
of a multi-process run):

- **Feasibility for the central problem.** The local solution (each robot's own
  half-shared QP) is checked against every centralized pair row
  ``-2dᵀu_i + 2dᵀu_j <= gamma * kappa(h_ij)`` and the box. Whenever the sensing radius
  is at least :func:`cbfswarm.cbf.no_bind_radius_m`, every row must hold (both halves
  are obeyed, or the pair is so far apart that the row is implied by the box); a
  violation raises :class:`LocalFeasibilityError`. With a smaller radius, rows of pairs
  beyond the radius ("far rows") may be exceeded; how often and by how much is reported.
- **Optimality gap.** The centralized optimum for the same positions and desired
  velocities is solved with :class:`~cbfswarm.coordinator.central_cbf.CentralFilter`
  and its cost ``sum_i ||u_i - û_i||^2`` compared with the local solution's. At large N
  this solve is the expensive part, so it runs every ``gap_every``-th step (reported).

Outputs in ``--out``: ``compare.json`` (suite, machine, every metric of every run, power
law fits), ``compare.csv`` (one row per run), ``report.md`` and its figures. How to read
them: ``docs/compare.md``.
"""

from __future__ import annotations

import csv
import datetime
import itertools
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from cbfswarm.cbf import FilterParams, FilterStatus, no_bind_radius_m, safe_sensing_radius_m
from cbfswarm.coordinator.central_cbf import CentralFilter
from cbfswarm.errors import CbfSwarmError, InvalidParameterError
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import Scenario, build_scenario
from cbfswarm.sim.trajectory import Trajectory

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "CompareError",
    "LocalFeasibilityError",
    "RowCheck",
    "RunSpec",
    "check_central_rows",
    "default_suite",
    "quick_suite",
    "run_suite",
]

FloatArray = NDArray[np.float64]
FilterKind = Literal["none", "central", "local", "local-mp"]
Progress = Callable[[int], None]
StepBar = Callable[[str, int], tuple[Progress | None, Callable[[], None]]]

ROW_TOLERANCE = 1e-9
"""A row counts as exceeded when ``lhs - rhs > ROW_TOLERANCE * (1 + |rhs| + ||2d|| *
(||u_i|| + ||u_j||))``: rounding of the 2-D solver (1e-12 relative) with a wide margin."""

BOX_TOLERANCE_MPS = 1e-9
STALL_WINDOW_S = 1.0
"""A robot short of its goal that moved less than the goal tolerance over this last
stretch of the run counts as stalled (stopped short)."""
GAP_TARGET_PAIRS = 500
"""Automatic ``gap_every``: the centralized QP is solved every step up to 32 robots
(496 pairs) and every ``ceil(pairs / 500)``-th step beyond (N = 64: every 5th)."""
MP_TIMEOUT_S = 900.0
CIRCLE_RADIUS_M = {64: 2.0}
"""Circle radius for large N: at 1 m, 64 robots start 0.098 m apart, closer than Ds."""
SMALL_SENSING_RADIUS_M = 0.5


class CompareError(CbfSwarmError, RuntimeError):
    """A comparison run could not be carried out (e.g. ``cbfswarm launch`` failed)."""


class LocalFeasibilityError(CbfSwarmError, AssertionError):
    """The local solution violated a centralized pair row that it must satisfy.

    With a sensing radius at least the no-bind radius, the half-shared rows of the two
    robots of a pair add up to the centralized row (or the row is implied by the box),
    so a violation means a bug in the filter, not a property of the method.
    """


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
        """The filter, with the sensing radius if it is not the default."""
        if self.sensing_radius_m is None:
            return self.filter
        return f"{self.filter}-R{self.sensing_radius_m:g}"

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
    return [RunSpec(scenario, agents, kind, **options) for kind in filters]


def default_suite(seeds: int = 2, multiprocess: bool = True) -> list[RunSpec]:
    """The full comparison (about 4 to 6 minutes on 2 cores; see ``docs/compare.md``).

    - circle swap N = 4, 8, 16, 32, 64 at gamma = 1 (scaling; seeds for N <= 16);
    - circle 16 and 32 at gamma = 0.45 and 3 1/s;
    - unicycles: circle 8 and 16 (gamma 1 and 3), crossing 16;
    - random swaps and crossing groups, 16 robots, every seed;
    - the local filter with a 0.5 m sensing radius (below the no-bind radius) on
      circle 32, swaps 16 and crossing 16;
    - multi-process local runs (``cbfswarm launch``) of circle 4 and 8.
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
    return _sorted(runs)


def quick_suite(seeds: int = 1, multiprocess: bool = False) -> list[RunSpec]:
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
    return _sorted(runs)


def _sorted(runs: list[RunSpec]) -> list[RunSpec]:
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
            s.sensing_radius_m is not None,
            s.sensing_radius_m or 0.0,
        ),
    )


# --------------------------------------------------------------------------- analyses


@dataclass(frozen=True)
class RowCheck:
    """Centralized rows evaluated at one state for a given set of velocities.

    Rows are the centralized QP's rows that can bind (the others are implied by the
    box); values in m^2/s (the units of hdot).

    Attributes:
        rows: Rows that can bind and were checked.
        violations: Rows exceeded that must hold (every row when the sensing radius is
            at least the no-bind radius, otherwise the rows of pairs within it).
        max_violation: Largest excess among those (0 if none).
        first_violation: ``(i, j, excess)`` of the worst violation, or ``None``.
        exempt_rows: Rows not checked because one of the pair's robots is closer than
            Ds to some robot (its local QP may then be infeasible and brake).
        box_violations: Robots with a velocity component beyond alpha.
        far_rows: Rows of pairs beyond the sensing radius (0 when the radius is at
            least the no-bind radius: such rows are then implied by the box).
        far_exceeded: Far rows exceeded.
        far_max_excess: Largest excess of a far row (0 if none).
        far_max_relative: Largest far-row excess divided by the row's bound
            ``gamma * kappa(h)``: how much faster than allowed the barrier decays.
    """

    rows: int
    violations: int
    max_violation: float
    first_violation: tuple[int, int, float] | None
    exempt_rows: int
    box_violations: int
    far_rows: int
    far_exceeded: int
    far_max_excess: float
    far_max_relative: float


def check_central_rows(
    params: FilterParams,
    positions: FloatArray,
    velocities: FloatArray,
    sensing_radius_m: float = math.inf,
) -> RowCheck:
    """Check velocities (e.g. the local filter's) against every centralized row.

    Args:
        params: Ds, gamma, alpha, kappa of the centralized problem.
        positions: (N, 2) positions (m).
        velocities: (N, 2) velocities to check (m/s).
        sensing_radius_m: The local filter's sensing radius (m): when it is below the
            no-bind radius, rows of pairs farther apart are reported as far rows
            instead of counting as violations.
    """
    count = len(positions)
    alpha = params.max_speed_mps
    box_violations = int(
        np.count_nonzero(np.any(np.abs(velocities) > alpha + BOX_TOLERANCE_MPS, axis=1))
    )
    if count < 2:
        return RowCheck(0, 0, 0.0, None, 0, box_violations, 0, 0, 0.0, 0.0)
    first, second = np.triu_indices(count, k=1)
    offsets = positions[first] - positions[second]
    normal, rhs = params.pair_terms(offsets)
    u_i, u_j = velocities[first], velocities[second]
    lhs = np.einsum("pk,pk->p", normal, u_j - u_i)
    can_bind = rhs < 2.0 * alpha * np.abs(normal).sum(axis=1)
    colliding = np.zeros(count, dtype=bool)
    colliding[first[rhs < 0.0]] = True
    colliding[second[rhs < 0.0]] = True
    exempt = colliding[first] | colliding[second]
    scale = (
        1.0
        + np.abs(rhs)
        + np.linalg.norm(normal, axis=1)
        * (np.linalg.norm(u_i, axis=1) + np.linalg.norm(u_j, axis=1))
    )
    excess = lhs - rhs
    exceeded = excess > ROW_TOLERANCE * scale
    checked = can_bind & ~exempt
    if sensing_radius_m >= no_bind_radius_m(params):
        must_hold = np.ones(len(rhs), dtype=bool)
    else:
        must_hold = np.einsum("pk,pk->p", offsets, offsets) <= sensing_radius_m**2
    bad = checked & must_hold & exceeded
    far = checked & ~must_hold
    far_bad = far & exceeded
    first_violation = None
    max_violation = 0.0
    if bad.any():
        worst = int(np.flatnonzero(bad)[np.argmax(excess[bad])])
        max_violation = float(excess[worst])
        first_violation = (int(first[worst]), int(second[worst]), max_violation)
    far_max = float(excess[far_bad].max()) if far_bad.any() else 0.0
    far_rel = float((excess[far_bad] / rhs[far_bad]).max()) if far_bad.any() else 0.0
    return RowCheck(
        rows=int(np.count_nonzero(checked)),
        violations=int(np.count_nonzero(bad)),
        max_violation=max_violation,
        first_violation=first_violation,
        exempt_rows=int(np.count_nonzero(can_bind & exempt)),
        box_violations=box_violations,
        far_rows=int(np.count_nonzero(far)),
        far_exceeded=int(np.count_nonzero(far_bad)),
        far_max_excess=far_max,
        far_max_relative=far_rel,
    )


@dataclass
class _LocalAnalysis:
    """Per-step feasibility check and optimality gap of a local run."""

    config: SimConfig
    gap_every: int
    params: FilterParams = field(init=False)
    radius_m: float = field(init=False)
    central: CentralFilter = field(init=False)
    steps: int = 0
    skipped_steps: int = 0
    rows: int = 0
    violations: int = 0
    max_violation: float = 0.0
    worst: tuple[int, int, int, float] | None = None
    exempt_rows: int = 0
    box_violations: int = 0
    far_rows: int = 0
    far_exceeded: int = 0
    far_steps_exceeded: int = 0
    far_max_excess: float = 0.0
    far_max_relative: float = 0.0
    gap_skipped: int = 0
    gap_time_s: float = 0.0
    gap_steps: list[int] = field(default_factory=list)
    cost_local: list[float] = field(default_factory=list)
    cost_central: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.params = self.config.filter_params()
        self.radius_m = self.config.effective_sensing_radius_m()
        self.central = CentralFilter(
            self.config.safety_distance_m,
            self.config.gamma_per_s,
            self.config.max_speed_mps,
            self.config.class_k,
        )

    def observe(
        self, step: int, positions: FloatArray, desired: FloatArray, safe: FloatArray
    ) -> None:
        if not (np.isfinite(desired).all() and np.isfinite(safe).all()):
            self.skipped_steps += 1  # a status that never arrived (multi-process)
            return
        check = check_central_rows(self.params, positions, safe, self.radius_m)
        self.steps += 1
        self.rows += check.rows
        self.violations += check.violations
        if check.first_violation is not None and check.max_violation > self.max_violation:
            self.max_violation = check.max_violation
            self.worst = (step, *check.first_violation)
        self.exempt_rows += check.exempt_rows
        self.box_violations += check.box_violations
        self.far_rows += check.far_rows
        self.far_exceeded += check.far_exceeded
        self.far_steps_exceeded += int(check.far_exceeded > 0)
        self.far_max_excess = max(self.far_max_excess, check.far_max_excess)
        self.far_max_relative = max(self.far_max_relative, check.far_max_relative)
        if step % self.gap_every:
            return
        started = time.perf_counter()
        optimum = self.central.filter(positions, desired)
        self.gap_time_s += time.perf_counter() - started
        if optimum.status is not FilterStatus.OPTIMAL:
            self.gap_skipped += 1
            return
        self.gap_steps.append(step)
        self.cost_local.append(float(np.sum((safe - desired) ** 2)))
        self.cost_central.append(float(np.sum((optimum.velocities - desired) ** 2)))

    def raise_if_violated(self, run_id: str) -> None:
        """The assertion: rows that must hold did hold (and the box)."""
        if self.violations == 0 and self.box_violations == 0:
            return
        where = ""
        if self.worst is not None:
            step, i, j, excess = self.worst
            where = (
                f"; worst at step {step}, pair ({i}, {j}): lhs exceeds gamma*kappa(h) by "
                f"{excess:.3e} m^2/s"
            )
        raise LocalFeasibilityError(
            f"{run_id}: the local solution violates {self.violations} centralized pair "
            f"row(s) and {self.box_violations} box bound(s) over {self.steps} steps with "
            f"sensing radius {self.radius_m:.3f} m (no-bind radius "
            f"{no_bind_radius_m(self.params):.3f} m){where}"
        )

    def summary(self) -> dict[str, Any]:
        gap = np.array(self.cost_local) - np.array(self.cost_central)
        central_total = float(np.sum(self.cost_central))
        has_gap = len(gap) > 0
        return {
            "feas_steps": self.steps,
            "feas_steps_skipped": self.skipped_steps,
            "feas_rows_checked": self.rows,
            "feas_violations": self.violations,
            "feas_max_violation_m2ps": self.max_violation,
            "feas_rows_exempt": self.exempt_rows,
            "feas_box_violations": self.box_violations,
            "far_rows": self.far_rows,
            "far_rows_exceeded": self.far_exceeded,
            "far_exceeded_fraction": self.far_exceeded / self.far_rows if self.far_rows else 0.0,
            "far_steps_exceeded": self.far_steps_exceeded,
            "far_max_excess_m2ps": self.far_max_excess,
            "far_max_relative_excess": self.far_max_relative,
            "gap_every": self.gap_every,
            "gap_steps": len(gap),
            "gap_skipped": self.gap_skipped,
            "gap_time_s": self.gap_time_s,
            "cost_local_mean_m2ps2": float(np.mean(self.cost_local)) if has_gap else None,
            "cost_central_mean_m2ps2": float(np.mean(self.cost_central)) if has_gap else None,
            "gap_mean_m2ps2": float(gap.mean()) if has_gap else None,
            "gap_max_m2ps2": float(gap.max()) if has_gap else None,
            "gap_min_m2ps2": float(gap.min()) if has_gap else None,
            "gap_relative": (float(gap.sum()) / central_total) if central_total > 0 else None,
        }


# --------------------------------------------------------------------------- runs


@dataclass
class _Outcome:
    record: dict[str, Any]
    trajectory: Trajectory
    analysis: _LocalAnalysis | None = None


_ANALYSIS_KEYS = tuple(_LocalAnalysis(SimConfig(), 1).summary())


def _stalls(trajectory: Trajectory, config: SimConfig) -> tuple[int, int]:
    """(robots not at goal at the end, of those the ones that stopped moving)."""
    final = trajectory.positions[-1]
    short = np.linalg.norm(final - trajectory.goals, axis=1) > config.goal_tolerance_m
    window = min(len(trajectory.positions) - 1, round(STALL_WINDOW_S / config.dt_s))
    moved = np.linalg.norm(final - trajectory.positions[-1 - window], axis=1)
    stalled = short & (moved < config.goal_tolerance_m)
    return int(np.count_nonzero(short)), int(np.count_nonzero(stalled))


def _base_record(spec: RunSpec) -> dict[str, Any]:
    config = spec.config()
    params = config.filter_params()
    return {
        "run_id": spec.run_id,
        "case": spec.case,
        "variant": spec.variant,
        "scenario": spec.scenario,
        "agents": spec.agents,
        "filter": spec.filter,
        "gamma_per_s": spec.gamma_per_s,
        "dynamics": spec.dynamics,
        "seed": spec.seed,
        "radius_m": spec.radius_m if spec.scenario == "circle" else None,
        "sensing_radius_m": config.effective_sensing_radius_m() if spec.is_local else None,
        "no_bind_radius_m": no_bind_radius_m(params),
        "safe_sensing_radius_m": safe_sensing_radius_m(params, config.dt_s),
        "max_steps": spec.max_steps,
        "dt_s": config.dt_s,
    }


_METRIC_KEYS = (
    "steps",
    "collision_steps",
    "collision_pairs",
    "min_pair_distance_m",
    "reached_all",
    "reach_time_s",
    "lone_reach_time_s",
    "reach_time_ratio",
    "agents_at_goal",
    "mean_deviation_mps",
    "max_deviation_mps",
    "intervention_fraction",
    "solve_time_median_s",
    "solve_time_p99_s",
    "infeasible_count",
    "solver_failed_count",
    "deadlock_events",
    "perturbed_fraction",
)


def _metrics_record(
    metrics: dict[str, Any], spec: RunSpec, trajectory: Trajectory
) -> dict[str, Any]:
    record = {key: metrics.get(key) for key in _METRIC_KEYS}
    not_at_goal, stalled = _stalls(trajectory, spec.config())
    record["robots_not_at_goal"] = not_at_goal
    record["stalled_robots"] = stalled
    record["fallback_count"] = int(metrics.get("infeasible_count") or 0) + int(
        metrics.get("solver_failed_count") or 0
    )
    record["solve_time_scope"] = {
        "none": None,
        "central": "swarm",
        "local": "swarm",
        "local-mp": "robot",
    }[spec.filter]
    if spec.filter == "none":
        record["solve_time_median_s"] = record["solve_time_p99_s"] = None
    return record


def _run_inprocess(spec: RunSpec, step_bar: StepBar | None) -> _Outcome:
    scenario = spec.build()
    config = spec.config()
    analysis = _LocalAnalysis(config, spec.effective_gap_every()) if spec.is_local else None
    update, close = step_bar(spec.run_id, spec.max_steps) if step_bar else (None, lambda: None)
    started = time.perf_counter()
    try:
        result = simulate(
            scenario,
            config,
            progress=update,
            observer=analysis.observe if analysis is not None else None,
        )
    finally:
        close()
    wall = time.perf_counter() - started
    record = _base_record(spec)
    record.update(_metrics_record(result.metrics.to_dict(), spec, result.trajectory))
    record["wall_time_s"] = wall
    record.update(dict.fromkeys(_ANALYSIS_KEYS))
    if analysis is not None:
        analysis.raise_if_violated(spec.run_id)
        record.update(analysis.summary())
    return _Outcome(record, result.trajectory, analysis)


def _launch_argv(spec: RunSpec, out: Path) -> list[str]:
    argv = [
        sys.executable,
        "-m",
        "cbfswarm",
        "launch",
        "--clock",
        "lockstep",
        "--no-plots",
        "--quiet",
        "--out",
        str(out),
        "--timeout",
        str(MP_TIMEOUT_S),
        "--scenario",
        spec.scenario,
        "--agents",
        str(spec.agents),
        "--seed",
        str(spec.seed),
        "--radius",
        str(spec.radius_m),
        "--filter",
        "local",
        "--gamma",
        repr(spec.gamma_per_s),
        "--dynamics",
        spec.dynamics,
        "--max-steps",
        str(spec.max_steps),
    ]
    if spec.sensing_radius_m is not None:
        argv += ["--sensing-radius", repr(spec.sensing_radius_m)]
    return argv


def _run_multiprocess(spec: RunSpec, out_dir: Path) -> _Outcome:
    spec.build()  # same validation as in-process
    out = out_dir / "multiprocess" / spec.case
    out.mkdir(parents=True, exist_ok=True)
    argv = _launch_argv(spec, out)
    started = time.perf_counter()
    done = subprocess.run(
        argv, capture_output=True, text=True, timeout=MP_TIMEOUT_S + 60.0, check=False
    )
    wall = time.perf_counter() - started
    metrics_path = out / "metrics.json"
    if done.returncode != 0 or not metrics_path.exists():
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
        raise CompareError(
            f"{spec.run_id}: `cbfswarm launch` exited with status {done.returncode} "
            f"(logs in {out / 'logs'}):\n{tail}"
        )
    metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
    trajectory = Trajectory.load(out / "trajectory.npz")
    config = spec.config()
    analysis = _LocalAnalysis(config, spec.effective_gap_every())
    for step in range(trajectory.steps):
        analysis.observe(
            step, trajectory.positions[step], trajectory.desired[step], trajectory.safe[step]
        )
    analysis.raise_if_violated(spec.run_id)
    record = _base_record(spec)
    record.update(_metrics_record(metrics, spec, trajectory))
    record["wall_time_s"] = wall
    record.update(analysis.summary())
    simulator = metrics.get("simulator", {})
    record["mp_tick_rate_hz"] = simulator.get("tick_rate_hz")
    record["mp_agent_max_rss_mib"] = metrics.get("agent_max_rss_mib")
    record["mp_output_dir"] = str(out)
    return _Outcome(record, trajectory, analysis)


def run_suite(
    runs: Sequence[RunSpec],
    out_dir: str | Path,
    progress: Progress | None = None,
    *,
    step_bar: StepBar | None = None,
    command: str | None = None,
) -> list[dict[str, Any]]:
    """Run every spec, then write ``compare.json``, ``compare.csv``, ``report.md`` and
    the figures into ``out_dir``.

    Args:
        runs: The suite (e.g. :func:`default_suite`).
        out_dir: Output directory (created; multi-process runs keep their own outputs
            and logs in ``multiprocess/<case>/``).
        progress: Called with the number of finished runs after each run.
        step_bar: ``step_bar(label, total_steps) -> (update, close)`` for a per-run bar
            (e.g. :func:`cbfswarm.cli.progress_bar`).
        command: Command line to print in the report.

    Returns:
        One flat dictionary of metrics per run, in the order of ``runs``.

    Raises:
        LocalFeasibilityError: a local solution violated a centralized row it must hold.
        CompareError: a multi-process run failed.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = list(runs)
    _sorted(runs)  # unique ids
    started = time.perf_counter()
    outcomes: list[_Outcome] = []
    for index, spec in enumerate(runs):
        if spec.filter == "local-mp":
            outcomes.append(_run_multiprocess(spec, out))
        else:
            outcomes.append(_run_inprocess(spec, step_bar))
        if progress is not None:
            progress(index + 1)
    wall = time.perf_counter() - started
    _cross_reference(runs, outcomes)
    records = [o.record for o in outcomes]
    fits = fit_power_laws(records)
    meta = {
        "command": command,
        "created": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "wall_time_s": wall,
        "machine": machine_info(),
        "settings": {
            "row_tolerance": ROW_TOLERANCE,
            "gap_target_pairs": GAP_TARGET_PAIRS,
            "stall_window_s": STALL_WINDOW_S,
            "solve_time_fit": "median filter time per step vs N, circle runs, "
            "least squares on log t = log a + b log N",
        },
    }
    document = {
        **meta,
        "suite": [{"run_id": s.run_id, **asdict(s)} for s in runs],
        "fits": fits,
        "runs": records,
    }
    (out / "compare.json").write_text(
        json.dumps(_json_safe(document), indent=2) + "\n", encoding="utf-8"
    )
    _write_csv(records, out / "compare.csv")
    figures = _write_figures(runs, outcomes, fits, out)
    (out / "report.md").write_text(_report(runs, records, fits, figures, meta), encoding="utf-8")
    return records


def _cross_reference(runs: list[RunSpec], outcomes: list[_Outcome]) -> None:
    """Makespan ratio against the central run of the same case; multi-process runs
    against the in-process local run of the same case."""
    by_key = {(s.case, s.variant): o for s, o in zip(runs, outcomes, strict=True)}
    for spec, outcome in zip(runs, outcomes, strict=True):
        record = outcome.record
        central = by_key.get((spec.case, "central"))
        ratio = None
        if spec.is_local and central is not None:
            mine, theirs = record["reach_time_s"], central.record["reach_time_s"]
            if mine is not None and theirs:
                ratio = mine / theirs
        record["makespan_ratio_vs_central"] = ratio
        if spec.filter == "local-mp":
            twin_key = spec.variant.replace("local-mp", "local", 1)
            twin = by_key.get((spec.case, twin_key))
            diff = None
            if twin is not None:
                a, b = outcome.trajectory.positions, twin.trajectory.positions
                length = min(len(a), len(b))
                diff = float(np.abs(a[:length] - b[:length]).max())
                record["mp_steps_vs_inprocess"] = [len(a) - 1, len(b) - 1]
            record["mp_vs_inprocess_max_position_diff_m"] = diff


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _write_csv(records: list[dict[str, Any]], path: Path) -> None:
    columns: list[str] = []
    for record in records:
        columns += [k for k in record if k not in columns]
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for record in records:
            writer.writerow(
                {
                    k: ("" if v is None else json.dumps(v) if isinstance(v, list) else v)
                    for k, v in _json_safe(record).items()
                }
            )


def machine_info() -> dict[str, Any]:
    """Where the suite ran: platform, CPUs, Python and library versions."""
    import proxsuite

    cpu_model = platform.processor() or None
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            for line in info:
                if line.startswith("model name"):
                    cpu_model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    usable: int | None
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    try:
        import matplotlib

        mpl_version: str | None = matplotlib.__version__
    except ImportError:
        mpl_version = None
    from cbfswarm import __version__

    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": cpu_model,
        "cpu_count": os.cpu_count(),
        "cpu_usable": usable,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "proxsuite": getattr(proxsuite, "__version__", None),
        "matplotlib": mpl_version,
        "cbfswarm": __version__,
    }


# --------------------------------------------------------------------------- fits


def _scaling_runs(records: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    """Circle runs at the suite's reference settings (gamma = 1 if present, single
    integrators, default sensing radius) of one filter."""
    gammas = {r["gamma_per_s"] for r in records if r["scenario"] == "circle"}
    gamma = 1.0 if 1.0 in gammas else (min(gammas) if gammas else None)
    return [
        r
        for r in records
        if r["scenario"] == "circle"
        and r["filter"] == kind
        and r["dynamics"] == "single"
        and r["gamma_per_s"] == gamma
        and "-R" not in r["variant"]
    ]


def fit_power_laws(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Fit ``t = a N^b`` to the median filter time per step of the circle runs, per
    filter (central and in-process local: time for the whole swarm's step)."""
    fits: dict[str, Any] = {}
    for kind in ("central", "local"):
        runs = [r for r in _scaling_runs(records, kind) if (r["solve_time_median_s"] or 0) > 0]
        counts = sorted({r["agents"] for r in runs})
        if len(counts) < 2:
            fits[kind] = None
            continue
        n = np.log([r["agents"] for r in runs])
        t = np.log([r["solve_time_median_s"] for r in runs])
        slope, intercept = np.polyfit(n, t, 1)
        predicted = slope * n + intercept
        total = float(np.sum((t - t.mean()) ** 2))
        fits[kind] = {
            "b": float(slope),
            "a_s": float(math.exp(intercept)),
            "r2": 1.0 - float(np.sum((t - predicted) ** 2)) / total if total > 0 else 1.0,
            "agents": counts,
            "points": len(runs),
            "gamma_per_s": runs[0]["gamma_per_s"],
        }
    return fits


# --------------------------------------------------------------------------- figures


def _new_figure(width_in: float, height_in: float) -> Figure:
    """A figure with its own Agg canvas (no pyplot, no display), as in sim/plots.py."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(figure)
    return figure


_COLOURS = {"none": "0.55", "central": "tab:blue", "local": "tab:orange", "local-mp": "tab:green"}


def _featured(
    runs: list[RunSpec], outcomes: list[_Outcome]
) -> tuple[str, dict[str, _Outcome]] | None:
    """The circle case shown in the time plots: reference settings, both filters, the
    largest N up to 32."""
    by_case: dict[str, dict[str, _Outcome]] = {}
    for spec, outcome in zip(runs, outcomes, strict=True):
        by_case.setdefault(spec.case, {})[spec.variant] = outcome
    candidates = [
        (s.agents, s.gamma_per_s == 1.0, -s.seed, s.case)
        for s in runs
        if s.scenario == "circle"
        and s.dynamics == "single"
        and s.agents <= 32
        and {"central", "local"} <= set(by_case[s.case])
    ]
    if not candidates:
        return None
    case = max(candidates, key=lambda c: (c[1], c[0], c[2]))[3]
    return case, by_case[case]


def _label(variant: str) -> str:
    """Legend text of a filter variant (``local-R0.5`` -> ``local filter, R = 0.5 m``)."""
    kind, _, radius = variant.partition("-R")
    return f"{kind} filter" + (f", sensing radius {radius} m" if radius else "")


def _write_figures(
    runs: list[RunSpec], outcomes: list[_Outcome], fits: dict[str, Any], out: Path
) -> dict[str, str]:
    """Every figure of the report; returns {name: path relative to out}."""
    try:
        import matplotlib  # noqa: F401
        import PIL  # noqa: F401
    except ImportError:
        return {}
    from cbfswarm.sim import plots

    folder = out / "figures"
    folder.mkdir(exist_ok=True)
    written: dict[str, str] = {}
    records = [o.record for o in outcomes]
    featured = _featured(runs, outcomes)
    if featured is not None:
        case, variants = featured
        series = [
            (_label(name), variants[name].trajectory)
            for name in sorted(variants, key=lambda v: (v != "central", v))
            if name not in ("none", "local-mp")
        ]
        _plot_min_distance(series, folder / "min_distance.png")
        written["min_distance"] = "figures/min_distance.png"
        # Same instants in both figures (within the shorter run), each ending at its end.
        shorter = min(variants[n].trajectory.times_s[-1] for n in ("central", "local"))
        for name in ("central", "local"):
            trajectory = variants[name].trajectory
            path = folder / f"trajectories_{name}.png"
            instants = [0.0, shorter / 3.0, 2.0 * shorter / 3.0, float(trajectory.times_s[-1])]
            plots.plot_trajectories(trajectory, path, instants)
            written[f"trajectories_{name}"] = f"figures/{path.name}"
        analysis = variants["local"].analysis
        if analysis is not None and analysis.gap_steps:
            _plot_gap(analysis, case, folder / "optimality_gap.png")
            written["optimality_gap"] = "figures/optimality_gap.png"
        written["featured_case"] = case
    if _scaling_runs(records, "central") or _scaling_runs(records, "local"):
        _plot_makespan(records, folder / "makespan_vs_n.png")
        written["makespan_vs_n"] = "figures/makespan_vs_n.png"
        _plot_solve_time(records, fits, folder / "solve_time_vs_n.png")
        written["solve_time_vs_n"] = "figures/solve_time_vs_n.png"
    return written


def _plot_min_distance(series: list[tuple[str, Trajectory]], path: Path) -> None:
    """Smallest pair distance over time, y axis zoomed on the band near Ds (the helper
    in sim/plots.py starts at 0, which flattens curves that all hug Ds)."""
    figure = _new_figure(7.5, 4.4)
    axes = figure.add_subplot()
    ds = series[0][1].safety_distance_m
    low, high = ds, ds
    styles = ["-", "-", "--", ":"]
    for index, (label, trajectory) in enumerate(series):
        distance = trajectory.min_pair_distance_per_step()
        kind = label.split(" ")[0]
        low = min(low, float(distance.min()))
        high = max(high, float(np.percentile(distance, 99)))
        done = float(trajectory.times_s[-1])
        axes.plot(
            trajectory.times_s,
            distance,
            styles[index % len(styles)],
            color=_COLOURS.get(kind) if index < 2 else "tab:green",
            linewidth=1.2,
            label=f"{label}: min {distance.min():.4f} m, run ends at {done:.0f} s",
        )
    axes.axhline(ds, color="tab:red", linestyle="--", linewidth=1.0, label=f"Ds = {ds:g} m")
    high = min(high, 4.0 * ds)
    span = max(high - low, 0.01)
    axes.set_ylim(low - 0.08 * span, high + 0.15 * span)
    axes.set_xlabel("time (s)")
    axes.set_ylabel("min pair distance (m)")
    axes.set_title(
        "Smallest centre-to-centre distance between any two robots (below the red line: "
        "closer than Ds)",
        fontsize=10,
    )
    axes.grid(True, linewidth=0.4, alpha=0.5)
    figure.legend(loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    figure.savefig(path, dpi=110)


def _plot_gap(analysis: _LocalAnalysis, case: str, path: Path) -> None:
    figure = _new_figure(7.0, 3.6)
    axes = figure.add_subplot()
    t = np.array(analysis.gap_steps) * analysis.config.dt_s
    axes.plot(
        t, analysis.cost_local, color=_COLOURS["local"], linewidth=1.2, label="local solution"
    )
    axes.plot(
        t, analysis.cost_central, color=_COLOURS["central"], linewidth=1.2, label="central optimum"
    )
    axes.set_xlabel("time (s)")
    axes.set_ylabel("Σ_i ||u_i - û_i||²  (m²/s²)")
    every = f", sampled every {analysis.gap_every} steps" if analysis.gap_every > 1 else ""
    axes.set_title(
        f"Deviation cost, local solution vs central optimum in the same states\n{case}{every}",
        fontsize=10,
    )
    axes.grid(True, linewidth=0.4, alpha=0.5)
    axes.legend(fontsize=8)
    figure.savefig(path, dpi=110)


def _plot_makespan(records: list[dict[str, Any]], path: Path) -> None:
    figure = _new_figure(6.5, 4.0)
    axes = figure.add_subplot()
    lone: dict[int, float] = {}
    unfinished = False
    for kind in ("central", "local"):
        runs = sorted(_scaling_runs(records, kind), key=lambda r: (r["agents"], r["seed"]))
        if not runs:
            continue
        counts = sorted({r["agents"] for r in runs})
        done = [(r["agents"], r["reach_time_s"]) for r in runs if r["reach_time_s"] is not None]
        open_ = [(r["agents"], r["steps"] * r["dt_s"]) for r in runs if r["reach_time_s"] is None]
        for r in runs:
            if r["lone_reach_time_s"]:
                lone[r["agents"]] = r["lone_reach_time_s"]
        means = [
            np.mean([t for n, t in done if n == c]) for c in counts if any(n == c for n, _ in done)
        ]
        axes.plot(
            [c for c in counts if any(n == c for n, _ in done)],
            means,
            "-",
            color=_COLOURS[kind],
            linewidth=1.0,
            alpha=0.7,
        )
        if done:
            axes.plot(*zip(*done, strict=True), "o", color=_COLOURS[kind], label=f"{kind} filter")
        if open_:
            unfinished = True
            axes.plot(
                *zip(*open_, strict=True),
                "o",
                markerfacecolor="none",
                color=_COLOURS[kind],
                markersize=9,
                label=f"{kind}: not all at goal by the step limit (end of run)",
            )
    if lone:
        counts = sorted(lone)
        axes.plot(
            counts, [lone[c] for c in counts], "--", color="0.4", label="lone robot (no others)"
        )
    axes.set_xscale("log", base=2)
    axes.set_xticks(sorted({r["agents"] for r in records if r["scenario"] == "circle"}))
    axes.get_xaxis().set_major_formatter("{x:g}")
    axes.set_xlabel("robots N (circle swap)")
    axes.set_ylabel("makespan: time until all at goal (s)")
    note = "; hollow: run ended first" if unfinished else ""
    axes.set_title(f"Makespan vs N (line: mean over seeds{note})", fontsize=10)
    axes.grid(True, linewidth=0.4, alpha=0.5)
    axes.legend(fontsize=8)
    figure.savefig(path, dpi=110)


def _plot_solve_time(records: list[dict[str, Any]], fits: dict[str, Any], path: Path) -> None:
    figure = _new_figure(6.5, 4.2)
    axes = figure.add_subplot()
    for kind in ("central", "local"):
        runs = [r for r in _scaling_runs(records, kind) if r["solve_time_median_s"]]
        if not runs:
            continue
        n = np.array([r["agents"] for r in runs], dtype=float)
        median = np.array([r["solve_time_median_s"] for r in runs]) * 1e3
        p99 = np.array([r["solve_time_p99_s"] for r in runs]) * 1e3
        axes.errorbar(
            n,
            median,
            yerr=[np.zeros_like(median), p99 - median],
            fmt="o",
            color=_COLOURS[kind],
            capsize=3,
            label=f"{kind}: median per step (bar to p99)",
        )
        fit = fits.get(kind)
        if fit:
            grid = np.geomspace(n.min(), n.max(), 50)
            axes.plot(
                grid,
                1e3 * fit["a_s"] * grid ** fit["b"],
                "--",
                color=_COLOURS[kind],
                label=f"{kind} fit: t ≈ {1e3 * fit['a_s']:.3g} ms · N^{fit['b']:.2f}",
            )
    mp = [r for r in records if r["filter"] == "local-mp" and r["solve_time_median_s"]]
    if mp:
        axes.plot(
            [r["agents"] for r in mp],
            [1e3 * r["solve_time_median_s"] for r in mp],
            "s",
            color=_COLOURS["local-mp"],
            label="local, one robot's QP (multi-process agents)",
        )
    axes.set_xscale("log", base=2)
    axes.set_yscale("log")
    axes.set_xticks(sorted({r["agents"] for r in records if r["scenario"] == "circle"}))
    axes.get_xaxis().set_major_formatter("{x:g}")
    axes.set_xlabel("robots N (circle swap)")
    axes.set_ylabel("filter time per control step (ms)")
    axes.set_title("Solve time for the whole swarm's step vs N (log-log)", fontsize=10)
    axes.grid(True, which="both", linewidth=0.4, alpha=0.4)
    axes.legend(fontsize=8)
    figure.savefig(path, dpi=110)


# --------------------------------------------------------------------------- tables


def _fmt(value: Any, digits: int = 3, scale: float = 1.0) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{scale * value:.{digits}f}"
    return str(value)


def _table_rows(records: list[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    header = [
        "case",
        "filter",
        "min d m",
        "coll st/pr",
        "reach x",
        "vs central",
        "dev mean/max",
        "interv %",
        "solve ms med/p99",
        "gap rel",
        "infeas/fallb",
        "short/stall",
        "rows checked / viol",
    ]
    rows = []
    for r in records:
        solve = (
            "-"
            if r["solve_time_median_s"] is None
            else f"{1e3 * r['solve_time_median_s']:.3f}/{1e3 * r['solve_time_p99_s']:.3f}"
        )
        if r["feas_steps"] is None:
            check = "-"
        else:
            check = f"{r['feas_rows_checked']} / {r['feas_violations']}"
            if r["far_rows"]:
                check += f" (far exc {r['far_rows_exceeded']})"
        rows.append(
            [
                r["case"],
                r["variant"],
                _fmt(r["min_pair_distance_m"], 3),
                f"{r['collision_steps']}/{r['collision_pairs']}",
                _fmt(r["reach_time_ratio"], 2) if r["reached_all"] else "not all",
                _fmt(r["makespan_ratio_vs_central"], 2),
                f"{r['mean_deviation_mps']:.3f}/{r['max_deviation_mps']:.3f}",
                _fmt(r["intervention_fraction"], 1, 100.0),
                solve,
                _fmt(r["gap_relative"], 3),
                f"{r['infeasible_count']}/{r['fallback_count']}",
                f"{r['robots_not_at_goal']}/{r['stalled_robots']}",
                check,
            ]
        )
    return header, rows


def format_table(records: list[dict[str, Any]]) -> str:
    """The terminal table: one line per run."""
    header, rows = _table_rows(records)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    previous = None
    for record, row in zip(records, rows, strict=True):
        if previous is not None and record["case"] != previous:
            lines.append("")
        previous = record["case"]
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    return "\n".join(lines)


def markdown_table(records: list[dict[str, Any]]) -> str:
    """The same table in Markdown."""
    header, rows = _table_rows(records)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------- report


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else math.nan


def _report(
    runs: list[RunSpec],
    records: list[dict[str, Any]],
    fits: dict[str, Any],
    figures: dict[str, str],
    meta: dict[str, Any],
) -> str:
    machine = meta["machine"]
    lines = [
        "# Centralized vs decentralized CBF filter",
        "",
        f"Generated {meta['created']} by `{meta['command'] or 'run_suite(...)'}`: "
        f"{len(records)} runs in {meta['wall_time_s']:.0f} s on {machine['cpu_model']} "
        f"({machine['cpu_usable']} usable CPUs), Python {machine['python']}, numpy "
        f"{machine['numpy']}, proxsuite {machine['proxsuite']}. Every number below is "
        "computed from `compare.json` in this folder; the metrics are defined in "
        "`docs/compare.md`.",
        "",
        "## Findings",
        "",
    ]
    lines += _feasibility_text(records)
    lines += _far_rows_text(records)
    lines += _conservativeness_text(records)
    lines += _scaling_text(records, fits)
    lines += _safety_text(records)
    lines += _mp_text(records)
    if figures:
        lines += ["## Figures", ""]
        case = figures.get("featured_case")
        if "min_distance" in figures:
            lines += [
                f"Smallest pair distance over time, {case}, both filters (dashed: Ds):",
                "",
                f"![min distance]({figures['min_distance']})",
                "",
            ]
        if "optimality_gap" in figures:
            lines += [
                f"Cost Σ||u - û||² of the local solution and of the central optimum in the "
                f"same states, {case}:",
                "",
                f"![optimality gap]({figures['optimality_gap']})",
                "",
            ]
        if "makespan_vs_n" in figures:
            lines += ["![makespan vs N](" + figures["makespan_vs_n"] + ")", ""]
        if "solve_time_vs_n" in figures:
            lines += ["![solve time vs N](" + figures["solve_time_vs_n"] + ")", ""]
        for name in ("central", "local"):
            key = f"trajectories_{name}"
            if key in figures:
                lines += [
                    f"{name.capitalize()} filter, {case}:",
                    "",
                    f"![{key}]({figures[key]})",
                    "",
                ]
    else:
        lines += ["(Figures skipped: matplotlib and pillow are not installed.)", ""]
    lines += [
        "## All runs",
        "",
        "`reach x`: makespan over a lone robot's; `vs central`: makespan over the central "
        "run of the same case; `gap rel`: Σ(cost_local - cost_central) / Σ cost_central; "
        "`short/stall`: robots not at goal at the end / of those, stopped; `rows checked / "
        "viol`: centralized rows checked against the local solution / violations.",
        "",
        markdown_table(records),
        "",
    ]
    return "\n".join(lines)


def _local(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [
        r for r in records if r["filter"] in ("local", "local-mp") and r["feas_steps"] is not None
    ]


def _feasibility_text(records: list[dict[str, Any]]) -> list[str]:
    full = [r for r in _local(records) if r["sensing_radius_m"] >= r["no_bind_radius_m"]]
    if not full:
        return []
    steps = sum(r["feas_steps"] for r in full)
    rows = sum(r["feas_rows_checked"] for r in full)
    violations = sum(r["feas_violations"] + r["feas_box_violations"] for r in full)
    exempt = sum(r["feas_rows_exempt"] for r in full)
    text = (
        f"**The local solution is feasible for the central problem.** In {len(full)} local "
        f"runs with the sensing radius at the no-bind radius, {steps} steps were checked: "
        f"at every one, the local velocities of all robots were put into every centralized "
        f"pair row that can bind ({rows} row evaluations) and the box. Violations: "
        f"**{violations}** (tolerance {ROW_TOLERANCE:g} relative; the code raises "
        "`LocalFeasibilityError` otherwise). This is what the construction predicts: a pair "
        "within the radius is seen by both robots, each keeps half the bound, and the halves "
        "add up to the full row; a pair beyond the no-bind radius has a row the box already "
        "implies. Every step of the decentralized filter therefore carries the centralized "
        "filter's guarantee (its velocities satisfy the same rows); what it gives up is "
        "optimality, measured next."
    )
    if exempt:
        text += (
            f" {exempt} row evaluations were not checked because a robot of the pair was "
            "already closer than Ds to some robot (unicycle runs: the executed motion only "
            "approximates the safe velocity), where its QP may be infeasible and it brakes."
        )
    return [text, ""]


def _far_rows_text(records: list[dict[str, Any]]) -> list[str]:
    small = [r for r in _local(records) if r["sensing_radius_m"] < r["no_bind_radius_m"]]
    if not small:
        return []
    parts = []
    for r in small:
        parts.append(
            f"{r['run_id']}: {r['far_rows_exceeded']} of {r['far_rows']} far-row evaluations "
            f"exceeded ({100 * r['far_exceeded_fraction']:.2f} %, in {r['far_steps_exceeded']} "
            f"of {r['feas_steps']} steps), by at most {r['far_max_excess_m2ps']:.4f} m²/s "
            f"(up to {100 * r['far_max_relative_excess']:.0f} % of the row's bound "
            f"gamma*kappa(h)); collisions {r['collision_steps']}, "
            f"min distance {r['min_pair_distance_m']:.4f} m"
        )
    twins = []
    for r in small:
        twin = next(
            (t for t in records if t["case"] == r["case"] and t["variant"] == "local"), None
        )
        if twin is not None and r["reach_time_ratio"] and twin["reach_time_ratio"]:
            twins.append(
                f"{r['case']} {r['reach_time_ratio']:.2f}x a lone robot against "
                f"{twin['reach_time_ratio']:.2f}x at the no-bind radius"
            )
    cheaper = [r for r in small if (r["gap_min_m2ps2"] or 0.0) < -1e-7]
    collisions = sum(r["collision_steps"] for r in small)
    radius = small[0]["sensing_radius_m"]
    safe = max(r["safe_sensing_radius_m"] for r in small)
    single = all(r["dynamics"] == "single" for r in small)
    verdict = (
        "No collision followed in any of them"
        if collisions == 0
        else f"{collisions} collision steps followed"
    )
    text = (
        f"**Sensing radius below the no-bind radius.** With R = {radius:g} m (no-bind radius "
        f"{small[0]['no_bind_radius_m']:.3f} m), rows of pairs farther apart than R are not "
        "in any robot's QP, so the local solution can exceed them: "
        + "; ".join(parts)
        + f". {verdict}: a far pair is more than R apart, and R is above the safe sensing "
        f"radius ({safe:.3f} m), so it cannot close to Ds before both robots see it and "
        "the half rows take over. Exceeding a far row only means the barrier of a distant "
        "pair decays faster than gamma allows, not that the pair gets unsafe"
        + ("." if single else " (single-integrator argument).")
    )
    if twins:
        text += " Makespan with the smaller radius: " + "; ".join(twins) + "."
    if cheaper:
        text += (
            f" In {len(cheaper)} of these runs the local cost even fell below the central "
            "optimum at some steps (most negative gap "
            f"{min(r['gap_min_m2ps2'] for r in cheaper):.4f} m²/s²), which only a point "
            "outside the central feasible set can do."
        )
    return [text, ""]


def _conservativeness_text(records: list[dict[str, Any]]) -> list[str]:
    local = [r for r in _local(records) if r["filter"] == "local" and "-R" not in r["variant"]]
    gaps = [r["gap_relative"] for r in local if r["gap_relative"] is not None]
    ratios = [r["makespan_ratio_vs_central"] for r in local if r["makespan_ratio_vs_central"]]
    if not local:
        return []
    sampled = sorted({r["gap_every"] for r in local})
    sub = [r for r in local if r["gap_every"] > 1]
    sampling = (
        "The central optimum was solved at every step"
        if not sub
        else "The central optimum was solved at every step up to 32 robots and every "
        + ", ".join(f"{r['gap_every']}th step for {r['run_id']}" for r in sub)
        + " (the central solve at large N is the expensive part)"
    )
    worst = max(local, key=lambda r: r["gap_relative"] or 0.0)
    unfinished = [r["run_id"] for r in local if not r["reached_all"]]
    lines = [
        "**How much more conservative the local filter is.** Optimality gap: over the "
        f"{len(local)} in-process local runs at the no-bind radius, the local solution's "
        "total deviation cost Σ_i ||u_i - û_i||² exceeds the central optimum for the same "
        f"states by a median {100 * _median(gaps):.1f} % (range "
        f"{100 * min(gaps):.1f} to {100 * max(gaps):.1f} %; largest in {worst['run_id']}, "
        f"mean absolute gap {worst['gap_mean_m2ps2']:.4f} m²/s², max "
        f"{worst['gap_max_m2ps2']:.4f} m²/s²). {sampling}. Each robot takes only half of "
        "every pair's bound, even when its partner could have taken more, so the velocity "
        "sets the local QPs allow are a subset of the central feasible set, and the "
        "closest point in them is farther from û."
        if gaps
        else "No optimality gap was computed.",
        "",
    ]
    del sampled
    if ratios:
        lines += [
            "Makespan (time until every robot is at its goal) of the local filter over the "
            f"central one, same case: median {_median(ratios):.2f}x, range "
            f"{min(ratios):.2f}x to {max(ratios):.2f}x over {len(ratios)} cases where both "
            "finished."
            + (
                " Not finished within the step limit (local): " + ", ".join(unfinished) + "."
                if unfinished
                else ""
            ),
            "",
        ]
    lines += _gamma_text(local)
    return lines


def _gamma_text(local: list[dict[str, Any]]) -> list[str]:
    """Gap and makespan ratio against gamma, per circle size with several gammas."""
    sentences = []
    for count in sorted({r["agents"] for r in local if r["scenario"] == "circle"}):
        runs = [
            r
            for r in local
            if r["scenario"] == "circle"
            and r["agents"] == count
            and r["dynamics"] == "single"
            and r["seed"] == 0
        ]
        gammas = sorted({r["gamma_per_s"] for r in runs})
        if len(gammas) < 2:
            continue
        parts = []
        gaps = []
        for gamma in gammas:
            r = next(r for r in runs if r["gamma_per_s"] == gamma)
            ratio = r["makespan_ratio_vs_central"]
            gaps.append(r["gap_relative"])
            parts.append(
                f"gamma = {gamma:g} 1/s (no-bind radius {r['no_bind_radius_m']:.2f} m): gap "
                f"{_fmt(r['gap_relative'], 0, 100.0)} %, makespan "
                + (f"{ratio:.2f}x" if ratio else "not finished")
            )
        text = f"circle {count}: " + "; ".join(parts)
        if all(g is not None for g in gaps):
            if all(a > b for a, b in itertools.pairwise(gaps)):
                text += " (the gap shrinks as gamma grows)"
            elif all(a < b for a, b in itertools.pairwise(gaps)):
                text += " (the gap grows with gamma)"
        sentences.append(text)
    if not sentences:
        return []
    return [
        "Effect of gamma (local vs central, same case): "
        + ". ".join(sentences)
        + ". A smaller gamma lets rows bind from farther away (the no-bind radius grows "
        "like 1/gamma), so more rows are halved; the makespan also depends on how the "
        "deadlock rule untangles the crowd, so it need not follow the gap.",
        "",
    ]


def _scaling_text(records: list[dict[str, Any]], fits: dict[str, Any]) -> list[str]:
    central, local = fits.get("central"), fits.get("local")
    if not central and not local:
        return []
    parts = []
    for name, fit in (("central", central), ("local (in-process, all robots)", local)):
        if fit:
            parts.append(
                f"{name}: t ≈ {1e3 * fit['a_s']:.3g} ms · N^**{fit['b']:.2f}** "
                f"(R² = {fit['r2']:.2f}, N = {', '.join(str(n) for n in fit['agents'])})"
            )
    largest = max(
        (r for r in _scaling_runs(records, "central")), key=lambda r: r["agents"], default=None
    )
    lines = [
        "**How solve time grows with N** (median filter time per control step for the whole "
        "swarm, circle runs, fit of t = a N^b): " + "; ".join(parts) + ".",
    ]
    if largest is not None:
        twin = next(
            (
                r
                for r in _scaling_runs(records, "local")
                if r["agents"] == largest["agents"] and r["seed"] == largest["seed"]
            ),
            None,
        )
        if twin is not None and twin["solve_time_median_s"]:
            lines[-1] += (
                f" At N = {largest['agents']} the central QP takes "
                f"{1e3 * largest['solve_time_median_s']:.2f} ms (p99 "
                f"{1e3 * largest['solve_time_p99_s']:.2f} ms) per step against "
                f"{1e3 * twin['solve_time_median_s']:.2f} ms for all {largest['agents']} local "
                "QPs together."
            )
    lines[-1] += (
        " The central QP has 2N variables and up to N(N-1)/2 rows, solved by one machine; "
        "each local QP has 2 variables and one row per neighbour that can bind, so in a "
        "deployment a robot's cost depends on how crowded its neighbourhood is, not on N. "
        "The in-process local time is all N robots' QPs in one vectorized call: its "
        "median is dominated by fixed numpy overhead at small N, and its p99 by crowded "
        "steps, where the exact 2-D solver's enumeration (cubic in a robot's rows) grows."
    )
    mp = [r for r in records if r["filter"] == "local-mp" and r["solve_time_median_s"]]
    if mp:
        lines[-1] += (
            " Measured on the multi-process agents, one robot's QP takes "
            + ", ".join(f"{1e3 * r['solve_time_median_s']:.3f} ms (N = {r['agents']})" for r in mp)
            + " at the median."
        )
    return [lines[0], ""]


def _safety_text(records: list[dict[str, Any]]) -> list[str]:
    lines = []
    none = [r for r in records if r["filter"] == "none" and r["agents"] > 1]
    if none:
        colliding = sum(1 for r in none if r["collision_steps"] > 0)
        lines.append(f"Without a filter, {colliding} of {len(none)} cases collide (reference).")
    for dynamics in ("single", "unicycle"):
        for kind in ("central", "local", "local-mp"):
            group = [r for r in records if r["filter"] == kind and r["dynamics"] == dynamics]
            if not group:
                continue
            steps = sum(r["collision_steps"] for r in group)
            worst = min(r["min_pair_distance_m"] for r in group)
            lines.append(
                f"{kind}, {dynamics}: {len(group)} runs, {steps} collision steps, smallest "
                f"distance {worst:.4f} m (Ds = 0.17 m)."
            )
    uni = [
        r
        for r in records
        if r["dynamics"] == "unicycle" and r["filter"] != "none" and r["collision_steps"]
    ]
    if uni:
        dip = 1e3 * (0.17 - min(r["min_pair_distance_m"] for r in uni))
        lines.append(
            f"With unicycles, pairs dip below Ds by up to {dip:.1f} mm under both filters: "
            "the safe planar velocity satisfies the rows (checked above for the local "
            "filter), but Algorithm 1 drives along the heading, so the executed motion only "
            "approximates it. Choose Ds with that margin."
        )
    stuck = [r for r in records if r["filter"] != "none" and r["robots_not_at_goal"]]
    if stuck:
        lines.append(
            "Robots short of their goal at the end (step limit reached): "
            + ", ".join(
                f"{r['run_id']} {r['robots_not_at_goal']} ({r['stalled_robots']} stopped)"
                for r in stuck
            )
            + "."
        )
    else:
        lines.append("Every filtered run brought every robot to its goal (no deadlock left).")
    infeasible = [r for r in records if r["fallback_count"]]
    if infeasible:
        lines.append(
            "Brake fallbacks (infeasible or failed QPs): "
            + ", ".join(f"{r['run_id']} {r['fallback_count']}" for r in infeasible)
            + (
                " (unicycle runs only: a QP can only be infeasible once a pair is closer than Ds)."
                if all(r["dynamics"] == "unicycle" for r in infeasible)
                else "."
            )
        )
    else:
        lines.append("No QP was infeasible and no solver failed (no brake fallback).")
    return ["**Safety and liveness.** " + " ".join(lines), ""]


def _mp_text(records: list[dict[str, Any]]) -> list[str]:
    mp = [r for r in records if r["filter"] == "local-mp"]
    if not mp:
        return []
    parts = []
    for r in mp:
        diff = r.get("mp_vs_inprocess_max_position_diff_m")
        parts.append(
            f"{r['run_id']}: {r['steps']} steps at {r['mp_tick_rate_hz'] or 0:.0f} ticks/s, "
            f"{r['collision_steps']} collision steps, "
            + (
                "no in-process twin"
                if diff is None
                else "trajectory identical to the in-process run"
                if diff == 0.0
                else f"max position difference to the in-process run {diff:.1e} m"
            )
        )
    return [
        "**Multi-process runs** (`cbfswarm launch --clock lockstep`, one process per robot; "
        "feasibility and gap computed from the recorded trajectory): " + "; ".join(parts) + ".",
        "",
    ]
