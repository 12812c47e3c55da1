"""The robot's own pose predicted from a stamped pose and the commands it sent since.

In realtime the pose an agent steps from is already old when its command takes effect
(measured: tens of ms on a loaded machine). Its neighbours may have moved anywhere
within ``v_max * age`` (the stale-data rule inflates for that,
:mod:`cbfswarm.agent.staleness`), but its own motion is known: the commands it sent.
:class:`MotionLog` keeps them (send time, and ``(v, omega)`` or the planar velocity) and
integrates them exactly, arc by arc, from the pose's stamp to the moment the next
command takes effect. The heading matters most: the certified chord points along
``theta + omega dt / 2``, and 8 rad/s over 50 ms of staleness is 0.4 rad.

The model: a command is in force from the moment it is sent until the next one or its
deadline, whichever comes first (the wheels, and the realtime simulator, act on a command
as soon as it arrives, on loopback within a millisecond, and stop at its deadline). What
it does not know, the command's transport delay, slip, a dropped command, is the
prediction error that the stale-data rule's own term (``own_error_m``) must cover;
:meth:`MotionLog.residual` measures it on every new pose.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation
from cbfswarm.agent.certificate import arc_step

__all__ = ["MotionLog", "PredictedPose", "SentCommand"]

FloatArray = NDArray[np.float64]

DEFAULT_HORIZON_S = 2.0
"""Commands older than this (s) are forgotten: no pose used for stepping is older (the
own-pose watchdog brakes after 0.5 s)."""


@dataclass(frozen=True)
class SentCommand:
    """One command as sent to the wheels.

    Attributes:
        sent_s: When it was sent (wall clock, ``time.time()``, the poses' clock) (s).
        v_mps, omega_radps: Unicycle command (what the wheels execute).
        velocity_mps: Planar velocity (vx, vy) of a single integrator, else ``None``.
        valid_until_s: Its deadline (wall clock): the wheels stop then unless a newer
            command came (:mod:`cbfswarm.agent.timing`); ``None``: none.
    """

    sent_s: float
    v_mps: float
    omega_radps: float
    velocity_mps: tuple[float, float] | None = None
    valid_until_s: float | None = None


@dataclass(frozen=True)
class PredictedPose:
    """Where the robot is at ``at_s`` by its own commands.

    Attributes:
        position_in_world: (2,) position (m).
        heading_rad: Heading (rad).
        at_s: The instant predicted (wall clock, s).
        horizon_s: How far the stamped pose was carried forward (s).
    """

    position_in_world: FloatArray
    heading_rad: float
    at_s: float
    horizon_s: float


class MotionLog:
    """The commands this robot sent recently, to carry a stamped pose forward.

    Args:
        horizon_s: How long commands are kept (s).
    """

    def __init__(self, horizon_s: float = DEFAULT_HORIZON_S) -> None:
        self.horizon_s = _validation.positive("horizon_s", horizon_s)
        self._sent: deque[SentCommand] = deque()
        self.residual_max_m = 0.0
        """Largest gap seen between a measured own pose and its prediction (m)."""
        self._residuals: deque[tuple[float, float]] = deque()  # (stamp, gap)
        self._last: tuple[FloatArray, float, float] | None = None  # position, heading, stamp

    def record(self, command: SentCommand) -> None:
        """Note a command that was just sent (stops included: zero commands)."""
        if self._sent and command.sent_s < self._sent[-1].sent_s:
            command = replace(command, sent_s=self._sent[-1].sent_s)
        self._sent.append(command)
        while len(self._sent) > 1 and self._sent[1].sent_s < command.sent_s - self.horizon_s:
            self._sent.popleft()

    def record_stop(self, sent_s: float) -> None:
        """Note that zero wheels were commanded."""
        self.record(SentCommand(sent_s, 0.0, 0.0, (0.0, 0.0)))

    def predict(
        self, position: FloatArray, heading_rad: float, stamp_s: float, at_s: float
    ) -> PredictedPose:
        """The pose at ``at_s`` of a robot measured at ``position``, ``heading_rad`` at
        ``stamp_s``, moved by the commands in force in between (exact arcs)."""
        position = np.asarray(position, dtype=np.float64).reshape(1, 2)
        heading = np.array([heading_rad], dtype=np.float64)
        start = min(stamp_s, at_s)
        for begin, end, command in self._segments(start, at_s):
            duration = end - begin
            if command.velocity_mps is not None:
                # A single integrator (or a stop): the planar velocity, held.
                position = position + duration * np.asarray(command.velocity_mps)[None, :]
            else:
                position, heading = arc_step(
                    position,
                    heading,
                    np.array([command.v_mps]),
                    np.array([command.omega_radps]),
                    duration,
                )
        return PredictedPose(position[0], float(heading[0]), at_s, max(0.0, at_s - stamp_s))

    def residual(self, position: FloatArray, heading_rad: float, stamp_s: float) -> float | None:
        """Compare a newly measured own pose with the prediction from the previous one
        (m, or ``None`` for the first pose or one not newer); updates
        :attr:`residual_max_m`."""
        last, self._last = (
            self._last,
            (np.asarray(position, dtype=np.float64), heading_rad, stamp_s),
        )
        if last is None or stamp_s <= last[2]:
            return None
        predicted = self.predict(last[0], last[1], last[2], stamp_s)
        gap = float(np.linalg.norm(predicted.position_in_world - self._last[0]))
        if math.isfinite(gap):
            self.residual_max_m = max(self.residual_max_m, gap)
            self._residuals.append((stamp_s, gap))
        return gap

    def recent_residual_m(self, now_s: float, window_s: float = 1.0) -> float:
        """Largest prediction error measured on the poses of the last ``window_s`` (m;
        0 without any)."""
        while self._residuals and self._residuals[0][0] < now_s - window_s:
            self._residuals.popleft()
        return max((gap for _, gap in self._residuals), default=0.0)

    def _segments(self, begin_s: float, end_s: float) -> list[tuple[float, float, SentCommand]]:
        """(begin, end, command in force) covering [begin_s, end_s]; before the first
        logged command the robot is taken to stand still."""
        segments: list[tuple[float, float, SentCommand]] = []
        current = SentCommand(-math.inf, 0.0, 0.0, (0.0, 0.0))
        at = begin_s
        for command in self._sent:
            if command.sent_s <= begin_s:
                current = command
                continue
            if command.sent_s >= end_s:
                break
            if command.sent_s > at:
                segments.append((at, command.sent_s, current))
                at = command.sent_s
            current = command
        if end_s > at:
            segments.append((at, end_s, current))
        return [piece for segment in segments for piece in _until_expiry(*segment)]


_STOPPED = SentCommand(-math.inf, 0.0, 0.0, (0.0, 0.0))


def _until_expiry(
    begin_s: float, end_s: float, command: SentCommand
) -> list[tuple[float, float, SentCommand]]:
    """A stretch of ``command`` cut at its deadline: stopped after it, as the wheels are."""
    deadline = command.valid_until_s
    if deadline is None or deadline >= end_s:
        return [(begin_s, end_s, command)]
    if deadline <= begin_s:
        return [(begin_s, end_s, _STOPPED)]
    return [(begin_s, deadline, command), (deadline, end_s, _STOPPED)]
