"""Velocity commander: desired planar velocity (world frame, m/s) toward a goal position.

This is the first stage of the seed's pipeline (section 4.3): it turns a position goal
``X*`` and the current position estimate ``X`` into a desired single-integrator
velocity ``u_hat``, which the CBF filter then makes safe.

Two controllers are provided, a proportional one (the seed's choice) and a PD variant
for when oscillations show up in practice. There is deliberately **no integral term**:
whenever the motion mapper commands pure rotation (the desired velocity lies outside
its cone), the robot does not translate, so the position error does not shrink and an
integrator would wind up quickly. Once the robot is aligned, the wound-up term would
produce a velocity command far too large, causing overshoot (seed, section 4.3).

Every output is saturated by its Euclidean norm to ``max_speed_mps``: this keeps the
direction toward the goal, and the result also satisfies the CBF's box constraint
``||u||_inf <= max_speed`` (the QP's ``alpha``), so a desired velocity is never infeasible
for the box alone.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm._validation import finite_array, non_negative, positive, positive_or_inf
from cbfswarm.errors import InvalidStateError

__all__ = ["Commander", "PController", "PDController"]

FloatArray = NDArray[np.float64]


def _positions_and_goals(positions: ArrayLike, goals: ArrayLike) -> tuple[FloatArray, FloatArray]:
    positions_a = finite_array("positions_in_world", positions, (None, 2))
    goals_a = finite_array("goals_in_world", goals, (None, 2))
    if goals_a.shape != positions_a.shape:
        raise InvalidStateError(
            "goals_in_world", f"expected shape {positions_a.shape}", tuple(goals_a.shape)
        )
    return positions_a, goals_a


def _position_and_goal(position: ArrayLike, goal: ArrayLike) -> tuple[FloatArray, FloatArray]:
    position_a = finite_array("position_in_world", position, (2,))
    goal_a = finite_array("goal_in_world", goal, (2,))
    return position_a.reshape(1, 2), goal_a.reshape(1, 2)


def _saturate(velocities: FloatArray, max_speed_mps: float) -> FloatArray:
    """Scale each row down to Euclidean norm ``max_speed_mps`` if it is faster (in place)."""
    speeds = np.hypot(velocities[:, 0], velocities[:, 1])
    too_fast = speeds > max_speed_mps
    if np.any(too_fast):
        velocities[too_fast] *= (max_speed_mps / speeds[too_fast])[:, None]
        # Rounding in the rescale can overshoot by an ulp; clip so the box constraint the
        # QP assumes (|u_i|_inf <= max_speed) holds exactly.
        np.clip(velocities, -max_speed_mps, max_speed_mps, out=velocities)
    return velocities


class Commander(Protocol):
    """What the pipeline asks of a commander: P and PD answer the same call."""

    def command_batch(
        self, positions_in_world: ArrayLike, goals_in_world: ArrayLike, dt_s: float
    ) -> FloatArray:
        """(N, 2) desired velocities (m/s) for N robots; ``dt_s`` since the last call."""
        ...

    def reset(self) -> None:
        """Forget history (after a goal change)."""
        ...


class PController:
    """Proportional velocity commander ``u = gain * (goal - x)``, norm-saturated.

    Args:
        gain_per_s: Proportional gain, 1/s (> 0). ``1/gain`` is the time constant of the
            approach once the robot is within ``max_speed / gain`` of its goal.
        max_speed_mps: Saturation of ``||u||_2``, m/s (> 0; ``inf`` disables it).
    """

    def __init__(self, gain_per_s: float, max_speed_mps: float) -> None:
        self.gain_per_s = positive("gain_per_s", gain_per_s)
        self.max_speed_mps = positive_or_inf("max_speed_mps", max_speed_mps)

    def __repr__(self) -> str:
        return f"PController(gain_per_s={self.gain_per_s}, max_speed_mps={self.max_speed_mps})"

    def reset(self) -> None:
        """Nothing to forget (stateless); for the :class:`Commander` interface."""

    def command_batch(
        self,
        positions_in_world: ArrayLike,
        goals_in_world: ArrayLike,
        dt_s: float | None = None,
    ) -> FloatArray:
        """Desired velocities for N robots.

        Args:
            positions_in_world: (N, 2) current positions, m.
            goals_in_world: (N, 2) goal positions, m.
            dt_s: Ignored (a P commander has no memory); accepted so that P and PD
                answer the same call.

        Returns:
            (N, 2) world-frame velocities, m/s, each with norm <= ``max_speed_mps``.

        Raises:
            InvalidStateError: wrong shapes or NaN / inf entries.
        """
        positions, goals = _positions_and_goals(positions_in_world, goals_in_world)
        return _saturate(self.gain_per_s * (goals - positions), self.max_speed_mps)

    def command(
        self, position_in_world: ArrayLike, goal_in_world: ArrayLike, dt_s: float | None = None
    ) -> FloatArray:
        """Desired velocity (2,) in m/s for one robot at ``position_in_world`` (2,), m."""
        position, goal = _position_and_goal(position_in_world, goal_in_world)
        return self.command_batch(position, goal)[0]


class PDController:
    """PD velocity commander ``u = Kp e + Kd (e - e_prev) / dt`` with ``e = goal - x``.

    The derivative acts on the error, from the previous call's error and ``dt``; the
    first call after construction or :meth:`reset` has no previous error and is pure P.
    State is kept per robot: :meth:`command` tracks one robot, :meth:`command_batch`
    tracks N (row ``i`` is always robot ``i``); the number of robots may only change
    after :meth:`reset`.

    Because the derivative is on the error, a goal jump produces a derivative kick; the
    saturation bounds its magnitude, and calling :meth:`reset` after changing goals
    avoids it entirely.

    Args:
        gain_p_per_s: Proportional gain, 1/s (> 0).
        gain_d: Derivative gain, dimensionless (m/s of command per m/s of error rate;
            >= 0, 0 reduces to :class:`PController`).
        max_speed_mps: Saturation of ``||u||_2``, m/s (> 0; ``inf`` disables it).
    """

    def __init__(self, gain_p_per_s: float, gain_d: float, max_speed_mps: float) -> None:
        self.gain_p_per_s = positive("gain_p_per_s", gain_p_per_s)
        self.gain_d = non_negative("gain_d", gain_d)
        self.max_speed_mps = positive_or_inf("max_speed_mps", max_speed_mps)
        self._previous_error_m: FloatArray | None = None

    def __repr__(self) -> str:
        return (
            f"PDController(gain_p_per_s={self.gain_p_per_s}, gain_d={self.gain_d}, "
            f"max_speed_mps={self.max_speed_mps})"
        )

    def reset(self) -> None:
        """Forget the previous errors (next call is pure P; robot count may change)."""
        self._previous_error_m = None

    def command_batch(
        self, positions_in_world: ArrayLike, goals_in_world: ArrayLike, dt_s: float
    ) -> FloatArray:
        """Desired velocities for N robots and update of the per-robot error memory.

        Args:
            positions_in_world: (N, 2) current positions, m.
            goals_in_world: (N, 2) goal positions, m.
            dt_s: Time since the previous call, s (> 0).

        Returns:
            (N, 2) world-frame velocities, m/s, each with norm <= ``max_speed_mps``.

        Raises:
            InvalidParameterError: ``dt_s`` not finite and > 0.
            InvalidStateError: wrong shapes, NaN / inf entries, or N differs from the
                previous call without a :meth:`reset` in between.
        """
        dt = positive("dt_s", dt_s)
        positions, goals = _positions_and_goals(positions_in_world, goals_in_world)
        error_m = goals - positions
        previous = self._previous_error_m
        if previous is not None and previous.shape != error_m.shape:
            raise InvalidStateError(
                "positions_in_world",
                f"controller tracks {previous.shape[0]} robots; call reset() to change that",
                tuple(positions.shape),
            )
        velocities = self.gain_p_per_s * error_m
        if previous is not None:
            velocities += self.gain_d * (error_m - previous) / dt
        self._previous_error_m = error_m
        return _saturate(velocities, self.max_speed_mps)

    def command(
        self, position_in_world: ArrayLike, goal_in_world: ArrayLike, dt_s: float
    ) -> FloatArray:
        """Desired velocity (2,) in m/s for one robot; same state as a batch of N = 1."""
        position, goal = _position_and_goal(position_in_world, goal_in_world)
        return self.command_batch(position, goal, dt_s)[0]
