"""The parts of a control step, built from a :class:`~cbfswarm.config.SwarmConfig`.

Factories for the commander, the local filters, adaptive responsibility and the deadlock
rule, and the batched mapper and certificate steps: the per-robot step
(:class:`cbfswarm.agent.pipeline.RobotController`) and the in-process simulator's batched
step (:mod:`cbfswarm.sim.runner`) build their parts here, so that both compute the same.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent.adaptive_batch import AdaptiveLocalFilter
from cbfswarm.agent.certificate import (
    CertificateRows,
    CertifiedMotion,
    Execute,
    certify_motion_batch,
)
from cbfswarm.agent.controller import Commander, PController, PDController
from cbfswarm.agent.deadlock import DeadlockConfig, DeadlockResolver, turning_toward
from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.agent.mapper import algorithm1_batch, executed_by_wheels_batch, near_identity_batch
from cbfswarm.agent.shares import AgentShares, ShareConfig, resolve_share_range
from cbfswarm.cbf import look_ahead_points, no_bind_radius_m
from cbfswarm.config import SwarmConfig

__all__ = [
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


def make_commander(config: SwarmConfig) -> Commander:
    """The velocity commander the configuration asks for (P or PD)."""
    if config.controller == "p":
        return PController(config.gain_p_per_s, config.max_speed_mps)
    return PDController(config.gain_p_per_s, config.gain_d, config.max_speed_mps)


def make_local_filter(config: SwarmConfig, compiled: bool | None = None) -> LocalFilter:
    """The decentralized filter of the configuration (``compiled``: numba kernels)."""
    return LocalFilter(
        config.filter_params(), config.effective_sensing_radius_m(), compiled=compiled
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
    unless set, the no-bind radius at that distance).

    The look-ahead filter keeps the configured speed limit (``--speed-limit disc`` too):
    the points then move as the filter assumes the neighbours' points move, and the
    certificate, which keeps the centres at Ds, holds the centres' chords to the same
    limit (:meth:`cbfswarm.cbf.CertificateRows.within`).
    """
    if not config.filters_points:
        return make_local_filter(config, compiled)
    params = config.filter_params().with_safety_distance(config.filter_safety_distance_m())
    sensing = config.sensing_radius_m
    if sensing is None:
        sensing = no_bind_radius_m(params)
    return LocalFilter(params, sensing, compiled=compiled)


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
        rows.within(config.filter_params().limit()),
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
    """The deadlock rule for ``robot_ids`` at the swarm's gain (None with
    ``deadlock="none"``)."""
    if config.deadlock != "right_hand":
        return None
    cfg = DeadlockConfig().for_gain(config.gamma_per_s)
    return DeadlockResolver(len(robot_ids), config.dt_s, cfg, robot_ids=list(robot_ids))


def turning_of(
    config: SwarmConfig, headings_rad: FloatArray, safe: FloatArray
) -> NDArray[np.bool_] | None:
    """The deadlock rule's ``turning`` input for N robots' safe velocities: which
    unicycles still turn toward theirs (:func:`~cbfswarm.agent.deadlock.turning_toward`);
    ``None`` for single integrators (they never turn)."""
    if config.dynamics != "unicycle":
        return None
    return turning_toward(headings_rad, safe)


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
