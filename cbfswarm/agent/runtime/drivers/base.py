"""Wheel drivers: where an agent's motion commands go.

A small interface, in the spirit of upkie's backends: a driver takes the unicycle command
``(v, omega)`` the pipeline decided (and, for simulated holonomic robots, the planar
velocity) and owns everything between it and the wheels: the wheel kinematics, the
robot's calibration, the link. :class:`~.sim.SimWheelDriver` publishes for the simulator
process; :class:`~.duckiebot.DuckiebotWheelDriver` (hardware extra) sends duty cycles to a
Duckiebot. Every driver can be told to stop,
which commands zero wheels.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import wire
from cbfswarm.agent.mapper import WheelCalibration, executed_by_wheels_batch, unicycle_to_wheels

__all__ = ["STOP", "DriveCommand", "WheelDriver"]


@dataclass(frozen=True)
class DriveCommand:
    """What one control step asks of the wheels.

    Attributes:
        v_mps: Forward speed along the body x-axis (m/s).
        omega_radps: Yaw rate (rad/s, counter-clockwise positive).
        velocity_in_world_mps: Planar velocity (vx, vy) for simulated holonomic
            (single-integrator) robots, ``None`` for wheeled ones (m/s, world frame).
        tick: The lockstep tick the command answers, else ``None``.
        pose_stamp_s: Stamp of the own pose it was computed from (latency), or ``None``.
    """

    v_mps: float
    omega_radps: float
    velocity_in_world_mps: tuple[float, float] | None = None
    tick: int | None = None
    pose_stamp_s: float | None = None


STOP = DriveCommand(0.0, 0.0, (0.0, 0.0))
"""Zero wheels (and zero planar velocity)."""


class WheelDriver(abc.ABC):
    """Delivers one robot's motion commands to wherever its wheels are.

    Args:
        robot: This robot's id.
        calibration: The wheels' kinematics calibration (duty cycles from (v, omega));
            ``None``: Duckietown's defaults.
    """

    def __init__(self, robot: str, calibration: WheelCalibration | None = None) -> None:
        self.robot = wire.validate_id("robot", robot)
        self.calibration = calibration or WheelCalibration()
        self.sent = 0
        """Commands sent so far."""
        self.last_duty: tuple[float, float] = (0.0, 0.0)
        """The last (left, right) duty cycles sent, in [-1, 1]."""

    def duty_cycles(self, v_mps: float, omega_radps: float) -> tuple[float, float]:
        """``(left, right)`` duty cycles for ``(v, omega)`` with this robot's calibration."""
        wheels = unicycle_to_wheels(v_mps, omega_radps, self.calibration)
        return wheels.left, wheels.right

    def executed(
        self, v_mps: ArrayLike, omega_radps: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """What this robot's wheels execute for commands ``(v, omega)`` (arrays, m/s and
        rad/s): the duty cycles :meth:`duty_cycles` computes, saturation included, and
        back. The agent certifies this, not the command, so that wheel saturation
        cannot take the robot out of the safety guarantee."""
        return executed_by_wheels_batch(v_mps, omega_radps, self.calibration)

    @abc.abstractmethod
    def send(self, command: DriveCommand) -> None:
        """Deliver ``command`` (never raises for a lost link: drivers count that)."""

    def stop(self) -> None:
        """Command zero wheels (used on shutdown and whenever the robot must brake)."""
        self.send(STOP)

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (the default driver holds none)."""

    @property
    def last_error(self) -> str | None:
        """The driver's latest problem reaching the wheels (e.g. robot unreachable), or
        ``None``; reported in the agent's status."""
        return None
