"""Deadlock detection and a deterministic right-hand rule that resolves it.

The plain CBF filter can trap robots in a symmetric standoff: every velocity with a
component toward the goal violates a row, so the QP's optimum is to stand still (the
seed's section 5.1). A robot is *blocked* when, for ``window_s``, it has not come
``progress_m`` closer to its goal than its best distance so far, it is still farther
than ``far_m`` from the goal, and its filter has binding rows. A blocked robot rotates
its desired velocity by ``angle_rad`` for ``hold_s``, clockwise: it "keeps right", like
traffic. All robots turning the same way breaks every symmetric standoff
deterministically and makes a crowd circulate like a roundabout.

When a robot is found blocked again without having come closer to its goal since its
last rotation, what happens next depends on whether it *moved* in the meantime:

- it moved at least ``wedged_m``: it is going round an obstacle (a wall of robots
  parked at their goals, a slow crowd) and keeps its side, like a wall follower that
  does not turn back halfway round; switching sides there would make it oscillate
  about the point farthest from its goal;
- it barely moved: it is *wedged* (against a neighbour on that side, or face to face
  in a one-robot-wide gap). It tries the other side, and after ``widen_after`` wedged
  rotations in a row it turns further (up to ``max_widening`` times the angle, so it
  backs out of the gap). Because a robot that backed out has moved, its next rotation
  is a plain one again: backing out cannot run away from the goal.

A robot goes back to keeping right once it has progressed. Hold times differ slightly
from robot to robot (a stable hash of the id), so robots in a symmetric ring do not act
in lockstep.

**Unicycles and low gains** (issue 24). Two things looked like a standoff and were not,
and rotating the robot made them worse (three Duckiebots at gamma 0.15 1/s circled one
another for a minute):

- *a unicycle turning toward its safe velocity* (:func:`turning_toward`: the velocity
  lies more than :data:`TURNING_RAD` off its heading) cannot make progress yet, because
  it cannot move sideways; those steps do not count as time without progress. Each
  rotation of the desired velocity costs a unicycle a turn, and counting the turn as a
  stall triggered the next rotation before the first one could act;
- *slow progress at a low gain*: a pair may close in only as fast as ``gamma h`` allows
  (at gamma 0.15 1/s and 0.3 m apart, about 1 cm/s with the whole row), so below
  :attr:`DeadlockConfig.slow_gain_per_s` (1 1/s) the window stretches, by
  :attr:`DeadlockConfig.slow_stretch` times ``1/gamma - 1`` (:meth:`DeadlockConfig.for_gain`;
  :func:`~cbfswarm.agent.parts.make_deadlock_resolver` applies the swarm's gain). From
  1 1/s on the rule is as before: a stretch there slowed certified unicycle circles
  under the central filter (32 robots: 1.4x the steps at 0.8 s).

Resolution is measured per *episode*: an episode opens when a robot that was not
blocked is found blocked, and it is *resolved* once the robot is ``resolved_m`` closer
to its goal than when the episode opened (or within ``far_m`` of it). Detections of a
robot whose episode is open (the rule trying again) belong to the same episode.

Safety is untouched: the perturbed velocity is only a new *desired* velocity, and it
still goes through the CBF filter.

Every operation is element-wise over robots, so a resolver for N robots (the
in-process simulator) and N resolvers for one robot each (the agent processes) make
bit-identical decisions.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation
from cbfswarm.errors import InvalidParameterError

__all__ = [
    "TURNING_RAD",
    "DeadlockConfig",
    "DeadlockResolver",
    "turning_toward",
]

FloatArray = NDArray[np.float64]

TURNING_RAD = math.radians(30.0)
"""A unicycle whose heading is farther than this from its safe velocity is turning."""
MOVING_MPS = 1e-3
"""A safe velocity slower than this (m/s) is a stop, not a direction to turn toward."""


def turning_toward(headings_rad: FloatArray, velocities_mps: FloatArray) -> NDArray[np.bool_]:
    """Which unicycles are still turning toward their safe velocity: it is not ~0 and
    lies more than :data:`TURNING_RAD` off the heading."""
    v = np.asarray(velocities_mps, dtype=np.float64).reshape(-1, 2)
    h = np.asarray(headings_rad, dtype=np.float64).reshape(-1)
    speed = np.hypot(v[:, 0], v[:, 1])
    along = v[:, 0] * np.cos(h) + v[:, 1] * np.sin(h)
    return (speed > MOVING_MPS) & (along < math.cos(TURNING_RAD) * speed)


@dataclass(frozen=True)
class DeadlockConfig:
    """Detection and resolution thresholds.

    Attributes:
        window_s: Time without progress before a robot counts as blocked (s).
        progress_m: Improvement of the best goal distance that counts as progress (m).
        far_m: Robots closer than this to their goal are never considered blocked (m).
        angle_rad: Clockwise rotation of the desired velocity while resolving (rad).
        hold_s: How long the rotation is applied once triggered (s).
        max_widening: A wedged robot rotates by up to this many times ``angle_rad``
            (1 disables widening).
        widen_after: Wedged rotations in a row before the angle widens.
        hold_spread: Hold times are spread over ``[1, 1 + hold_spread) * hold_s`` by robot
            index, so that robots trapped in a symmetric ring stop acting in lockstep.
        wedged_m: A robot blocked again that moved less than this since its last
            rotation (and got no closer) is wedged: it switches sides (m).
        resolved_m: An episode is resolved once the robot is this much closer to its
            goal than when the episode opened (m).
        slow_gain_per_s: Below this CBF gain the window stretches (:meth:`for_gain`):
            a pair may close in only as fast as ``gamma h`` allows, so at a low gain a
            robot that makes slow progress is not blocked, and rotating it sends it the
            long way round (issue 24).
        slow_stretch: The window is ``window_s * (1 + slow_stretch * (slow_gain /
            gamma - 1))`` below ``slow_gain``: 24.7 times at gamma 0.15 1/s, 5 times at
            0.5 1/s, unchanged from 1 1/s on.
    """

    window_s: float = 0.2
    progress_m: float = 0.01
    far_m: float = 0.1
    angle_rad: float = math.radians(45.0)
    hold_s: float = 2.0
    max_widening: int = 3
    widen_after: int = 5
    hold_spread: float = 0.5
    wedged_m: float = 0.05
    resolved_m: float = 0.17
    slow_gain_per_s: float = 1.0
    slow_stretch: float = 4.0

    def __post_init__(self) -> None:
        _validation.positive("window_s", self.window_s)
        _validation.positive("progress_m", self.progress_m)
        _validation.positive("far_m", self.far_m)
        _validation.positive("angle_rad", self.angle_rad)
        _validation.positive("hold_s", self.hold_s)
        _validation.non_negative("hold_spread", self.hold_spread)
        _validation.positive("wedged_m", self.wedged_m)
        _validation.positive("resolved_m", self.resolved_m)
        _validation.positive("slow_gain_per_s", self.slow_gain_per_s)
        _validation.non_negative("slow_stretch", self.slow_stretch)
        for name in ("max_widening", "widen_after"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidParameterError(name, value, "must be an integer >= 1")

    def for_gain(self, gamma_per_s: float) -> DeadlockConfig:
        """These thresholds for a swarm whose CBF gain is ``gamma_per_s``: the window
        stretched below ``slow_gain_per_s`` (see :attr:`slow_stretch`)."""
        gamma = _validation.positive("gamma_per_s", gamma_per_s)
        stretch = 1.0 + self.slow_stretch * max(0.0, self.slow_gain_per_s / gamma - 1.0)
        return replace(self, window_s=self.window_s * stretch)


class DeadlockResolver:
    """Per-robot deadlock state for N robots (N = 1 inside an agent process).

    Call :meth:`adjust` with the desired velocities before filtering, then
    :meth:`observe` with the number of binding rows each robot's filter reported.

    Counters (arrays of N, since construction):

    - ``events``: detections (times a robot was found blocked and a rotation started);
    - ``episodes``: episodes opened; ``resolved``: episodes resolved;
    - ``blocked_s``: time spent in an open episode (s);
    - ``perturbed_steps``: steps with a rotated desired velocity;
    - ``episode_open``: whether the robot's episode is open now (unresolved).
    """

    def __init__(
        self,
        count: int,
        dt_s: float,
        config: DeadlockConfig | None = None,
        robot_ids: Sequence[str] | None = None,
    ) -> None:
        if not isinstance(count, int | np.integer) or isinstance(count, bool) or count < 1:
            raise InvalidParameterError("count", count, "must be an integer >= 1")
        self.config = config or DeadlockConfig()
        self.dt_s = _validation.positive("dt_s", dt_s)
        ids = [f"r{i}" for i in range(count)] if robot_ids is None else list(robot_ids)
        if len(ids) != count:
            raise InvalidParameterError("robot_ids", ids, f"must name {count} robots")
        self.best_distance_m = np.full(count, np.inf)
        self.stalled_s = np.zeros(count)
        self.hold_left_s = np.zeros(count)
        self.active_rows = np.zeros(count, dtype=np.int64)
        self.turning = np.zeros(count, dtype=bool)
        self.events = np.zeros(count, dtype=np.int64)
        """Times each robot was found blocked."""
        self.perturbed_steps = np.zeros(count, dtype=np.int64)
        """Steps during which each robot's desired velocity was rotated."""
        self.progressed_since_event = np.zeros(count, dtype=bool)
        self.turn = np.ones(count)
        """+1 keeps right (clockwise rotation), -1 keeps left, per robot."""
        self.failures = np.zeros(count, dtype=np.int64)
        """Consecutive wedged rotations; past ``widen_after`` each widens the next one."""
        self.event_position_m = np.full((count, 2), np.nan)
        """Where each robot was when last found blocked (m)."""
        self.episode_open = np.zeros(count, dtype=bool)
        self.episode_distance_m = np.full(count, np.nan)
        """Goal distance when the open episode began (m)."""
        self.episodes = np.zeros(count, dtype=np.int64)
        self.resolved = np.zeros(count, dtype=np.int64)
        self.blocked_s = np.zeros(count)
        # A stable per-robot fraction in [0, 1): the same in every process and run.
        spread = np.array([zlib.crc32(robot.encode()) / 2**32 for robot in ids])
        self._hold_scale = 1.0 + self.config.hold_spread * spread

    def reset(self, index: int | slice | None = None) -> None:
        """Forget progress history (call when a robot gets a new goal).

        An open episode is closed without counting as resolved.
        """
        where = slice(None) if index is None else index
        self.best_distance_m[where] = np.inf
        self.stalled_s[where] = 0.0
        self.hold_left_s[where] = 0.0
        self.turn[where] = 1.0
        self.failures[where] = 0
        self.event_position_m[where] = np.nan
        self.episode_open[where] = False
        self.episode_distance_m[where] = np.nan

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
        # Episodes end once the robot got resolved_m closer (or nearly arrived).
        done = self.episode_open & (
            (distance <= self.episode_distance_m - cfg.resolved_m) | (distance <= cfg.far_m)
        )
        self.resolved += done
        self.episode_open &= ~done
        progressed = distance < self.best_distance_m - cfg.progress_m
        self.progressed_since_event |= progressed
        self.best_distance_m = np.where(progressed, distance, self.best_distance_m)
        stall = np.where(self.turning, 0.0, self.dt_s)
        self.stalled_s = np.where(progressed, 0.0, self.stalled_s + stall)
        holding = self.hold_left_s > 0.0
        blocked = (
            ~holding
            & (self.stalled_s >= cfg.window_s)
            & (distance > cfg.far_m)
            & (self.active_rows > 0)
        )
        if np.any(blocked):
            # Keep right after progress. A robot that moved since its last rotation but
            # got no closer keeps its side (it is going round an obstacle, like a wall
            # follower); only a wedged one (it barely moved) switches sides and widens.
            shift = positions - self.event_position_m
            moved = np.sqrt(shift[:, 0] ** 2 + shift[:, 1] ** 2)
            again = blocked & (self.events > 0) & ~self.progressed_since_event
            wedged = again & ~(moved >= cfg.wedged_m)
            self.failures = np.where(blocked, np.where(wedged, self.failures + 1, 0), self.failures)
            self.turn = np.where(wedged, -self.turn, np.where(blocked & ~again, 1.0, self.turn))
            self.event_position_m = np.where(blocked[:, None], positions, self.event_position_m)
            opens = blocked & ~self.episode_open
            self.episodes += opens
            self.episode_distance_m = np.where(opens, distance, self.episode_distance_m)
            self.episode_open |= blocked
            self.events += blocked
            self.progressed_since_event &= ~blocked
            self.hold_left_s = np.where(blocked, cfg.hold_s * self._hold_scale, self.hold_left_s)
            self.stalled_s = np.where(blocked, 0.0, self.stalled_s)
            self.best_distance_m = np.where(blocked, distance, self.best_distance_m)
        self.blocked_s += np.where(self.episode_open, self.dt_s, 0.0)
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

    def observe(
        self, active_rows: NDArray[np.int64], turning: NDArray[np.bool_] | None = None
    ) -> None:
        """Record how many rows bound in each robot's last filter solve, and which robots
        were turning toward their safe velocity (unicycles, :func:`turning_toward`)."""
        self.active_rows = np.asarray(active_rows, dtype=np.int64).copy()
        if turning is None:
            self.turning = np.zeros(len(self.active_rows), dtype=bool)
        else:
            self.turning = np.asarray(turning, dtype=bool).copy()
