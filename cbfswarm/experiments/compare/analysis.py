"""Analyses of a comparison run: centralized rows, optimality gap, stalls, power laws.

:func:`check_central_rows` checks one state's velocities against every centralized pair
row; :class:`LocalAnalysis` applies it at every step of a local run and samples the
optimality gap against :class:`~cbfswarm.coordinator.central_cbf.CentralFilter`;
:class:`RunOutcome` is what a finished run hands to the figures and the report;
:func:`count_stalls` counts robots short of their goal; :func:`fit_power_laws` fits
``t = a N^b`` to the solve times. Nothing here runs a simulation or writes a file.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfswarm.cbf import FilterParams, FilterStatus, no_bind_radius_m
from cbfswarm.coordinator.central_cbf import CentralFilter
from cbfswarm.errors import CbfSwarmError
from cbfswarm.sim.runner import SimConfig
from cbfswarm.sim.trajectory import Trajectory

__all__ = [
    "BOX_TOLERANCE_MPS",
    "ROW_TOLERANCE",
    "STALL_WINDOW_S",
    "LocalAnalysis",
    "LocalFeasibilityError",
    "RowCheck",
    "RunOutcome",
    "check_central_rows",
    "count_stalls",
    "fit_power_laws",
    "scaling_runs",
]

FloatArray = NDArray[np.float64]

ROW_TOLERANCE = 1e-9
"""A row counts as exceeded when ``lhs - rhs > ROW_TOLERANCE * (1 + |rhs| + ||2d|| *
(||u_i|| + ||u_j||))``: rounding of the 2-D solver (1e-12 relative) with a wide margin."""

BOX_TOLERANCE_MPS = 1e-9
STALL_WINDOW_S = 1.0
"""A robot short of its goal that moved less than the goal tolerance over this last
stretch of the run counts as stalled (stopped short)."""


class LocalFeasibilityError(CbfSwarmError, AssertionError):
    """The local solution violated a centralized pair row that it must satisfy.

    With a sensing radius at least the no-bind radius, the half-shared rows of the two
    robots of a pair add up to the centralized row (or the row is implied by the box),
    so a violation means a bug in the filter, not a property of the method.
    """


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
class LocalAnalysis:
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
        # The configured speed limit too (the disc's rows are what the local filter kept).
        self.central = CentralFilter(self.params)

    def observe(
        self, step: int, positions: FloatArray, desired: FloatArray, safe: FloatArray
    ) -> None:
        """Check step ``step`` (positions, desired and safe velocities, all (N, 2))."""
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
        """The run record's feasibility (``feas_*``, ``far_*``) and gap (``gap_*``) keys."""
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


@dataclass
class RunOutcome:
    """A finished run: its flat record of metrics, its trajectory and, for local runs,
    its analysis (what the figures and the report read)."""

    record: dict[str, Any]
    trajectory: Trajectory
    analysis: LocalAnalysis | None = None


def count_stalls(trajectory: Trajectory, config: SimConfig) -> tuple[int, int]:
    """(robots not at goal at the end, of those the ones that stopped moving)."""
    final = trajectory.positions[-1]
    short = np.linalg.norm(final - trajectory.goals, axis=1) > config.goal_tolerance_m
    window = min(len(trajectory.positions) - 1, round(STALL_WINDOW_S / config.dt_s))
    moved = np.linalg.norm(final - trajectory.positions[-1 - window], axis=1)
    stalled = short & (moved < config.goal_tolerance_m)
    return int(np.count_nonzero(short)), int(np.count_nonzero(stalled))


def scaling_runs(records: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    """Circle runs at the suite's reference settings (gamma = 1 if present, single
    integrators, default sensing radius, adaptive responsibility) of one filter."""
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
        and "-half" not in r["variant"]
    ]


def fit_power_laws(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Fit ``t = a N^b`` to the median filter time per step of the circle runs, per
    filter (central and in-process local: time for the whole swarm's step)."""
    fits: dict[str, Any] = {}
    for kind in ("central", "local"):
        runs = [r for r in scaling_runs(records, kind) if (r["solve_time_median_s"] or 0) > 0]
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
