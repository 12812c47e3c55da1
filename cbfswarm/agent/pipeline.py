"""One robot's control step: commander -> deadlock rule -> local CBF -> motion mapper.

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
from cbfswarm.agent.controller import Commander, PController, PDController
from cbfswarm.agent.deadlock import DeadlockResolver
from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.agent.mapper import algorithm1_batch, near_identity_batch
from cbfswarm.agent.shares import AgentShares, ShareConfig, ShareStep, resolve_share_range
from cbfswarm.agent.staleness import NeighborTrust
from cbfswarm.cbf import FilterStatus
from cbfswarm.config import SwarmConfig

__all__ = [
    "RobotController",
    "StepCommand",
    "make_adaptive_filter",
    "make_agent_shares",
    "make_commander",
    "make_deadlock_resolver",
    "make_local_filter",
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
    """

    desired: FloatArray
    safe: FloatArray
    v_mps: float
    omega_radps: float
    status: FilterStatus
    solve_time_s: float
    active_rows: int
    perturbed: bool


class RobotController:
    """Stateful control step of one robot (the commander's and deadlock rule's state).

    A step is :meth:`desired` (commander and deadlock rule), a filter (the local one in
    :meth:`step`, or the coordinator's centralized QP), then :meth:`finish` (the deadlock
    rule learns the binding rows; the mapper turns the safe velocity into wheels).
    """

    def __init__(
        self,
        config: SwarmConfig,
        robot: str = "r0",
        compiled: bool | None = None,
        exact_shares: bool = True,
    ) -> None:
        self.config = config
        self.robot = robot
        self.commander = make_commander(config)
        self.resolver = make_deadlock_resolver(config, [robot])
        self.filter = make_local_filter(config, compiled)
        self.shares: AgentShares | None = None
        if config.filter == "local" and config.responsibility == "adaptive":
            self.shares = make_agent_shares(config, robot, exact_shares)
        self._held: dict[str, tuple[int, float]] = {}  # realtime: last tick's fractions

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

    def finish(
        self,
        desired: FloatArray,
        safe: FloatArray,
        heading_rad: float,
        status: FilterStatus,
        active_rows: int,
        solve_time_s: float,
        perturbed: bool,
    ) -> StepCommand:
        """Close the step: record binding rows, map the safe velocity to (v, omega)."""
        if self.resolver is not None:
            self.resolver.observe(np.array([active_rows]))
        v = omega = 0.0
        if self.config.dynamics == "unicycle":
            v_a, omega_a = map_to_unicycle(self.config, safe[None, :], np.array([heading_rad]))
            v, omega = float(v_a[0]), float(omega_a[0])
        return StepCommand(
            desired,
            safe,
            v,
            omega,
            status,
            solve_time_s,
            active_rows,
            perturbed,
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
    ) -> StepCommand:
        """A whole step with the local filter, from the robot's pose, goal and neighbours
        (optionally each neighbour's share and distance to keep, see
        :class:`cbfswarm.agent.staleness.StalenessPolicy`)."""
        desired, perturbed = self.desired(position_in_world, goal_in_world)
        result = self.filter.filter(
            position_in_world,
            desired,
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
        )
