"""One robot's control step: commander -> deadlock rule -> local CBF -> motion mapper
-> executed-motion certificate (unicycles, :mod:`cbfswarm.agent.certificate`).

This is the per-robot twin of the in-process simulator's batched step
(:func:`cbfswarm.sim.runner.simulate` with ``filter="local"``): the same functions on a
batch of one, so that a lockstep multi-process run reproduces the in-process trajectory.
The parts come from :mod:`cbfswarm.agent.parts` (factories over a
:class:`~cbfswarm.config.SwarmConfig`), which the simulator builds its batched parts with
too; they are re-exported here.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent.certificate import Execute, certify_motion, certify_planar
from cbfswarm.agent.local_cbf import LocalFilterResult
from cbfswarm.agent.parts import (
    certify_unicycles,
    default_execute,
    filter_points,
    make_adaptive_filter,
    make_agent_shares,
    make_commander,
    make_deadlock_resolver,
    make_local_filter,
    make_point_filter,
    make_share_config,
    map_to_unicycle,
    turning_of,
)
from cbfswarm.agent.rows import RobotRows, RowTerms
from cbfswarm.agent.shares import AgentShares, ShareStep
from cbfswarm.agent.staleness import NeighborTrust
from cbfswarm.cbf import FilterStatus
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
    "turning_of",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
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
        rows: The rows the command keeps (at the robot's centre): the very object the
            filter solved and the certificate certified against; ``None`` without
            rows (no filter, or braking without a solve).
    """

    desired: FloatArray
    safe: FloatArray
    v_mps: float = 0.0
    omega_radps: float = 0.0
    status: FilterStatus
    solve_time_s: float = 0.0
    active_rows: int = 0
    perturbed: bool = False
    turned: bool = False
    clipped: bool = False
    rows: RobotRows | None = None


class RobotController:
    """Stateful control step of one robot (the commander's and deadlock rule's state).

    A step is :meth:`desired` (commander and deadlock rule), then the robot's rows are
    built once (:meth:`LocalFilter.build`, or :meth:`centre_rows`) and solved (the local
    filter in :meth:`step`, or the coordinator's centralized QP), then :meth:`finish`
    (the deadlock rule learns the binding rows; the mapper turns the safe velocity into
    wheels; a unicycle's command is certified against those same rows, on what its
    wheels execute).

    Args:
        config: The swarm's configuration.
        robot: This robot's id.
        compiled: Numba kernels for the filter (``None``: when installed).
        execute: What this robot's wheels execute for ``(v, omega)`` (its driver's
            :meth:`~cbfswarm.agent.runtime.drivers.base.WheelDriver.executed`); default:
            Duckietown's default calibration, as the simulator's robots.
        exact_shares: Adaptive responsibility's data are exact (lockstep without
            faults: :func:`~cbfswarm.agent.shares.resolve_share_range`).
        window_s: How long one command may act (s): ``dt`` (``None``) in lockstep, the
            hold time in realtime (:meth:`~cbfswarm.config.SwarmConfig.window_s`). A
            unicycle's command is certified over one step (turn and clip) and, when the
            window is longer, clipped over the window too.
    """

    def __init__(
        self,
        config: SwarmConfig,
        robot: str = "r0",
        compiled: bool | None = None,
        execute: Execute = default_execute,
        exact_shares: bool = True,
        window_s: float | None = None,
    ) -> None:
        self.config = config
        self.robot = robot
        self.window_s = config.dt_s if window_s is None else window_s
        """How long one command acts (s): the certificate's horizon."""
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
                self.centre_rows(np.zeros(2), neighbor).certificate(),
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

    def centre_rows(
        self,
        position_in_world: FloatArray,
        neighbor_positions: FloatArray,
        terms: RowTerms | None = None,
    ) -> RobotRows:
        """This robot's own rows at its centre (the local filter's, with the stale-data
        rule's ``terms``): what its executed motion is certified against whenever it
        cannot use shares of a common central solve."""
        return self.filter.build(position_in_world, neighbor_positions, terms)

    def finish(
        self,
        *,
        desired: FloatArray,
        safe: FloatArray,
        heading_rad: float,
        status: FilterStatus,
        active_rows: int,
        solve_time_s: float,
        perturbed: bool,
        rows: RobotRows | None = None,
    ) -> StepCommand:
        """Close the step: record binding rows, map the safe velocity to (v, omega) and
        certify what the wheels execute against ``rows`` (this robot's own rows).

        Unicycles: ``rows`` is required with a certificate and a filter (``None``: the
        command is only executed, as with ``certificate="none"`` or no filter). Single
        integrators: with ``rows`` the planar velocity is scaled into them (a velocity
        the robot's own filter did not compute); without, it is used as is.
        """
        if self.resolver is not None:
            turning = turning_of(self.config, np.array([heading_rad]), safe.reshape(1, 2))
            self.resolver.observe(np.array([active_rows]), turning)
        v = omega = 0.0
        turned = clipped = False
        if self.config.dynamics == "unicycle":
            v_a, omega_a = map_to_unicycle(self.config, safe[None, :], np.array([heading_rad]))
            if self.config.certified and self.config.filter != "none":
                if rows is None:
                    raise ValueError("a certified unicycle step needs the robot's rows")
                certificate = rows.certificate()
                command = certify_motion(
                    certificate,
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
                if self.window_s > self.config.dt_s:
                    # Realtime: the command may act for its whole hold time. Clipping v
                    # toward 0 along that longer chord keeps the one-step chord valid
                    # (both speed intervals contain 0 and the one-step v).
                    held = certify_motion(
                        certificate,
                        heading_rad,
                        v,
                        omega,
                        self.window_s,
                        turn=False,
                        omega_max_radps=self.config.omega_max_radps,
                        execute=self.execute,
                    )
                    v, omega = held.v_mps, held.omega_radps
                    clipped = clipped or held.clipped
            else:
                v_e, omega_e = self.execute(v_a, omega_a)
                v, omega = float(v_e[0]), float(omega_e[0])
        elif rows is not None:
            safe, clipped = certify_planar(rows.certificate(), safe)
        return StepCommand(
            desired=desired,
            safe=safe,
            v_mps=v,
            omega_radps=omega,
            status=status,
            solve_time_s=solve_time_s,
            active_rows=active_rows,
            perturbed=perturbed,
            turned=turned,
            clipped=clipped,
            rows=rows,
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
        count = len(neighbor_ids)
        terms = RowTerms.uniform(count) if trust is None else trust.terms
        uncooperative = (
            np.zeros(count, dtype=bool)
            if trust is None
            else np.asarray(trust.uncooperative, dtype=bool)
        )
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
            shares = np.where(uncooperative, terms.responsibility, shares)
            command = self.step(
                position_in_world,
                heading_rad,
                goal_in_world,
                neighbor_positions,
                terms.with_responsibility(shares),
            )
            assert command.rows is not None
            return command, ShareStep(
                command.safe,
                command.safe,
                command.status,
                command.rows,
                command.active_rows,
                (),
                {},
            )
        started = time.perf_counter()
        desired, perturbed = self.desired(position_in_world, goal_in_world)
        sharing = {
            robot: neighbor_positions[k]
            for k, robot in enumerate(neighbor_ids)
            if not uncooperative[k]
        }
        alone_index = np.flatnonzero(uncooperative)
        alone = None
        if len(alone_index):
            alone = self.filter.build(
                position_in_world, neighbor_positions[alone_index], terms.take(alone_index)
            )
        shared = self.shares.step(tick, position_in_world, desired, sharing, claims, alone)
        in_order = _in_caller_order(
            shared.rows,
            sorted(sharing),
            neighbor_ids,
            alone_index,
            0 if alone is None else alone.count,
        )
        shared = replace(shared, rows=in_order)
        if lockstep:
            safe, status, blocked, rows = shared.velocity, shared.status, shared.blocked, None
        else:
            safe, status, blocked, rows = self._realtime_shares(
                tick,
                position_in_world,
                desired,
                shared,
                neighbor_ids,
                neighbor_positions,
                terms,
                uncooperative,
            )
        rows = shared.rows if rows is None else rows
        command = self.finish(
            desired=desired,
            safe=safe,
            heading_rad=heading_rad,
            status=status,
            active_rows=blocked,
            solve_time_s=time.perf_counter() - started,
            perturbed=perturbed,
            # A unicycle certifies its chord against its own shares (they sum to at
            # most each pair's row); a single integrator keeps the QP's solution.
            rows=rows if self.config.certified else None,
        )
        return replace(command, rows=rows), shared

    def _realtime_shares(
        self,
        tick: int,
        position: FloatArray,
        desired: FloatArray,
        shared: ShareStep,
        neighbor_ids: tuple[str, ...],
        neighbor_positions: FloatArray,
        terms: RowTerms,
        uncooperative: NDArray[np.bool_],
    ) -> tuple[FloatArray, FilterStatus, int, RobotRows]:
        responsibility = np.array(terms.responsibility, dtype=float)
        held: dict[str, tuple[int, float]] = {}
        for k, robot in enumerate(neighbor_ids):
            pair = shared.pairs.get(robot)
            if pair is None or uncooperative[k]:
                continue
            fraction = 0.5 if pair.bound <= 0.0 else min(max(pair.share / pair.bound, 0.0), 1.0)
            held[robot] = (tick, fraction)
            before = self._held.get(robot)
            if before is not None and before[0] == tick - 1:
                fraction = min(fraction, before[1])
            responsibility[k] = fraction
        self._held = held
        rows = self.filter.build(
            position, neighbor_positions, terms.with_responsibility(responsibility)
        )
        result = self.filter.solve(rows, shared.plan)
        held_back = int(np.count_nonzero(rows.violated(desired)))
        return result.velocity, result.status, max(len(result.active_neighbors), held_back), rows

    def step(
        self,
        position_in_world: FloatArray,
        heading_rad: float,
        goal_in_world: FloatArray,
        neighbor_positions: FloatArray,
        terms: RowTerms | None = None,
        neighbor_headings_rad: FloatArray | None = None,
    ) -> StepCommand:
        """A whole step with the local filter, from the robot's pose, goal and neighbours
        (optionally each neighbour's share, distance to keep and speed bound,
        :class:`~cbfswarm.agent.rows.RowTerms`, e.g. the stale-data rule's
        :attr:`~cbfswarm.agent.staleness.NeighborTrust.terms`; near-identity unicycles
        also need the neighbours' headings, for their look-ahead points).

        The rows at the centre are built once: the filter solves them (on the centres)
        and the certificate certifies against that very object. Near-identity filters
        the look-ahead points (rows of their own) and certifies the centres' rows.
        """
        desired, perturbed = self.desired(position_in_world, goal_in_world)
        centre = self.filter.build(position_in_world, neighbor_positions, terms)
        if self.config.filters_points:
            result = self._filter_points(
                position_in_world,
                heading_rad,
                desired,
                neighbor_positions,
                neighbor_headings_rad,
                terms,
            )
        else:
            result = self.filter.solve(centre, desired)
        command = self.finish(
            desired=desired,
            safe=result.velocity,
            heading_rad=heading_rad,
            status=result.status,
            active_rows=len(result.active_neighbors),
            solve_time_s=result.solve_time_s,
            perturbed=perturbed,
            # Single integrators keep the filter's own solution as it is.
            rows=centre if self.config.certified else None,
        )
        return command if command.rows is centre else replace(command, rows=centre)

    def _filter_points(
        self,
        position: FloatArray,
        heading_rad: float,
        desired: FloatArray,
        neighbor_positions: FloatArray,
        neighbor_headings_rad: FloatArray | None,
        terms: RowTerms | None,
    ) -> LocalFilterResult:
        """The local filter on the look-ahead points (near-identity): the same shares
        and stale-data inflation, on top of the points' distance."""
        neighbors = np.asarray(neighbor_positions, dtype=np.float64).reshape(-1, 2)
        if neighbor_headings_rad is None:
            raise ValueError("near-identity needs the neighbours' headings")
        own_point = filter_points(self.config, position.reshape(1, 2), np.array([heading_rad]))
        points = filter_points(self.config, neighbors, np.asarray(neighbor_headings_rad))
        point_terms = terms
        if terms is not None and terms.safety_distance_m is not None:
            # The stale-data inflation, carried over onto the points' distance.
            point_terms = replace(
                terms,
                safety_distance_m=np.asarray(terms.safety_distance_m)
                - self.config.safety_distance_m
                + self.point_filter.params.safety_distance_m,
            )
        return self.point_filter.solve(
            self.point_filter.build(own_point[0], points, point_terms), desired
        )


def _in_caller_order(
    rows: RobotRows,
    sharing: list[str],
    neighbor_ids: tuple[str, ...],
    alone_index: NDArray[np.int64],
    alone_rows: int,
) -> RobotRows:
    """The shares' rows with each row's neighbour as an index into ``neighbor_ids``: the
    exchange rows (first) index the sharing neighbours in id order, the last
    ``alone_rows`` rows (of neighbours taken alone) the subset ``alone_index``."""
    position_of = {robot: k for k, robot in enumerate(neighbor_ids)}
    exchange = rows.count - alone_rows
    mapped = np.concatenate(
        [
            np.array([position_of[sharing[k]] for k in rows.neighbor[:exchange]], np.int64),
            alone_index[rows.neighbor[exchange:]].astype(np.int64),
        ]
    )
    return replace(rows, neighbor=mapped)
