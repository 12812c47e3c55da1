"""Neighbour table: the latest pose of every other robot, with its age.

Zenoh delivers poses on its own threads while the control loop reads the table, so
every access takes a lock. A pose older than the one stored (by ``stamp_s``) is an
out-of-order delivery and is dropped; the table counts such drops, once per message.

A pose that puts its robot farther from its stored pose than physics allows (the
*jump check*: more than ``jump_speed_mps`` times the time between the two, plus
:data:`JUMP_MARGIN_M`) is suspect: a spoofed or corrupted pose. It is not stored (the
previous track is kept) and the caller counts and reports it. The time between two poses
is what they claim (tick difference times the tick period, else stamp difference), but
never more than the time between their arrivals plus :data:`JUMP_SLACK_S`: a spoofed
pose cannot buy itself room by claiming a far tick or stamp. A robot that really was
moved (picked up) is accepted again once that much time has passed since its last
stored pose.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "JUMP_MARGIN_M",
    "JUMP_SLACK_S",
    "FrameUpdate",
    "NeighborPose",
    "NeighborTable",
    "NeighborView",
    "Pose",
]

JUMP_MARGIN_M = 0.05
"""Displacement any two poses of one robot may differ by beyond its motion (m):
measurement noise and rounding."""

JUMP_SLACK_S = 0.1
"""How much longer than the time between their arrivals two poses may claim to be
apart (s): network jitter and bursts of delayed poses."""

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class Pose(Protocol):
    """What the table reads of a pose (:class:`cbfswarm.wire.Pose` has it; the filter
    math imports no wire type)."""

    @property
    def robot(self) -> str: ...
    @property
    def x_m(self) -> float: ...
    @property
    def y_m(self) -> float: ...
    @property
    def theta_rad(self) -> float: ...
    @property
    def stamp_s(self) -> float: ...
    @property
    def tick(self) -> int | None: ...


@dataclass(frozen=True)
class NeighborPose:
    """A robot's latest known pose.

    Attributes:
        robot: Robot id.
        position_in_world: (2,) position (m).
        heading_rad: Heading (rad).
        stamp_s: When it was measured (the pose's own stamp, s).
        received_s: When this process received it (``time.monotonic()``, s).
        tick: Simulation tick in lockstep mode, else ``None``.
    """

    robot: str
    position_in_world: FloatArray
    heading_rad: float
    stamp_s: float
    received_s: float
    tick: int | None

    @classmethod
    def of(cls, pose: Pose, received_s: float) -> NeighborPose:
        """The table entry of a received pose."""
        return cls(
            pose.robot,
            np.array([pose.x_m, pose.y_m]),
            pose.theta_rad,
            pose.stamp_s,
            received_s,
            pose.tick,
        )

    def age_s(self, now_s: float, now_wall_s: float | None = None) -> float:
        """Age of the pose (s): time since reception (``now_s`` on the clock of
        ``received_s``), or, given the wall clock ``now_wall_s``, time since the pose was
        measured if that is longer (it includes the network delay; it needs the
        publisher's clock to be synchronized with this one)."""
        age = max(0.0, now_s - self.received_s)
        if now_wall_s is not None:
            age = max(age, now_wall_s - self.stamp_s)
        return age


@dataclass(frozen=True)
class NeighborView:
    """The neighbours a robot's QP uses, in a stable order (sorted by id).

    Attributes:
        robots: Their ids.
        positions: (k, 2) positions (m).
        ages_s: (k,) ages of the poses (s, see :meth:`NeighborPose.age_s`).
        headings_rad: (k,) headings (rad): near-identity unicycles keep the neighbours'
            look-ahead points apart.
    """

    robots: tuple[str, ...]
    positions: FloatArray
    ages_s: FloatArray
    headings_rad: FloatArray


@dataclass(frozen=True)
class FrameUpdate:
    """What :meth:`NeighborTable.update_all` did with the poses of one message.

    Attributes:
        older: Poses not stored because a newer one of their robot was.
        jumped: Robots whose pose failed the jump check (not stored).
    """

    older: int
    jumped: tuple[str, ...]


class NeighborTable:
    """Latest pose per robot, shared between Zenoh callbacks and the control loop.

    Args:
        jump_speed_mps: Fastest a robot can move (m/s) for the jump check; ``None``:
            no jump check.
        tick_period_s: Simulated time per tick (s), to time poses that carry ticks.
    """

    def __init__(
        self, jump_speed_mps: float | None = None, tick_period_s: float | None = None
    ) -> None:
        self._lock = threading.Lock()
        self._poses: dict[str, NeighborPose] = {}
        self._first_seen_s: dict[str, float] = {}
        self._alive: set[str] = set()
        self._lost_s: dict[str, float] = {}
        self.jump_speed_mps = jump_speed_mps
        self.tick_period_s = tick_period_s
        self.out_of_order = 0
        """Poses dropped because a newer one was already stored."""
        self.out_of_order_messages = 0
        """Messages (a pose, a frame, a tick) of which some pose was dropped because a
        newer one was already stored: each counts once however many poses it carries."""
        self.jumps = 0
        """Poses not stored because they failed the jump check."""
        self.version = 0
        """Counts the poses stored and the liveliness changes: equal versions, the same
        table (a realtime agent does not answer the same data twice)."""

    # ------------------------------------------------------------- liveliness
    def set_alive(self, robot: str, alive: bool, now_s: float) -> None:
        """Record that ``robot``'s agent declared (``True``) or withdrew (``False``) its
        liveliness token (a withdrawal is what Zenoh reports on a crash or lease expiry)."""
        with self._lock:
            self.version += 1
            if alive:
                self._alive.add(robot)
                self._lost_s.pop(robot, None)
            elif robot in self._alive:
                self._alive.discard(robot)
                self._lost_s[robot] = now_s

    def lost_since(self, robot: str) -> float | None:
        """When ``robot``'s token was withdrawn (``time.monotonic()``), or ``None``."""
        with self._lock:
            return self._lost_s.get(robot)

    def lost_for(self, robots: tuple[str, ...], now_s: float) -> FloatArray:
        """For each robot, seconds since its token was withdrawn; NaN if it was not."""
        with self._lock:
            return np.array(
                [now_s - self._lost_s[r] if r in self._lost_s else np.nan for r in robots],
                dtype=np.float64,
            )

    def cooperative(self, robots: tuple[str, ...], now_s: float, grace_s: float) -> BoolArray:
        """Whether each robot's agent is alive and so takes its half of each pair row.

        A robot is cooperative while its liveliness token is declared. One whose token
        was withdrawn is not. One never seen with a token is given ``grace_s`` after its
        first pose (tokens and poses travel separately), then counts as not cooperative
        (a robot without an agent, e.g. a manually driven one)."""
        with self._lock:
            return np.array(
                [
                    r in self._alive
                    or (
                        r not in self._lost_s
                        and now_s - self._first_seen_s.get(r, now_s) <= grace_s
                    )
                    for r in robots
                ],
                dtype=bool,
            )

    def update(self, pose: Pose, received_s: float) -> bool:
        """Store ``pose`` unless a newer pose of that robot is already known or it fails
        the jump check (counted as one message)."""
        result = self.update_all((pose,), received_s)
        return not result.older and not result.jumped

    def update_all(self, poses: tuple[Pose, ...], received_s: float) -> FrameUpdate:
        """Store the poses of one message (a pose, a frame or a tick), each unless a newer
        pose of its robot is known or it fails the jump check."""
        older = 0
        jumped: list[str] = []
        with self._lock:
            for pose in poses:
                known = self._poses.get(pose.robot)
                if known is not None and pose.stamp_s < known.stamp_s:
                    older += 1
                    continue
                if known is not None and self._jumps(known, pose, received_s):
                    jumped.append(pose.robot)
                    continue
                self._poses[pose.robot] = NeighborPose.of(pose, received_s)
                self._first_seen_s.setdefault(pose.robot, received_s)
                self.version += 1
            self.out_of_order += older
            self.out_of_order_messages += int(older > 0)
            self.jumps += len(jumped)
        return FrameUpdate(older, tuple(jumped))

    def _jumps(self, known: NeighborPose, pose: Pose, received_s: float) -> bool:
        """Whether ``pose`` is farther from ``known`` than its robot can have moved."""
        if self.jump_speed_mps is None:
            return False
        if known.tick is not None and pose.tick is not None and self.tick_period_s is not None:
            claimed_s = (pose.tick - known.tick) * self.tick_period_s
        else:
            claimed_s = pose.stamp_s - known.stamp_s
        elapsed_s = max(0.0, min(claimed_s, received_s - known.received_s + JUMP_SLACK_S))
        reach_m = self.jump_speed_mps * elapsed_s + JUMP_MARGIN_M
        moved_m = math.hypot(
            pose.x_m - float(known.position_in_world[0]),
            pose.y_m - float(known.position_in_world[1]),
        )
        return moved_m > reach_m

    def get(self, robot: str) -> NeighborPose | None:
        """The latest pose of ``robot``, or ``None`` if never heard of."""
        with self._lock:
            return self._poses.get(robot)

    def remove(self, robot: str) -> None:
        """Forget ``robot`` (only once it can no longer be there)."""
        with self._lock:
            self._poses.pop(robot, None)

    def robots(self) -> tuple[str, ...]:
        """Every robot with a known pose, sorted."""
        with self._lock:
            return tuple(sorted(self._poses))

    def within(
        self,
        position_in_world: FloatArray,
        radius_m: float,
        now_s: float,
        exclude: str | None = None,
        now_wall_s: float | None = None,
    ) -> NeighborView:
        """Robots within ``radius_m`` of ``position_in_world``, sorted by id (ages as in
        :meth:`NeighborPose.age_s`)."""
        with self._lock:
            entries = sorted(
                (p for r, p in self._poses.items() if r != exclude), key=lambda p: p.robot
            )
        if not entries:
            return NeighborView((), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        positions = np.array([p.position_in_world for p in entries])
        gap = positions - position_in_world
        near = (
            np.sqrt(gap[:, 0] ** 2 + gap[:, 1] ** 2) <= radius_m
            if math.isfinite(radius_m)
            else np.ones(len(entries), bool)
        )
        chosen = [p for p, keep in zip(entries, near, strict=True) if keep]
        return NeighborView(
            tuple(p.robot for p in chosen),
            positions[near],
            np.array([p.age_s(now_s, now_wall_s) for p in chosen]),
            np.array([p.heading_rad for p in chosen], dtype=np.float64),
        )

    def older_than(self, now_s: float, age_s: float) -> tuple[str, ...]:
        """Robots whose latest pose is older than ``age_s`` (s)."""
        with self._lock:
            return tuple(sorted(r for r, p in self._poses.items() if p.age_s(now_s) > age_s))
