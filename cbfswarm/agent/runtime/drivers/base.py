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
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm import wire
from cbfswarm.agent.mapper import WheelCalibration, executed_by_wheels_batch, unicycle_to_wheels

__all__ = ["STOP", "CommandWatchdog", "DriveCommand", "WheelDriver"]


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
        valid_until_s: The latest time it may act, on the pose stamps' clock (wall
            clock): the pose stamp plus the hold time; the driver (or the simulator it
            publishes to) brakes the robot from then on unless a newer command came.
            ``None``: no deadline (lockstep: the simulator holds it one step).
    """

    v_mps: float
    omega_radps: float
    velocity_in_world_mps: tuple[float, float] | None = None
    tick: int | None = None
    pose_stamp_s: float | None = None
    valid_until_s: float | None = None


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

    def motion_horizon_s(self, hold_s: float) -> float:
        """How long after its last pose a robot may still move once its agent stops
        sending (frozen, crashed, cut off) (s): the hold time, when the command's
        deadline is enforced outside the agent's process (the simulator does); drivers
        whose robot only has a slower stop of its own say so."""
        return hold_s

    @property
    def last_error(self) -> str | None:
        """The driver's latest problem reaching the wheels (e.g. robot unreachable), or
        ``None``; reported in the agent's status."""
        return None


class CommandWatchdog:
    """Brakes the wheels when the command in force passes its deadline and no newer one
    came: the driver-side half of a command's ``valid_until_s``.

    Runs on its own thread, so an agent whose control loop stalls (a long step, a
    blocked event loop, a starved process) cannot leave a command acting past its
    deadline. A process frozen as a whole (SIGSTOP) freezes this thread too; then only
    the robot's own stop is left (:meth:`WheelDriver.motion_horizon_s`).

    Args:
        brake: Zeroes the wheels (called on the watchdog's thread).
        name: Thread name.
    """

    def __init__(self, brake: Callable[[], None], name: str = "command-watchdog") -> None:
        self._brake = brake
        self._cond = threading.Condition()
        self._deadline = math.inf  # time.monotonic() of the armed deadline
        self._closed = False
        self.expired = 0
        """Commands that reached their deadline with no newer one (the wheels were zeroed)."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def arm(self, valid_until_s: float | None) -> None:
        """A command went out that may act until ``valid_until_s`` (wall clock; ``None``:
        no deadline, the watchdog is disarmed)."""
        deadline = (
            math.inf if valid_until_s is None else time.monotonic() + (valid_until_s - time.time())
        )
        with self._cond:
            self._deadline = deadline
            self._cond.notify_all()

    def disarm(self) -> None:
        """The wheels were stopped: nothing to expire."""
        self.arm(None)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(1.0)

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                remaining = self._deadline - time.monotonic()
                if remaining > 0:
                    self._cond.wait(None if math.isinf(remaining) else remaining)
                    continue
                self._deadline = math.inf
                self.expired += 1
                self._cond.release()
                try:
                    self._brake()
                finally:
                    self._cond.acquire()
