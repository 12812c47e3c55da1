"""Where a realtime agent's poses come from: one small interface, three sources.

- :class:`PerRobotPoses`: one message per robot on its pose key, as a motion-capture
  relay (and the simulator) publishes them.
- :class:`Frames`: the simulator's frame, every pose of a tick in one message, so N
  agents cost the publisher N deliveries per tick instead of N^2.
- :class:`Cells`: only the frame of the grid cell the robot is in
  (:mod:`cbfswarm.wire.cells`), so what an agent receives does not grow with the swarm.

A source subscribes, stores every valid pose in the agent's
:class:`~cbfswarm.agent.neighbors.NeighborTable` (Zenoh threads), wakes a pose-triggered
loop, and may narrow the neighbour view before a step (:meth:`PoseSource.narrow`).
Lockstep agents take their poses from the simulator's ticks instead (the runtime).
"""

from __future__ import annotations

import abc
import contextlib
import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm import wire
from cbfswarm.agent.neighbors import NeighborTable, NeighborView
from cbfswarm.agent.runtime import bad_input
from cbfswarm.wire.cells import CELL_SWITCH_MARGIN_M, cell_distance_m, cell_of
from cbfswarm.wire.receive import Receiver

__all__ = [
    "POSE_SOURCES",
    "Cells",
    "Frames",
    "PerRobotPoses",
    "PoseSource",
    "SourceLink",
    "make_pose_source",
]

FloatArray = NDArray[np.float64]
PoseSourceName = Literal["poses", "frames", "cells"]
POSE_SOURCES: tuple[PoseSourceName, ...] = ("poses", "frames", "cells")


@dataclass
class SourceLink:
    """What a pose source shares with its agent.

    Attributes:
        session: The agent's Zenoh session.
        swarm: Swarm id.
        robot: This robot's id.
        neighbors: Where poses go.
        receiver: Decodes, checks and counts what arrives.
        wake: Called (on a Zenoh thread) when a pose the loop may step on arrives.
        count: Wraps a callback to count its samples as pose traffic.
    """

    session: zenoh.Session
    swarm: str
    robot: str
    neighbors: NeighborTable
    receiver: Receiver
    wake: Callable[[], None]
    count: Callable[[Callable[[zenoh.Sample], None]], Callable[[zenoh.Sample], None]]

    def take_pose(self, sample: zenoh.Sample) -> wire.Pose | None:
        """Decode, check and store a pose from a pose key (None if dropped)."""
        pose = self.receiver.decode(
            sample,
            wire.Pose,
            lambda p: bad_input.pose_problem(p, p.robot, time.time()),
            robot_key=True,
        )
        if pose is None:
            return None
        update = self.neighbors.update_all((pose,), time.monotonic())
        if update.jumped:
            self.report_jump("pose", update.jumped, sample)
            return None
        return pose

    def take_frame(self, sample: zenoh.Sample) -> wire.SimTick | None:
        """Decode, check and store a frame (whole swarm or one cell's); None if dropped."""
        frame = self.receiver.decode(sample, wire.SimTick, self.frame_problem)
        if frame is None:
            return None
        update = self.neighbors.update_all(frame.poses, time.monotonic())
        if update.jumped:
            # The other poses are plausible and stored; the suspect ones keep their track.
            self.report_jump("sim_tick", update.jumped, sample)
        return frame

    def report_jump(self, kind: str, robots: tuple[str, ...], sample: zenoh.Sample) -> None:
        """Count and log poses that failed the jump check (their previous track is kept)."""
        self.receiver.drop(
            kind,
            f"pose of {list(robots)[:5]} farther from the last than it can have moved "
            "(kept the previous)",
            sample.key_expr,
            "jump",
        )

    def frame_problem(self, frame: wire.SimTick) -> str | bad_input.Problem | None:
        """Why a frame or tick must be dropped, or None."""
        return bad_input.tick_problem(frame, time.time()) or self.receiver.stranger(
            [p.robot for p in frame.poses]
        )


class PoseSource(abc.ABC):
    """How a realtime agent learns poses (see the module docstring).

    Attributes:
        wakes_on_arrival: Whether the default realtime trigger is "step on each new
            pose" (frames and cells: one message per tick) rather than a timer.
    """

    wakes_on_arrival = True

    def __init__(self, link: SourceLink) -> None:
        self.link = link
        self._declared: list[Any] = []

    @abc.abstractmethod
    def declare(self) -> None:
        """Declare the subscriptions (undone by :meth:`close`)."""

    def narrow(self, own_position_in_world: FloatArray, view: NeighborView) -> NeighborView | None:
        """The neighbours the step may use; ``None``: unknown, the robot must not move."""
        return view

    def close(self) -> None:
        """Undeclare every subscription."""
        for declared in reversed(self._declared):
            with contextlib.suppress(Exception):
                declared.undeclare()
        self._declared.clear()

    def _subscribe(self, key: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        subscriber = self.link.session.declare_subscriber(key, self.link.count(callback))
        self._declared.append(subscriber)
        return subscriber


class PerRobotPoses(PoseSource):
    """Every robot's pose key (``cbfswarm/<swarm>/*/pose``); wakes on this robot's own."""

    wakes_on_arrival = False

    def declare(self) -> None:
        self._subscribe(wire.pose_key(self.link.swarm, "*"), self._on_pose)

    def _on_pose(self, sample: zenoh.Sample) -> None:
        pose = self.link.take_pose(sample)
        if pose is not None and pose.robot == self.link.robot:
            self.link.wake()


class Frames(PoseSource):
    """The simulator's whole-swarm frame (``cbfswarm/<swarm>/sim/tick``)."""

    def declare(self) -> None:
        self._subscribe(wire.sim_tick_key(self.link.swarm), self._on_frame)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        if self.link.take_frame(sample) is not None:
            self.link.wake()


class Cells(PoseSource):
    """The frame of the grid cell the robot is in (its own pose locates it at first).

    Args:
        link: Shared with the agent.
        cell_size_m: The grid's cell size (m); must match the simulator's (it is part of
            the key, so a mismatch hears nothing and the robot stays put).
    """

    def __init__(self, link: SourceLink, cell_size_m: float) -> None:
        super().__init__(link)
        self.cell_size_m = cell_size_m
        self._lock = threading.Lock()
        self._cell_subscribers: dict[tuple[int, int], Any] = {}
        self._cell_frames: dict[tuple[int, int], wire.SimTick] = {}
        self._own_pose_subscriber: Any = None

    def declare(self) -> None:
        # Its own pose locates it (and its cell) at first; from then on the cell's frame
        # carries it too, and this subscription is dropped (see narrow).
        self._own_pose_subscriber = self.link.session.declare_subscriber(
            wire.pose_key(self.link.swarm, self.link.robot), self.link.count(self._on_own_pose)
        )

    def _on_own_pose(self, sample: zenoh.Sample) -> None:
        if self.link.take_pose(sample) is not None:
            self.link.wake()  # located: the loop may subscribe to its cell at once

    def _on_cell(self, cell: tuple[int, int], sample: zenoh.Sample) -> None:
        frame = self.link.take_frame(sample)
        if frame is None:
            return
        with self._lock:
            # A late delivery for a cell already left must not come back as a member list.
            if cell not in self._cell_subscribers:
                return
            latest = self._cell_frames.get(cell)
            if latest is None or frame.tick > latest.tick:
                self._cell_frames[cell] = frame
        self.link.wake()

    def narrow(self, own_position_in_world: FloatArray, view: NeighborView) -> NeighborView | None:
        """Only robots of the current cell frame: one that left it is beyond the sensing
        radius, and its last pose must not linger as a ghost."""
        members = self._members(own_position_in_world)
        if members is None:
            return None
        keep = np.array([r in members for r in view.robots], dtype=bool)
        return NeighborView(
            tuple(r for r, k in zip(view.robots, keep, strict=True) if k),
            view.positions[keep],
            view.ages_s[keep],
            view.headings_rad[keep],
        )

    def _members(self, position_in_world: FloatArray) -> frozenset[str] | None:
        """Robots in the frame of the cell this robot is in, subscribing to it when the
        robot has just moved in. Until that frame arrives: the newest frame of a cell it
        came from, if it is still within :data:`~cbfswarm.wire.cells.CELL_SWITCH_MARGIN_M`
        of that cell (the frame then still covers the sensing radius). ``None`` when no
        frame covers it."""
        cell = cell_of(position_in_world, self.cell_size_m)
        new_subscriber = None
        if cell not in self._cell_subscribers:
            key = wire.sim_cell_key(self.link.swarm, self.cell_size_m, *cell)
            new_subscriber = self.link.session.declare_subscriber(
                key, self.link.count(functools.partial(self._on_cell, cell))
            )
        with self._lock:
            if new_subscriber is not None:
                self._cell_subscribers[cell] = new_subscriber
            frame = self._cell_frames.get(cell)
            if frame is None:
                near = [
                    f
                    for c, f in self._cell_frames.items()
                    if cell_distance_m(position_in_world, c, self.cell_size_m)
                    <= CELL_SWITCH_MARGIN_M
                ]
                frame = max(near, key=lambda f: f.tick, default=None)
                left: list[Any] = []
            else:
                left = [
                    self._cell_subscribers.pop(c) for c in list(self._cell_subscribers) if c != cell
                ]
                for old in [c for c in self._cell_frames if c != cell]:
                    del self._cell_frames[old]
        for subscriber in left:
            with contextlib.suppress(Exception):
                subscriber.undeclare()
        if frame is None:
            return None
        if self._own_pose_subscriber is not None and cell in self._cell_frames:
            with contextlib.suppress(Exception):
                self._own_pose_subscriber.undeclare()
            self._own_pose_subscriber = None
        return frozenset(p.robot for p in frame.poses)

    def close(self) -> None:
        with self._lock:
            subscribers = [*self._cell_subscribers.values(), self._own_pose_subscriber]
            self._cell_subscribers.clear()
            self._own_pose_subscriber = None
        for subscriber in subscribers:
            if subscriber is not None:
                with contextlib.suppress(Exception):
                    subscriber.undeclare()
        super().close()


def make_pose_source(name: str, link: SourceLink, cell_size_m: float) -> PoseSource:
    """The pose source called ``name`` (one of :data:`POSE_SOURCES`)."""
    if name == "poses":
        return PerRobotPoses(link)
    if name == "frames":
        return Frames(link)
    return Cells(link, cell_size_m)
