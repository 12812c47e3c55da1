"""One robot's control step: commander -> deadlock rule -> local CBF -> motion mapper
-> executed-motion certificate (unicycles, :mod:`cbfswarm.agent.certificate`).

This is the per-robot twin of the in-process simulator's batched step
(:func:`cbfswarm.sim.runner.simulate` with ``filter="local"``): the same functions on a
batch of one, so that a lockstep multi-process run reproduces the in-process trajectory.
The factories below build the parts from a :class:`~cbfswarm.config.SwarmConfig`; the
simulator builds its batched parts with the same ones.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent.adaptive_batch import AdaptiveLocalFilter
from cbfswarm.agent.certificate import (
    CertificateRows,
    CertifiedMotion,
    Execute,
    certify_motion,
    certify_motion_batch,
    certify_planar,
    robot_rows,
)
from cbfswarm.agent.controller import Commander, PController, PDController
from cbfswarm.agent.deadlock import DeadlockResolver
from cbfswarm.agent.local_cbf import DEFAULT_RESPONSIBILITY, LocalFilter, LocalFilterResult
from cbfswarm.agent.mapper import algorithm1_batch, executed_by_wheels_batch, near_identity_batch
from cbfswarm.agent.shares import AgentShares, ShareConfig, ShareStep, resolve_share_range
from cbfswarm.agent.staleness import NeighborTrust
from cbfswarm.cbf import FilterParams, FilterStatus, look_ahead_points, no_bind_radius_m
from cbfswarm.config import SwarmConfig

__all__ = [
    "RobotController",
    "StepCommand",
    "certify_unicycles",
    "default_execute",
    "filter_points",
    "make_adaptive_filter",
    "make_agent_shares",
    "make_commander",
    "make_deadlock_resolver",
    "make_local_filter",
    "make_point_filter",
    "make_share_config",
    "map_to_unicycle",
]

FloatArray = NDArray[np.float64]


def make_commander(config: SwarmConfig) -> Commander:
    """The velocity commander the configuration asks for (P or PD)."""
    if config.controller == "p":
        return PController(config.gain_p_per_s, config.max_speed_mps)
    return PDController(config.gain_p_per_s, config.gain_d, config.max_speed_mps)


def make_local_filter(config: SwarmConfig, compiled: bool | None = None) -> LocalFilter:
    """The decentralized filter of the configuration (``compiled``: numba kernels)."""
    return LocalFilter(
        config.safety_distance_m,
        config.gamma_per_s,
        config.max_speed_mps,
        config.effective_sensing_radius_m(),
        config.class_k,
        compiled=compiled,
        speed_limit=config.speed_limit,
    )


def make_share_config(config: SwarmConfig, exact: bool) -> ShareConfig:
    """Adaptive responsibility's settings (``exact``: see
    :func:`cbfswarm.agent.shares.resolve_share_range`)."""
    return ShareConfig(resolve_share_range(config, exact))


def make_adaptive_filter(
    config: SwarmConfig,
    robot_ids: tuple[str, ...] | list[str] | None = None,
    compiled: bool | None = None,
) -> AdaptiveLocalFilter:
    """The in-process (batched) filter with adaptive responsibility (exact shared data)."""
    return AdaptiveLocalFilter(
        config.filter_params(),
        config.dt_s,
        make_share_config(config, exact=True),
        config.effective_sensing_radius_m(),
        robot_ids,
        compiled,
    )


def make_agent_shares(config: SwarmConfig, robot: str, exact: bool) -> AgentShares:
    """One robot's adaptive responsibility (the agent's twin of the batched filter)."""
    return AgentShares(
        robot,
        config.filter_params(),
        make_share_config(config, exact),
        config.dt_s,
        config.effective_sensing_radius_m(),
    )


def make_point_filter(config: SwarmConfig, compiled: bool | None = None) -> LocalFilter:
    """The decentralized filter the planar step runs: on the centres (the one of
    :func:`make_local_filter`), or on the near-identity look-ahead points at
    :meth:`~cbfswarm.config.SwarmConfig.filter_safety_distance_m` (its sensing radius,
    unless set, the no-bind radius at that distance)."""
    if not config.filters_points:
        return make_local_filter(config, compiled)
    distance = config.filter_safety_distance_m()
    params = config.filter_params()
    sensing = config.sensing_radius_m
    if sensing is None:
        sensing = no_bind_radius_m(
            FilterParams(distance, params.gamma_per_s, params.max_speed_mps, params.class_k)
        )
    return LocalFilter(
        distance,
        config.gamma_per_s,
        config.max_speed_mps,
        sensing,
        config.class_k,
        compiled=compiled,
    )


def filter_points(
    config: SwarmConfig, positions: FloatArray, headings_rad: FloatArray
) -> FloatArray:
    """What the planar filter keeps apart: the look-ahead points (near-identity with the
    certificate) or the centres."""
    if not config.filters_points:
        return positions
    return look_ahead_points(positions, headings_rad, config.projection_distance_m)


def default_execute(v_mps: FloatArray, omega_radps: FloatArray) -> tuple[FloatArray, FloatArray]:
    """What wheels with Duckietown's default calibration execute (the simulated robots)."""
    return executed_by_wheels_batch(v_mps, omega_radps)


def certify_unicycles(
    config: SwarmConfig,
    rows: CertificateRows | None,
    headings_rad: FloatArray,
    v_mps: FloatArray,
    omega_radps: FloatArray,
    execute: Execute = default_execute,
) -> CertifiedMotion:
    """The configured certificate over N robots' mapped commands: what their wheels
    execute, certified against ``rows`` (``None``, or ``certificate="none"``: executed
    only, uncertified)."""
    if rows is None or not config.certified:
        v, omega = execute(np.asarray(v_mps, dtype=np.float64), np.asarray(omega_radps))
        unchanged = np.zeros(len(v), dtype=bool)
        return CertifiedMotion(v, omega, unchanged, unchanged.copy())
    return certify_motion_batch(
        rows,
        headings_rad,
        v_mps,
        omega_radps,
        config.dt_s,
        turn=config.certificate == "turn",
        omega_max_radps=config.omega_max_radps,
        execute=execute,
    )


def make_deadlock_resolver(
    config: SwarmConfig, robot_ids: tuple[str, ...] | list[str]
) -> DeadlockResolver | None:
    """The deadlock rule for ``robot_ids`` (None with ``deadlock="none"``)."""
    if config.deadlock != "right_hand":
        return None
    return DeadlockResolver(len(robot_ids), config.dt_s, robot_ids=list(robot_ids))


def map_to_unicycle(
    config: SwarmConfig, safe: FloatArray, headings_rad: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(v, omega) of N robots for (N, 2) planar velocities: the configured mapper, then
    the turn-rate limit."""
    if config.mapper == "algorithm1":
        v, omega = algorithm1_batch(safe, headings_rad, config.mapper_config())
    else:
        v, omega = near_identity_batch(safe, headings_rad, config.projection_distance_m)
    limit = config.omega_max_radps
    return v, np.clip(omega, -limit, limit)


@dataclass(frozen=True)
class StepCommand:
    """What one control step decided.

    Attributes:
        desired: (2,) desired velocity after the deadlock rule (m/s, world frame).
        safe: (2,) filtered velocity (m/s, world frame).
        v_mps, omega_radps: Unicycle command (zero v and omega for single integrators).
        status: The filter's outcome.
        solve_time_s: The filter's solve time (s).
        active_rows: Binding rows of this robot at the solution.
        perturbed: Whether the deadlock rule rotated the desired velocity.
        turned: The certificate's row-aware turn replaced the mapper's command.
        clipped: The certificate cut the speed (or scaled a planar velocity).
    """

    desired: FloatArray
    safe: FloatArray
    v_mps: float
    omega_radps: float
    status: FilterStatus
    solve_time_s: float
    active_rows: int
    perturbed: bool
    turned: bool = False
    clipped: bool = False


class RobotController:
    """Stateful control step of one robot (the commander's and deadlock rule's state).

    A step is :meth:`desired` (commander and deadlock rule), a filter (the local one in
    :meth:`step`, or the coordinator's centralized QP), then :meth:`finish` (the deadlock
    rule learns the binding rows; the mapper turns the safe velocity into wheels; a
    unicycle's command is certified against the robot's own rows, on what its wheels
    execute).

    Args:
        config: The swarm's configuration.
        robot: This robot's id.
        compiled: Numba kernels for the filter (``None``: when installed).
        execute: What this robot's wheels execute for ``(v, omega)`` (its driver's
            :meth:`~cbfswarm.agent.drivers.base.WheelDriver.executed`); default:
            Duckietown's default calibration, as the simulator's robots.
    """

    def __init__(
        self,
        config: SwarmConfig,
        robot: str = "r0",
        compiled: bool | None = None,
        execute: Execute = default_execute,
        exact_shares: bool = True,
    ) -> None:
        self.config = config
        self.robot = robot
        self.commander = make_commander(config)
        self.resolver = make_deadlock_resolver(config, [robot])
        self.filter = make_local_filter(config, compiled)
        """The filter at the centres (Ds): its rows are what the certificate keeps."""
        self.point_filter = (
            make_point_filter(config, compiled) if config.filters_points else self.filter
        )
        self.execute = execute
        self.shares: AgentShares | None = None
        if config.shares_adaptively:
            self.shares = make_agent_shares(config, robot, exact_shares)
        self._held: dict[str, tuple[int, float]] = {}  # realtime: last tick's fractions

    def warm_up(self) -> None:
        """Run the stateless parts of a step once on a made-up state (filters,
        certificate), so that the first real step does not pay for first calls
        (compiled kernels, lazy imports); the commander and deadlock rule are untouched."""
        neighbor = np.array([[1.0, 0.0]])
        self.filter.filter(np.zeros(2), np.full(2, 0.1), neighbor)
        self.point_filter.filter(np.zeros(2), np.full(2, 0.1), neighbor)
        if self.config.certified:
            certify_motion(
                self.own_rows(np.zeros(2), neighbor),
                0.0,
                0.1,
                1.0,
                self.config.dt_s,
                turn=True,
                omega_max_radps=self.config.omega_max_radps,
                execute=self.execute,
            )

    @property
    def deadlock_events(self) -> int:
        """Times the deadlock rule found this robot blocked."""
        return 0 if self.resolver is None else int(self.resolver.events[0])

    def new_goal(self) -> None:
        """Forget progress history (the deadlock rule restarts for the new goal)."""
        if self.resolver is not None:
            self.resolver.reset()
        self.commander.reset()

    def desired(
        self, position_in_world: FloatArray, goal_in_world: FloatArray
    ) -> tuple[FloatArray, bool]:
        """Desired velocity (m/s) toward the goal, after the deadlock rule; and whether
        the rule rotated it."""
        position = position_in_world.reshape(1, 2)
        goal = goal_in_world.reshape(1, 2)
        desired = self.commander.command_batch(position, goal, self.config.dt_s)
        if self.resolver is None:
            return desired[0], False
        adjusted, rotated = self.resolver.adjust(position, goal, desired)
        return adjusted[0], bool(rotated[0])

    def own_rows(
        self,
        position_in_world: FloatArray,
        neighbor_positions: FloatArray,
        responsibility: FloatArray | None = None,
        safety_distance_m: FloatArray | None = None,
        neighbor_speed_mps: FloatArray | None = None,
    ) -> CertificateRows:
        """This robot's own half rows at its centre (the local filter's, with the
        stale-data rule's shares, distances and speed bounds): what its executed motion
        is certified against whenever it cannot use shares of a common central solve."""
        neighbors = np.asarray(neighbor_positions, dtype=np.float64).reshape(-1, 2)
        share = (
            np.full(len(neighbors), DEFAULT_RESPONSIBILITY)
            if responsibility is None
            else np.asarray(responsibility, dtype=np.float64)
        )
        A, b, _ = self.filter.rows(
            np.asarray(position_in_world, dtype=np.float64),
            neighbors,
            share,
            safety_distance_m,
            neighbor_speed_mps,
        )
        return robot_rows(A, b, self.config.max_speed_mps)

    def finish(
        self,
        desired: FloatArray,
        safe: FloatArray,
        heading_rad: float,
        status: FilterStatus,
        active_rows: int,
        solve_time_s: float,
        perturbed: bool,
        rows: CertificateRows | None = None,
    ) -> StepCommand:
        """Close the step: record binding rows, map the safe velocity to (v, omega) and
        certify what the wheels execute against ``rows`` (this robot's own rows).

        Unicycles: ``rows`` is required with a certificate and a filter (``None``: the
        command is only executed, as with ``certificate="none"`` or no filter). Single
        integrators: with ``rows`` the planar velocity is scaled into them (a velocity
        the robot's own filter did not compute); without, it is used as is.
        """
        if self.resolver is not None:
            self.resolver.observe(np.array([active_rows]))
        v = omega = 0.0
        turned = clipped = False
        if self.config.dynamics == "unicycle":
            v_a, omega_a = map_to_unicycle(self.config, safe[None, :], np.array([heading_rad]))
            if self.config.certified and self.config.filter != "none":
                if rows is None:
                    raise ValueError("a certified unicycle step needs the robot's rows")
                command = certify_motion(
                    rows,
                    heading_rad,
                    float(v_a[0]),
                    float(omega_a[0]),
                    self.config.dt_s,
                    turn=self.config.certificate == "turn",
                    omega_max_radps=self.config.omega_max_radps,
                    execute=self.execute,
                )
                v, omega = command.v_mps, command.omega_radps
                turned, clipped = command.turned, command.clipped
            else:
                v_e, omega_e = self.execute(v_a, omega_a)
                v, omega = float(v_e[0]), float(omega_e[0])
        elif rows is not None:
            safe, clipped = certify_planar(rows, safe)
        return StepCommand(
            desired,
            safe,
            v,
            omega,
            status,
            solve_time_s,
            active_rows,
            perturbed,
            turned,
            clipped,
        )

    def step_shared(
        self,
        tick: int,
        position_in_world: FloatArray,
        heading_rad: float,
        goal_in_world: FloatArray,
        neighbor_ids: tuple[str, ...],
        neighbor_positions: FloatArray,
        claims: Mapping[str, tuple[int, float]],
        trust: NeighborTrust | None = None,
        lockstep: bool = True,
    ) -> tuple[StepCommand, ShareStep]:
        """A whole step with adaptive responsibility (:mod:`cbfswarm.agent.shares`).

        Neighbours ``trust`` calls uncooperative get the existing full-responsibility
        rows; the others share their rows. In lockstep the shares are the executed
        bounds (the batched filter's twin). In realtime the shares become
        responsibilities ``y / b`` in [0, 1] (zero range), each the smaller of this
        tick's and the previous tick's (so two commands one tick apart still add up to
        at most the pair's row), and go through the stale-data rule's inflated rows
        like the half-shared filter's.
        """
        assert self.shares is not None, "step_shared needs responsibility adaptive"
        if not lockstep and self.shares.last_tick is not None and tick <= self.shares.last_tick:
            # A realtime step on a tick already stepped on: its messages are out, so the
            # split stays the one already taken (held fractions, no new messages).
            held = {robot: f for robot, (_, f) in self._held.items()}
            far = np.linalg.norm(neighbor_positions - position_in_world, axis=1) > (
                self.shares.radius_m
            )  # beyond the exchange radius: the half split, no row can bind
            shares = np.array(
                [0.5 if far[k] else held.get(robot, 0.0) for k, robot in enumerate(neighbor_ids)]
            )
            if trust is not None:
                shares = np.where(trust.uncooperative, trust.responsibility, shares)
            command = self.step(
                position_in_world,
                heading_rad,
                goal_in_world,
                neighbor_positions,
                shares,
                None if trust is None else trust.safety_distance_m,
                None if trust is None else trust.neighbor_speed_mps,
            )
            return command, ShareStep(
                command.safe, command.safe, command.status, 0, command.active_rows, (), {}
            )
        started = time.perf_counter()
        desired, perturbed = self.desired(position_in_world, goal_in_world)
        cooperative = (
            np.ones(len(neighbor_ids), dtype=bool)
            if trust is None
            else ~np.asarray(trust.uncooperative, dtype=bool)
        )
        sharing = {
            robot: neighbor_positions[k] for k, robot in enumerate(neighbor_ids) if cooperative[k]
        }
        alone = np.flatnonzero(~cooperative)
        extra = None
        if len(alone) and trust is not None:
            A, b, _ = self.filter.rows(
                position_in_world,
                neighbor_positions[alone],
                trust.responsibility[alone],
                trust.safety_distance_m[alone],
                trust.neighbor_speed_mps[alone],
            )
            extra = (A, b)
        shared = self.shares.step(tick, position_in_world, desired, sharing, claims, extra)
        if lockstep:
            safe, status, blocked = shared.velocity, shared.status, shared.blocked
        else:
            safe, status, blocked = self._realtime_shares(
                tick, position_in_world, desired, shared, neighbor_ids, neighbor_positions, trust
            )
        command = self.finish(
            desired,
            safe,
            heading_rad,
            status,
            blocked,
            time.perf_counter() - started,
            perturbed,
        )
        return command, shared

    def _realtime_shares(
        self,
        tick: int,
        position: FloatArray,
        desired: FloatArray,
        shared: ShareStep,
        neighbor_ids: tuple[str, ...],
        neighbor_positions: FloatArray,
        trust: NeighborTrust | None,
    ) -> tuple[FloatArray, FilterStatus, int]:
        count = len(neighbor_ids)
        responsibility = (
            np.full(count, 0.5) if trust is None else np.array(trust.responsibility, dtype=float)
        )
        held: dict[str, tuple[int, float]] = {}
        for k, robot in enumerate(neighbor_ids):
            pair = shared.pairs.get(robot)
            if pair is None or (trust is not None and trust.uncooperative[k]):
                continue
            fraction = 0.5 if pair.bound <= 0.0 else min(max(pair.share / pair.bound, 0.0), 1.0)
            held[robot] = (tick, fraction)
            before = self._held.get(robot)
            if before is not None and before[0] == tick - 1:
                fraction = min(fraction, before[1])
            responsibility[k] = fraction
        self._held = held
        distances = None if trust is None else trust.safety_distance_m
        speeds = None if trust is None else trust.neighbor_speed_mps
        result = self.filter.filter(
            position, shared.plan, neighbor_positions, responsibility, distances, speeds
        )
        A, b, _ = self.filter.rows(
            position,
            neighbor_positions,
            responsibility,
            distances,
            speeds,
        )
        held_back = int(np.count_nonzero(A @ desired > b))
        return result.velocity, result.status, max(len(result.active_neighbors), held_back)

    def step(
        self,
        position_in_world: FloatArray,
        heading_rad: float,
        goal_in_world: FloatArray,
        neighbor_positions: FloatArray,
        responsibility: FloatArray | None = None,
        safety_distance_m: FloatArray | None = None,
        neighbor_speed_mps: FloatArray | None = None,
        neighbor_headings_rad: FloatArray | None = None,
    ) -> StepCommand:
        """A whole step with the local filter, from the robot's pose, goal and neighbours
        (optionally each neighbour's share and distance to keep, see
        :class:`cbfswarm.agent.staleness.StalenessPolicy`; near-identity unicycles also
        need the neighbours' headings, for their look-ahead points)."""
        desired, perturbed = self.desired(position_in_world, goal_in_world)
        rows = None
        if self.config.filters_points:
            result = self._filter_points(
                position_in_world,
                heading_rad,
                desired,
                neighbor_positions,
                neighbor_headings_rad,
                responsibility,
                safety_distance_m,
                neighbor_speed_mps,
            )
        else:
            result = self.filter.filter(
                position_in_world,
                desired,
                neighbor_positions,
                responsibility,
                safety_distance_m,
                neighbor_speed_mps,
            )
        if self.config.certified:
            rows = self.own_rows(
                position_in_world,
                neighbor_positions,
                responsibility,
                safety_distance_m,
                neighbor_speed_mps,
            )
        return self.finish(
            desired,
            result.velocity,
            heading_rad,
            result.status,
            len(result.active_neighbors),
            result.solve_time_s,
            perturbed,
            rows,
        )

    def _filter_points(
        self,
        position: FloatArray,
        heading_rad: float,
        desired: FloatArray,
        neighbor_positions: FloatArray,
        neighbor_headings_rad: FloatArray | None,
        responsibility: FloatArray | None,
        safety_distance_m: FloatArray | None,
        neighbor_speed_mps: FloatArray | None,
    ) -> LocalFilterResult:
        """The local filter on the look-ahead points (near-identity): the same shares
        and stale-data inflation, on top of the points' distance."""
        neighbors = np.asarray(neighbor_positions, dtype=np.float64).reshape(-1, 2)
        if neighbor_headings_rad is None:
            raise ValueError("near-identity needs the neighbours' headings")
        own_point = filter_points(self.config, position.reshape(1, 2), np.array([heading_rad]))
        points = filter_points(self.config, neighbors, np.asarray(neighbor_headings_rad))
        distances = None
        if safety_distance_m is not None:
            # The stale-data inflation, carried over onto the points' distance.
            distances = (
                np.asarray(safety_distance_m)
                - self.config.safety_distance_m
                + self.point_filter.params.safety_distance_m
            )
        return self.point_filter.filter(
            own_point[0], desired, points, responsibility, distances, neighbor_speed_mps
        )
