"""What a simulated robot's motors can do: wheel commands beyond it saturate.

A real motor driver cannot turn a wheel faster than its maximum, whatever it is told;
the simulator does the same with every :class:`~cbfswarm.wire.WheelCommand` it applies
(a buggy or hostile publisher cannot drive a robot faster than the robot can go), and
counts the commands it had to cut.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cbfswarm.config import SwarmConfig
from cbfswarm.wire import WheelCommand

__all__ = ["SATURATION_TOLERANCE", "WheelLimits"]

SATURATION_TOLERANCE = 1e-3
"""Relative slack before a command counts as beyond the limits (solver rounding); it is
cut to the limit either way."""


@dataclass(frozen=True)
class WheelLimits:
    """The fastest a simulated robot can move.

    Attributes:
        planar_max_mps: Single integrator: bound on each velocity component (alpha, m/s).
        v_max_mps: Unicycle: bound on the forward speed (m/s): the fastest the mapper can
            ask for, sqrt(2) alpha times Algorithm 1's forward gain when that is > 1.
        omega_max_radps: Unicycle: bound on the yaw rate (rad/s).
    """

    planar_max_mps: float
    v_max_mps: float
    omega_max_radps: float

    @classmethod
    def from_config(cls, config: SwarmConfig) -> WheelLimits:
        alpha = config.max_speed_mps
        return cls(alpha, math.sqrt(2.0) * alpha * max(1.0, config.gain_v), config.omega_max_radps)

    def beyond(self, command: WheelCommand, planar: bool) -> str | None:
        """How ``command`` exceeds the limits (one line), or None."""
        slack = 1.0 + SATURATION_TOLERANCE
        if planar:
            vx, vy = command.vx_mps or 0.0, command.vy_mps or 0.0
            if max(abs(vx), abs(vy)) > self.planar_max_mps * slack:
                return (
                    f"velocity ({vx:.3g}, {vy:.3g}) m/s is beyond the robot's "
                    f"{self.planar_max_mps:g} m/s per axis"
                )
            return None
        if abs(command.v_mps) > self.v_max_mps * slack:
            return f"speed {command.v_mps:.3g} m/s is beyond the robot's {self.v_max_mps:.3g} m/s"
        if abs(command.omega_radps) > self.omega_max_radps * slack:
            return (
                f"yaw rate {command.omega_radps:.3g} rad/s is beyond the robot's "
                f"{self.omega_max_radps:g} rad/s"
            )
        return None

    def planar(self, vx_mps: float, vy_mps: float) -> tuple[float, float]:
        """A planar command cut to the limits."""
        bound = self.planar_max_mps
        return min(max(vx_mps, -bound), bound), min(max(vy_mps, -bound), bound)

    def unicycle(self, v_mps: float, omega_radps: float) -> tuple[float, float]:
        """A unicycle command cut to the limits."""
        v, w = self.v_max_mps, self.omega_max_radps
        return min(max(v_mps, -v), v), min(max(omega_radps, -w), w)
