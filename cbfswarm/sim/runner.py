"""In-process swarm simulation: commander -> CBF filter -> mapper -> dynamics, per step."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent.pipeline import (
    certify_unicycles,
    filter_points,
    make_adaptive_filter,
    make_commander,
    make_deadlock_resolver,
    make_local_filter,
    make_point_filter,
    map_to_unicycle,
    turning_of,
)
from cbfswarm.cbf import CertificateRows, FilterParams, FilterStatus, safe_sensing_radius_m
from cbfswarm.config import SwarmConfig, setting
from cbfswarm.coordinator.central_cbf import CentralFilter, filter_swarm
from cbfswarm.errors import InvalidParameterError
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.sim.world import integrate_single_integrator, integrate_unicycle, pair_distances

__all__ = ["RunMetrics", "SimConfig", "SimResult", "simulate"]

FloatArray = NDArray[np.float64]

COLLISION_TOLERANCE_M = 1e-9
"""A pair counts as colliding when closer than Ds by more than this (rounding) (m)."""


@dataclass(frozen=True)
class SimConfig(SwarmConfig):
    """Settings of one in-process run: the swarm's control configuration
    (:class:`~cbfswarm.config.SwarmConfig`) plus what only a simulated run has.

    Attributes:
        max_steps: The run stops after this many steps if goals are not all reached.
        stop_when_reached: End the run as soon as every robot has reached its goal.
    """

    max_steps: int = setting(6000, "--max-steps", "stop after this many steps", metavar="STEPS")
    stop_when_reached: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise InvalidParameterError("max_steps", self.max_steps, "must be an integer >= 1")


@dataclass(frozen=True)
class RunMetrics:
    """What a run achieved. Distances in m, times in s, velocities in m/s.

    Attributes:
        agents: N.
        steps: Control steps simulated.
        min_pair_distance_m: Smallest centre-to-centre distance over the run.
        collision_steps: Steps (states) where some pair was closer than Ds.
        collision_pairs: Distinct pairs that were ever closer than Ds.
        reached_all: Whether every robot got within the goal tolerance.
        reach_time_s: Time at which every robot was within tolerance (None if never).
        lone_reach_time_s: Time the slowest robot needs alone (same controller, no
            other robots), or None when not computed.
        reach_time_ratio: reach_time_s / lone_reach_time_s.
        agents_at_goal: Robots within tolerance at the end.
        mean_deviation_mps, max_deviation_mps: ||u - û|| over all robot-steps.
        intervention_fraction: Share of robot-steps where the filter changed û.
        solve_time_median_s, solve_time_p99_s: Filter time per step (whole swarm).
        infeasible_count: Robot-steps (local) or steps (central) with no QP solution.
        solver_failed_count: Steps where the solver failed (central).
        safe_sensing_radius_m, sensing_radius_m: Local filter's radii (None otherwise).
        deadlock_events: Times a robot was found blocked (right-hand rule triggered).
        perturbed_fraction: Share of robot-steps with a rotated desired velocity.
        deadlock_episodes: Times a robot that was not blocked became blocked (an
            episode; repeated detections while it stays blocked belong to it).
        deadlock_resolved: Episodes resolved: the robot then got ``resolved_m`` closer to
            its goal than when the episode opened (see :mod:`cbfswarm.agent.deadlock`).
        deadlock_unresolved: Episodes still open at the end of the run.
        deadlock_blocked_s: Robot-seconds spent in open episodes (s).
        deadlock_robots: Robots that were found blocked at least once.
        turned_fraction: Unicycles: share of robot-steps where the certificate's
            row-aware turn replaced the mapper's command.
        clipped_fraction: Unicycles: share of robot-steps where the certificate cut the
            speed (the clip bound).
        share_messages: Adaptive responsibility: scalars sent (one per exchange
            neighbour per tick).
        share_pair_ticks: Adaptive responsibility: pair-ticks in the exchange set
            (``share_messages / (2 share_pair_ticks)`` is messages per neighbour per tick).
        share_fallbacks: Adaptive responsibility: pair sides that took their lower end.
        max_pair_excess: Adaptive responsibility: largest ``(y_ij + y_ji - b) / (1 +
            |b|)`` over the run (<= 0: the shares never exceeded a pair's bound).
    """

    agents: int
    steps: int
    min_pair_distance_m: float
    collision_steps: int
    collision_pairs: int
    reached_all: bool
    reach_time_s: float | None
    lone_reach_time_s: float | None
    reach_time_ratio: float | None
    agents_at_goal: int
    mean_deviation_mps: float
    max_deviation_mps: float
    intervention_fraction: float
    solve_time_median_s: float
    solve_time_p99_s: float
    infeasible_count: int
    solver_failed_count: int
    safe_sensing_radius_m: float | None
    sensing_radius_m: float | None
    deadlock_events: int
    perturbed_fraction: float
    deadlock_episodes: int = 0
    deadlock_resolved: int = 0
    deadlock_unresolved: int = 0
    deadlock_blocked_s: float = 0.0
    deadlock_robots: int = 0
    turned_fraction: float = 0.0
    clipped_fraction: float = 0.0
    share_messages: int = 0
    share_pair_ticks: int = 0
    share_fallbacks: int = 0
    max_pair_excess: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (infinities become None)."""
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in asdict(self).items()
        }


@dataclass(frozen=True)
class SimResult:
    """A finished run."""

    trajectory: Trajectory
    metrics: RunMetrics
    config: SimConfig = field(repr=False)


def simulate(
    scenario: Scenario,
    config: SimConfig,
    progress: Callable[[int], None] | None = None,
    lone_baseline: bool = True,
    observer: Callable[[int, FloatArray, FloatArray, FloatArray], None] | None = None,
    stop: Callable[[int, FloatArray], bool] | None = None,
) -> SimResult:
    """Run a scenario in-process and return its trajectory and metrics.

    Args:
        scenario: Starts and goals.
        config: Filter, dynamics and parameters.
        progress: Called after each step with the step count (for a progress bar).
        observer: Called every step, before integration, as ``observer(step, positions,
            desired, safe)`` (arrays of shape (N, 2); for analyses such as comparing the
            local solution with the central optimum in the same state).
        lone_baseline: Also run every robot alone (filter ``none``) to get the lone
            reach time that ``reach_time_ratio`` compares against.
        stop: Called after each step as ``stop(steps, positions)``; the run ends early
            when it returns true (e.g. a suite's stuck detection).
    """
    count = scenario.count
    params = config.filter_params()
    positions = scenario.start_positions.astype(np.float64).copy()
    headings = scenario.start_headings.astype(np.float64).copy()
    goals = scenario.goals.astype(np.float64)
    dt = config.dt_s
    controller = make_commander(config)
    step_filter = make_step_filter(config, scenario.robot_ids)
    resolver = make_deadlock_resolver(config, scenario.robot_ids)

    positions_log = [positions.copy()]
    headings_log = [headings.copy()]
    desired_log: list[FloatArray] = []
    safe_log: list[FloatArray] = []
    solve_times: list[float] = []
    modified_total = 0
    infeasible = 0
    failed = 0
    turned = clipped = 0
    reach_step: int | None = 0 if all_reached(positions, goals, config) else None

    for step in range(config.max_steps):
        if reach_step is not None and config.stop_when_reached:
            break
        desired = controller.command_batch(positions, goals, dt)
        if resolver is not None:
            desired, _ = resolver.adjust(positions, goals, desired)
        outcome = step_filter(positions, desired, headings)
        if observer is not None:
            observer(step, positions, desired, outcome.velocities)
        if resolver is not None:
            resolver.observe(outcome.active_rows, turning_of(config, headings, outcome.velocities))
        safe = outcome.velocities
        solve_times.append(outcome.solve_time_s)
        modified_total += outcome.modified_count
        infeasible += outcome.infeasible
        failed += outcome.failed
        if config.dynamics == "single":
            positions = integrate_single_integrator(positions, safe, dt)
        else:
            v, omega = map_to_unicycle(config, safe, headings)
            # What the wheels execute, certified against each robot's own rows.
            motion = certify_unicycles(config, outcome.rows, headings, v, omega)
            turned += int(np.count_nonzero(motion.turned))
            clipped += int(np.count_nonzero(motion.clipped))
            positions, headings = integrate_unicycle(
                positions, headings, motion.v_mps, motion.omega_radps, dt
            )
        desired_log.append(desired)
        safe_log.append(safe)
        positions_log.append(positions.copy())
        headings_log.append(headings.copy())
        if reach_step is None and all_reached(positions, goals, config):
            reach_step = step + 1
        if progress is not None:
            progress(step + 1)
        if stop is not None and reach_step is None and stop(step + 1, positions):
            break

    steps = len(desired_log)
    trajectory = Trajectory(
        times_s=dt * np.arange(steps + 1, dtype=np.float64),
        positions=np.array(positions_log),
        headings_rad=np.array(headings_log),
        desired=np.array(desired_log).reshape(steps, count, 2),
        safe=np.array(safe_log).reshape(steps, count, 2),
        goals=goals.copy(),
        robot_ids=scenario.robot_ids,
        safety_distance_m=config.safety_distance_m,
        config={"scenario": scenario.name, **asdict(config)},
    )
    lone_time: float | None = None
    if lone_baseline:
        # Unfiltered robots ignore each other, so this is every robot driving alone.
        lone = simulate(scenario, replace(config, filter="none"), lone_baseline=False)
        lone_time = lone.metrics.reach_time_s
    reach_time = None if reach_step is None else reach_step * dt
    metrics = _metrics(
        trajectory,
        config,
        solve_times,
        modified_total,
        infeasible,
        failed,
        reach_time,
        lone_time,
        params,
    )
    robot_steps = max(1, steps * count)
    metrics = replace(
        metrics, turned_fraction=turned / robot_steps, clipped_fraction=clipped / robot_steps
    )
    shares = getattr(step_filter, "shares", None)
    if shares is not None:
        metrics = replace(
            metrics,
            share_messages=shares.messages,
            share_pair_ticks=shares.messages // 2,
            share_fallbacks=shares.fallbacks,
            max_pair_excess=shares.max_pair_excess if shares.messages else None,
        )
    if resolver is not None:
        metrics = replace(
            metrics,
            deadlock_events=int(resolver.events.sum()),
            perturbed_fraction=float(resolver.perturbed_steps.sum()) / max(1, steps * count),
            deadlock_episodes=int(resolver.episodes.sum()),
            deadlock_resolved=int(resolver.resolved.sum()),
            deadlock_unresolved=int(resolver.episode_open.sum()),
            deadlock_blocked_s=float(resolver.blocked_s.sum()),
            deadlock_robots=int(np.count_nonzero(resolver.events)),
        )
    return SimResult(trajectory, metrics, config)


@dataclass(frozen=True)
class _StepOutcome:
    velocities: FloatArray
    solve_time_s: float
    modified_count: int
    infeasible: int
    failed: int
    active_rows: NDArray[np.int64]
    rows: CertificateRows | None = None
    """Each robot's own rows (half rows or central shares, at the centres) when the
    configuration certifies unicycle motion."""


StepFilter = Callable[[FloatArray, FloatArray, FloatArray | None], _StepOutcome]


def make_step_filter(config: SwarmConfig, robot_ids: tuple[str, ...] | None = None) -> StepFilter:
    """One filter step over the whole swarm, as the configuration asks:
    ``step(positions, desired, headings)`` (headings: near-identity unicycles filter
    their look-ahead points; ``robot_ids``: the canonical pair order of adaptive
    responsibility, default the index order)."""
    if config.filter == "none":

        def unfiltered(
            positions: FloatArray, desired: FloatArray, headings: FloatArray | None = None
        ) -> _StepOutcome:
            return _StepOutcome(desired, 0.0, 0, 0, 0, np.zeros(len(desired), np.int64))

        return unfiltered
    if config.filter == "central":
        central = CentralFilter.from_config(config)

        def central_step(
            positions: FloatArray, desired: FloatArray, headings: FloatArray | None = None
        ) -> _StepOutcome:
            if config.certified:
                assert headings is not None, "unicycles need their headings"
                result = filter_swarm(central, config, positions, headings, desired)
            else:
                result = central.filter(positions, desired)
            return _StepOutcome(
                result.velocities,
                result.solve_time_s,
                int(np.count_nonzero(result.modified)),
                int(result.status is FilterStatus.INFEASIBLE),
                int(result.status is FilterStatus.SOLVER_FAILED),
                result.active_rows,
                result.shares,
            )

        return central_step
    if config.shares_adaptively:
        return _adaptive_step_filter(config, robot_ids)
    local = make_local_filter(config)
    planar = make_point_filter(config) if config.filters_points else local

    def local_step(
        positions: FloatArray, desired: FloatArray, headings: FloatArray | None = None
    ) -> _StepOutcome:
        points = positions
        if config.filters_points:
            assert headings is not None, "near-identity unicycles need their headings"
            points = filter_points(config, positions, headings)
        result = planar.filter_batch(points, desired)
        rows = local.certificate_rows_batch(positions) if config.certified else None
        return _StepOutcome(
            result.velocities,
            result.solve_time_s,
            int(np.count_nonzero(result.modified)),
            result.infeasible_count,
            0,
            result.active_rows,
            rows,
        )

    return local_step


def _adaptive_step_filter(config: SwarmConfig, robot_ids: tuple[str, ...] | None) -> StepFilter:
    # On the centres for either mapper: unicycles certify their chords against the
    # shares of these very rows.
    adaptive = make_adaptive_filter(config, robot_ids or None)

    def adaptive_step(
        positions: FloatArray, desired: FloatArray, headings: FloatArray | None = None
    ) -> _StepOutcome:
        result = adaptive.filter_batch(positions, desired)
        return _StepOutcome(
            result.velocities,
            result.solve_time_s,
            int(np.count_nonzero(result.modified)),
            result.infeasible_count,
            0,
            result.active_rows,
            result.share_rows if config.certified else None,
        )

    adaptive_step.shares = adaptive  # type: ignore[attr-defined]
    return adaptive_step


def all_reached(positions: FloatArray, goals: FloatArray, config: SimConfig) -> bool:
    """Whether every robot is within the goal tolerance of its goal."""
    gaps = positions - goals
    return bool(np.all(np.einsum("nk,nk->n", gaps, gaps) <= config.goal_tolerance_m**2))


def _metrics(
    trajectory: Trajectory,
    config: SimConfig,
    solve_times: list[float],
    modified_total: int,
    infeasible: int,
    failed: int,
    reach_time: float | None,
    lone_time: float | None,
    params: FilterParams,
) -> RunMetrics:
    count = trajectory.positions.shape[1]
    steps = trajectory.steps
    ds = config.safety_distance_m
    collision_steps = 0
    ever_close = np.zeros(count * (count - 1) // 2, dtype=bool)
    min_distance = math.inf
    for state in trajectory.positions:
        if count < 2:
            break
        distances = pair_distances(state)
        close = distances < ds - COLLISION_TOLERANCE_M
        collision_steps += int(close.any())
        ever_close |= close
        min_distance = min(min_distance, float(distances.min()))
    deviation = (
        np.linalg.norm(trajectory.safe - trajectory.desired, axis=2)
        if steps
        else np.zeros((0, count))
    )
    final_gap = np.linalg.norm(trajectory.positions[-1] - trajectory.goals, axis=1)
    times = np.array(solve_times) if solve_times else np.zeros(1)
    local = config.filter == "local"
    return RunMetrics(
        agents=count,
        steps=steps,
        min_pair_distance_m=min_distance,
        collision_steps=collision_steps,
        collision_pairs=int(np.count_nonzero(ever_close)),
        reached_all=reach_time is not None,
        reach_time_s=reach_time,
        lone_reach_time_s=lone_time,
        reach_time_ratio=(reach_time / lone_time) if reach_time is not None and lone_time else None,
        agents_at_goal=int(np.count_nonzero(final_gap <= config.goal_tolerance_m)),
        mean_deviation_mps=float(np.nanmean(deviation)) if np.isfinite(deviation).any() else 0.0,
        max_deviation_mps=float(np.nanmax(deviation)) if np.isfinite(deviation).any() else 0.0,
        intervention_fraction=modified_total / max(1, steps * count),
        solve_time_median_s=float(np.median(times)),
        solve_time_p99_s=float(np.percentile(times, 99)),
        infeasible_count=infeasible,
        solver_failed_count=failed,
        safe_sensing_radius_m=safe_sensing_radius_m(params, config.dt_s) if local else None,
        sensing_radius_m=config.effective_sensing_radius_m() if local else None,
        deadlock_events=0,
        perturbed_fraction=0.0,
    )


def metrics_from_trajectory(
    trajectory: Trajectory,
    config: SimConfig,
    solve_times_s: list[float],
    infeasible_count: int = 0,
    scenario: Scenario | None = None,
) -> RunMetrics:
    """Metrics of a run recorded elsewhere (the multi-process swarm's simulator).

    Args:
        trajectory: The recorded run; NaN desired or safe entries (a status that never
            arrived) count as unchanged commands.
        config: The run's settings.
        solve_times_s: Every filter solve time reported by the agents (s).
        infeasible_count: Infeasible solves the agents reported.
        scenario: If given, the lone-robot baseline is simulated for the reach ratio.
    """
    reach_time = None
    # Against the goal each robot had at each state: live goal changes count.
    gaps = np.linalg.norm(trajectory.positions - trajectory.goals_per_state(), axis=2)
    reached = np.flatnonzero(np.all(gaps <= config.goal_tolerance_m, axis=1))
    if len(reached):
        reach_time = float(trajectory.times_s[reached[0]])
    lone_time = None
    if scenario is not None:
        lone_time = simulate(
            scenario, replace(config, filter="none"), lone_baseline=False
        ).metrics.reach_time_s
    deviation = np.linalg.norm(trajectory.safe - trajectory.desired, axis=2)
    modified = int(np.count_nonzero(np.nan_to_num(deviation, nan=0.0) > 1e-9))
    return _metrics(
        trajectory,
        config,
        solve_times_s,
        modified,
        infeasible_count,
        0,
        reach_time,
        lone_time,
        config.filter_params(),
    )
