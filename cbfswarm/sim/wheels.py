"""The wheel commands of a multi-process swarm applied to the world, exactly.

A command beyond the robots' limits is cut to them (:class:`~cbfswarm.sim.saturation.
WheelLimits`, as a motor driver saturates) and a missing one (``None``) brakes the robot.
:func:`integrate_commands` holds commands for one step, as
:func:`cbfswarm.sim.runner.simulate` does (lockstep); :func:`integrate_held` integrates
wall-clock time in which each command acted from the moment it arrived (realtime).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from cbfswarm.sim.inbox import held_segments
from cbfswarm.sim.saturation import WheelLimits
from cbfswarm.sim.world import integrate_single_integrator, integrate_unicycle
from cbfswarm.wire import WheelCommand

__all__ = ["deadlines", "integrate_commands", "integrate_held"]

FloatArray = NDArray[np.float64]


def deadlines(wall_minus_monotonic_s: float) -> Callable[[WheelCommand], float]:
    """A command's ``valid_until_s`` (wall clock, the pose stamps') on the monotonic
    clock, ``inf`` without one: the ``expires_at`` of :func:`integrate_held`."""

    def expires_at(command: WheelCommand) -> float:
        if command.valid_until_s is None:
            return math.inf
        return command.valid_until_s - wall_minus_monotonic_s

    return expires_at


def integrate_commands(
    positions: FloatArray,
    headings: FloatArray,
    commands: list[WheelCommand | None],
    dt: float,
    dynamics: str,
    limits: WheelLimits,
) -> tuple[FloatArray, FloatArray]:
    """``commands`` (None = brake) held for ``dt`` (s), exactly (``dynamics``:
    ``single`` or ``unicycle``; ``limits``: where a motor driver cuts commands)."""
    count = len(commands)
    if dynamics == "single":
        velocities = np.zeros((count, 2), dtype=np.float64)
        for i, command in enumerate(commands):
            if command is not None and command.vx_mps is not None:
                velocities[i] = limits.planar(command.vx_mps, command.vy_mps or 0.0)
        return integrate_single_integrator(positions, velocities, dt), headings
    v = np.zeros(count, dtype=np.float64)
    omega = np.zeros(count, dtype=np.float64)
    for i, command in enumerate(commands):
        if command is not None:
            v[i], omega[i] = limits.unicycle(command.v_mps, command.omega_radps)
    return integrate_unicycle(positions, headings, v, omega, dt)


def integrate_held(
    positions: FloatArray,
    headings: FloatArray,
    in_force: list[WheelCommand | None],
    latest: list[WheelCommand | None],
    arrivals: dict[int, list[tuple[float, WheelCommand]]],
    begin_s: float,
    end_s: float,
    dynamics: str,
    limits: WheelLimits,
    expires_at: Callable[[WheelCommand], float] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Realtime: the wall-clock time since the last step, in which each command acted
    from the moment it arrived (real wheels do not wait for a tick, nor stop when the
    simulator is late) until it expired (``expires_at``: its deadline on the monotonic
    clock; ``None``: commands never expire), ``None`` (watchdog, agent gone) braking
    throughout; exact over every stretch. Agents predict their own poses on that same
    clock."""
    dt = end_s - begin_s
    positions, headings = positions.copy(), headings.copy()
    for i, command in enumerate(latest):
        segments = (
            [(dt, None)]
            if command is None
            else held_segments(in_force[i], arrivals.get(i, []), begin_s, end_s, dt, expires_at)
        )
        for duration, held in segments:
            if held is not None and duration > 0.0:
                robot = slice(i, i + 1)
                positions[robot], headings[robot] = integrate_commands(
                    positions[robot], headings[robot], [held], duration, dynamics, limits
                )
    return positions, headings
