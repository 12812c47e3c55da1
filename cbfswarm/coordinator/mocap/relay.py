"""The relay: rig frames in, one ``Pose`` per configured body out, with counters."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import zenoh

from cbfswarm.coordinator.mocap.config import BodyMapping, MocapConfig
from cbfswarm.coordinator.mocap.geometry import PlanarPose, project_to_arena
from cbfswarm.wire import Pose, pose_key, validate_id

__all__ = ["MocapRelay", "RelayCounters", "Rig", "relay_frames"]

log = logging.getLogger("cbfswarm.coordinator.mocap")


class _Quaternion(Protocol):
    @property
    def w(self) -> float: ...
    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def z(self) -> float: ...


class _RigidBody(Protocol):
    @property
    def position(self) -> Sequence[float]: ...
    @property
    def rotation(self) -> _Quaternion: ...


class Rig(Protocol):
    """What the relay needs of a ``motioncapture.MotionCapture`` object."""

    def waitForNextFrame(self) -> None: ...  # noqa: N802 - the binding's name

    @property
    def rigidBodies(self) -> Mapping[str, _RigidBody]: ...  # noqa: N802


@dataclass(slots=True)
class RelayCounters:
    """What the relay has done so far (all counts since start).

    Attributes:
        frames: Frames received from the rig.
        poses_published: Poses put on Zenoh.
        bodies_missing: (frame, configured body) pairs where the body was not in the frame.
        unknown_bodies_ignored: (frame, body) pairs of bodies the file does not map.
        non_finite_dropped: Samples with a non-finite position or quaternion.
        degenerate_dropped: Samples with a zero quaternion or a vertical body x axis.
        publish_errors: Zenoh puts that raised.
        published_by_robot: Poses published per robot id.
        first_frame_monotonic_s: ``time.monotonic()`` of the first frame (None before).
        last_frame_monotonic_s: ``time.monotonic()`` of the latest frame (None before).
    """

    frames: int = 0
    poses_published: int = 0
    bodies_missing: int = 0
    unknown_bodies_ignored: int = 0
    non_finite_dropped: int = 0
    degenerate_dropped: int = 0
    publish_errors: int = 0
    published_by_robot: dict[str, int] = field(default_factory=dict)
    first_frame_monotonic_s: float | None = None
    last_frame_monotonic_s: float | None = None

    @property
    def measured_rate_hz(self) -> float | None:
        """Mean frame rate so far (Hz), or None before the second frame."""
        first, last = self.first_frame_monotonic_s, self.last_frame_monotonic_s
        if first is None or last is None or self.frames < 2 or last <= first:
            return None
        return (self.frames - 1) / (last - first)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready counters, with ``measured_rate_hz``."""
        data = asdict(self)
        data["measured_rate_hz"] = self.measured_rate_hz
        return data

    def describe(self) -> str:
        """One status line for operators."""
        rate = self.measured_rate_hz
        return (
            f"frames {self.frames}"
            + (f" ({rate:.1f} Hz)" if rate is not None else "")
            + f", poses {self.poses_published}, missing {self.bodies_missing}, "
            f"unknown {self.unknown_bodies_ignored}, dropped "
            f"{self.non_finite_dropped + self.degenerate_dropped}"
        )


class MocapRelay:
    """Publishes each frame's mapped rigid bodies as poses on their robots' keys.

    Declares one publisher per configured robot on the given session (never closed
    here: it belongs to the caller); :meth:`close` undeclares them. Not thread-safe:
    call :meth:`publish_frame` from one thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        config: MocapConfig,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.swarm = validate_id("swarm", swarm)
        self.config = config
        self.counters = RelayCounters(published_by_robot={r: 0 for r in config.robot_ids})
        self._clock = clock
        self._bodies = config.by_body_name
        self._unknown_seen: set[str] = set()
        self._missing_streak: dict[str, int] = {}
        self._publishers = {
            body.robot: session.declare_publisher(pose_key(self.swarm, body.robot))
            for body in config.bodies
        }

    def publish_frame(self, bodies: Mapping[str, _RigidBody]) -> int:
        """Publish one rig frame (``rig.rigidBodies`` right after ``waitForNextFrame``).

        Every pose of the frame carries the same stamp: wall-clock time (s) when this
        is called. Returns the number of poses published.
        """
        stamp_s = self._clock()
        now = time.monotonic()
        counters = self.counters
        counters.frames += 1
        if counters.first_frame_monotonic_s is None:
            counters.first_frame_monotonic_s = now
        counters.last_frame_monotonic_s = now
        for name in bodies:
            if name not in self._bodies:
                counters.unknown_bodies_ignored += 1
                if name not in self._unknown_seen and len(self._unknown_seen) < 1000:
                    self._unknown_seen.add(name)
                    log.info("ignoring rigid body %r: not in the bodies file", name)
        published = 0
        for name, mapping in self._bodies.items():
            body = bodies.get(name)
            if body is None:
                counters.bodies_missing += 1
                streak = self._missing_streak.get(name, 0) + 1
                self._missing_streak[name] = streak
                if streak == 1:
                    log.warning("rigid body %r (robot %s) not in the frame", name, mapping.robot)
                continue
            if self._missing_streak.pop(name, 0):
                log.info("rigid body %r (robot %s) is back", name, mapping.robot)
            pose = self._project(body, mapping)
            if pose is None:
                continue
            message = Pose(
                robot=mapping.robot,
                stamp_s=stamp_s,
                frame=self.config.frame,
                x_m=pose.x_in_arena_m,
                y_m=pose.y_in_arena_m,
                theta_rad=pose.heading_in_arena_rad,
                source="mocap",
                tick=None,
            )
            try:
                self._publishers[mapping.robot].put(message.encode())
            except Exception as error:  # a closed session or a transport error
                counters.publish_errors += 1
                log.debug("cannot publish the pose of %s: %s", mapping.robot, error)
                continue
            counters.poses_published += 1
            counters.published_by_robot[mapping.robot] += 1
            published += 1
        return published

    def _project(self, body: _RigidBody, mapping: BodyMapping) -> PlanarPose | None:
        try:
            position = [float(v) for v in body.position]
            q = body.rotation
            rotation = (float(q.w), float(q.x), float(q.y), float(q.z))
        except (TypeError, ValueError):
            self.counters.non_finite_dropped += 1
            return None
        if len(position) != 3 or not all(map(math.isfinite, (*position, *rotation))):
            self.counters.non_finite_dropped += 1
            return None
        pose = project_to_arena(position, rotation, self.config.arena, mapping.heading_offset_rad)
        if pose is None:
            self.counters.degenerate_dropped += 1
        return pose

    def close(self) -> None:
        """Undeclare the publishers (idempotent)."""
        publishers, self._publishers = self._publishers, {}
        for publisher in publishers.values():
            try:
                publisher.undeclare()
            except Exception:  # the session may already be closed
                log.debug("publisher undeclare failed", exc_info=True)

    def __enter__(self) -> MocapRelay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def relay_frames(
    rig: Rig,
    relay: MocapRelay,
    stop: threading.Event,
    max_frames: int | None = None,
    on_frame: Callable[[RelayCounters], None] | None = None,
) -> RelayCounters:
    """Wait for rig frames and publish them until ``stop`` is set (or ``max_frames``).

    ``rig.waitForNextFrame()`` blocks (the binding releases the GIL) until the rig sends
    a frame, so ``stop`` is seen at the next frame.
    """
    while not stop.is_set():
        if max_frames is not None and relay.counters.frames >= max_frames:
            break
        rig.waitForNextFrame()
        if stop.is_set():
            break
        relay.publish_frame(rig.rigidBodies)
        if on_frame is not None:
            on_frame(relay.counters)
    return relay.counters
