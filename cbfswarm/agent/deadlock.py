"""Deadlock detection and a deterministic right-hand rule that resolves it.

The plain CBF filter can trap robots in a symmetric standoff: every velocity with a
component toward the goal violates a row, so the QP's optimum is to stand still (the
seed's section 5.1). A robot is *blocked* when, for ``window_s``, it has not come
``progress_m`` closer to its goal than its best distance so far, it is still farther
than ``far_m`` from the goal, and its filter has binding rows. A blocked robot rotates
its desired velocity by ``angle_rad`` for ``hold_s``, clockwise: it "keeps right", like
traffic. All robots turning the same way breaks every symmetric standoff
deterministically and makes a crowd circulate like a roundabout. A robot that is found
blocked again without having made progress since its last rotation tries the other
side (a robot wedged against a right-hand neighbour gets out by the left) and turns
further (up to ``max_widening`` times the angle, so a robot pressed into a jam backs
out), and goes back to keeping right once it has progressed. Hold times differ slightly
from robot to robot (a stable hash of the id), so robots in a symmetric ring do not
act in lockstep.

Safety is untouched: the perturbed velocity is only a new *desired* velocity, and it
still goes through the CBF filter.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation
from cbfswarm.errors import InvalidParameterError

__all__ = ["DeadlockConfig", "DeadlockResolver"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DeadlockConfig:
    """Detection and resolution thresholds.

    Attributes:
        window_s: Time without progress before a robot counts as blocked (s).
        progress_m: Improvement of the best goal distance that counts as progress (m).
        far_m: Robots closer than this to their goal are never considered blocked (m).
        angle_rad: Clockwise rotation of the desired velocity while resolving (rad).
        hold_s: How long the rotation is applied once triggered (s).
        max_widening: A robot blocked again without progress rotates by up to this many
            times ``angle_rad`` (1 disables widening).
        widen_after: Rotations in a row without progress before the angle widens.
        hold_spread: Hold times are spread over ``[1, 1 + hold_spread) * hold_s`` by robot
            index, so that robots trapped in a symmetric ring stop acting in lockstep.
    """

    window_s: float = 0.2
    progress_m: float = 0.01
    far_m: float = 0.1
    angle_rad: float = math.radians(45.0)
    hold_s: float = 2.0
    max_widening: int = 3
    widen_after: int = 5
    hold_spread: float = 0.5

    def __post_init__(self) -> None:
        _validation.positive("window_s", self.window_s)
        _validation.positive("progress_m", self.progress_m)
        _validation.positive("far_m", self.far_m)
        _validation.positive("angle_rad", self.angle_rad)
        _validation.positive("hold_s", self.hold_s)
        _validation.non_negative("hold_spread", self.hold_spread)
        if not isinstance(self.max_widening, int) or self.max_widening < 1:
            raise InvalidParameterError(
                "max_widening", self.max_widening, "must be an integer >= 1"
            )


class DeadlockResolver:
    """Per-robot deadlock state for N robots (N = 1 inside an agent process).

    Call :meth:`adjust` with the desired velocities before filtering, then
    :meth:`observe` with the number of binding rows each robot's filter reported.
    """

    def __init__(
        self,
        count: int,
        dt_s: float,
        config: DeadlockConfig | None = None,
        robot_ids: Sequence[str] | None = None,
    ) -> None:
        self.config = config or DeadlockConfig()
        self.dt_s = _validation.positive("dt_s", dt_s)
        self.best_distance_m = np.full(count, np.inf)
        self.stalled_s = np.zeros(count)
        self.hold_left_s = np.zeros(count)
        self.active_rows = np.zeros(count, dtype=np.int64)
        self.events = np.zeros(count, dtype=np.int64)
        """Times each robot was found blocked."""
        self.perturbed_steps = np.zeros(count, dtype=np.int64)
        """Steps during which each robot's desired velocity was rotated."""
        self.progressed_since_event = np.zeros(count, dtype=bool)
        self.turn = np.ones(count)
        self.failures = np.zeros(count, dtype=np.int64)
        """Consecutive rotations that did not help; each widens the next one."""
        ids = [f"r{i}" for i in range(count)] if robot_ids is None else list(robot_ids)
        # A stable per-robot fraction in [0, 1): the same in every process and run.
        spread = np.array([zlib.crc32(robot.encode()) / 2**32 for robot in ids])
        self._hold_scale = 1.0 + self.config.hold_spread * spread

        """+1 keeps right (clockwise rotation), -1 keeps left, per robot."""

    def reset(self, index: int | slice | None = None) -> None:
        """Forget progress history (call when a robot gets a new goal)."""
        where = slice(None) if index is None else index
        self.best_distance_m[where] = np.inf
        self.stalled_s[where] = 0.0
        self.hold_left_s[where] = 0.0
        self.turn[where] = 1.0
        self.failures[where] = 0

    def adjust(
        self, positions: FloatArray, goals: FloatArray, desired: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Desired velocities with the rotation applied to blocked robots.

        Args:
            positions: (N, 2) positions (m).
            goals: (N, 2) goals (m).
            desired: (N, 2) desired velocities (m/s).

        Returns:
            (desired, perturbed): (N, 2) velocities (m/s) and which robots were rotated.
        """
        cfg = self.config
        gap = goals - positions
        distance = np.sqrt(gap[:, 0] ** 2 + gap[:, 1] ** 2)
        progressed = distance < self.best_distance_m - cfg.progress_m
        self.progressed_since_event |= progressed
        self.best_distance_m = np.where(progressed, distance, self.best_distance_m)
        self.stalled_s = np.where(progressed, 0.0, self.stalled_s + self.dt_s)
        holding = self.hold_left_s > 0.0
        blocked = (
            ~holding
            & (self.stalled_s >= cfg.window_s)
            & (distance > cfg.far_m)
            & (self.active_rows > 0)
        )
        if np.any(blocked):
            # Keep right after progress; switch sides after a rotation that did not help.
            failed = blocked & (self.events > 0) & ~self.progressed_since_event
            self.failures = np.where(blocked, np.where(failed, self.failures + 1, 0), self.failures)
            self.turn = np.where(failed, -self.turn, np.where(blocked, 1.0, self.turn))
            self.events += blocked
            self.progressed_since_event &= ~blocked
            self.hold_left_s = np.where(blocked, cfg.hold_s * self._hold_scale, self.hold_left_s)
            self.stalled_s = np.where(blocked, 0.0, self.stalled_s)
            self.best_distance_m = np.where(blocked, distance, self.best_distance_m)
        perturbed = self.hold_left_s > 0.0
        self.hold_left_s = np.maximum(self.hold_left_s - self.dt_s, 0.0)
        self.perturbed_steps += perturbed
        adjusted = desired.copy()
        if np.any(perturbed):
            widen = np.clip(self.failures[perturbed] - cfg.widen_after + 2, 1, cfg.max_widening)
            adjusted[perturbed] = self._rotate(desired[perturbed], self.turn[perturbed] * widen)
        return adjusted, perturbed

    def _rotate(self, velocities: FloatArray, turns: FloatArray) -> FloatArray:
        """Rotate each row by ``-turns * angle`` (positive turns: clockwise)."""
        angle = turns * self.config.angle_rad
        cos, sin = np.cos(angle), np.sin(angle)
        return np.column_stack(
            [
                cos * velocities[:, 0] + sin * velocities[:, 1],
                -sin * velocities[:, 0] + cos * velocities[:, 1],
            ]
        )

    def observe(self, active_rows: NDArray[np.int64]) -> None:
        """Record how many rows bound in each robot's last filter solve."""
        self.active_rows = np.asarray(active_rows, dtype=np.int64).copy()
