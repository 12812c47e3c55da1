"""Pose intake and trust: what an agent knows of its neighbours, and how far it trusts it.

Zenoh callbacks feed the :class:`~cbfswarm.agent.neighbors.NeighborTable` (per-robot poses
and frames through a :mod:`~cbfswarm.agent.runtime.pose_sources` source; lockstep ticks
here) and the liveliness of every agent; the control loop asks :meth:`PoseIntake.trust_in`
for the stale-data rule's terms (:mod:`cbfswarm.agent.staleness`) of the neighbours it
steps with.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm import wire
from cbfswarm.agent.neighbors import NeighborPose, NeighborTable
from cbfswarm.agent.runtime import bad_input
from cbfswarm.agent.runtime.options import MAX_EVENTS, AgentReport
from cbfswarm.agent.staleness import NeighborTrust, StalenessPolicy
from cbfswarm.wire.receive import Receiver

__all__ = ["FrameView", "PoseIntake"]

log = logging.getLogger("cbfswarm.agent")

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FrameView:
    """One lockstep tick as this robot steps on it.

    Attributes:
        own: This robot's pose.
        robots: The neighbours' ids.
        positions: (k, 2) their positions (m).
        headings_rad: (k,) their headings (rad).
    """

    own: NeighborPose
    robots: tuple[str, ...]
    positions: FloatArray
    headings_rad: FloatArray


class PoseIntake:
    """Neighbours' poses and liveliness, and the trust in each.

    Args:
        robot: This robot's id.
        neighbors: The neighbour table (shared with the pose source).
        staleness: The stale-data rule.
        receiver: Decodes, checks and counts.
        report: The agent's counters (messages, liveliness events, agents lost).
        lock: Guards the report (shared with the agent).
        liveliness_grace_s: How long a robot seen without an ``alive`` token still
            counts as cooperating.
    """

    def __init__(
        self,
        robot: str,
        neighbors: NeighborTable,
        staleness: StalenessPolicy,
        receiver: Receiver,
        report: AgentReport,
        lock: threading.Lock,
        liveliness_grace_s: float,
    ) -> None:
        self.robot = robot
        self.neighbors = neighbors
        self.staleness = staleness
        self.receiver = receiver
        self.report = report
        self._lock = lock
        self.liveliness_grace_s = liveliness_grace_s
        self._lost: set[str] = set()  # robots whose token was withdrawn and not yet back

    def counted(self, callback: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        """``callback`` counting every sample it gets in ``report.pose_messages`` once the
        run is on (from the first pose carrying a simulator tick: the simulator's startup
        chatter is not the steady state)."""

        def counting(sample: zenoh.Sample) -> None:
            report = self.report
            if report.run_started_s is not None:
                size = len(sample.payload)
                with self._lock:
                    report.pose_messages += 1
                    report.pose_bytes += size
                    report.last_pose_message_s = time.monotonic()
            callback(sample)

        return counting

    def frame_problem(self, frame: wire.SimTick) -> str | bad_input.Problem | None:
        """Why a lockstep frame is unusable (stamped in the future, strangers), or None."""
        return bad_input.tick_problem(frame, time.time()) or self.receiver.stranger(
            [p.robot for p in frame.poses]
        )

    def frame(self, tick: wire.SimTick, now_s: float) -> FrameView | None:
        """Store a lockstep tick's poses; this robot's view of it (None: not its tick to
        answer, e.g. its own pose failed the jump check, or it has no pose of its own)."""
        update = self.neighbors.update_all(tick.poses, now_s)
        if update.jumped:
            self.receiver.drop(
                "sim_tick",
                f"tick {tick.tick}: pose of {list(update.jumped)[:5]} farther from the last "
                "than it can have moved (kept the previous)",
                category="jump",
            )
        if self.robot in update.jumped:
            return None  # not this robot's tick: the genuine one is answered
        own: NeighborPose | None = None
        others = []
        ids = []
        headings = []
        for pose in tick.poses:
            if pose.robot == self.robot:
                own = NeighborPose.of(pose, now_s)
                continue
            kept = self.neighbors.get(pose.robot) if pose.robot in update.jumped else None
            if kept is None:
                others.append((pose.x_m, pose.y_m))
                headings.append(pose.theta_rad)
            else:
                others.append((float(kept.position_in_world[0]), float(kept.position_in_world[1])))
                headings.append(kept.heading_rad)
            ids.append(pose.robot)
        if own is None:
            return None
        positions = np.array(others, dtype=np.float64).reshape(-1, 2)
        return FrameView(own, tuple(ids), positions, np.array(headings, dtype=np.float64))

    def trust_in(
        self,
        robots: tuple[str, ...],
        ages_s: FloatArray,
        own_age_s: float,
        now_s: float,
        own_error_m: float | None = None,
    ) -> NeighborTrust:
        """The stale-data rule's distances, shares and speed bounds for ``robots``."""
        return self.staleness.assess(
            ages_s,
            own_age_s,
            self.neighbors.cooperative(robots, now_s, self.liveliness_grace_s),
            self.neighbors.lost_for(robots, now_s),
            own_error_m,
        )

    def on_alive(self, sample: zenoh.Sample) -> None:
        """Zenoh callback of the ``alive`` liveliness tokens."""
        robot = self.receiver.key_robot(sample, wire.ALIVE_TOPIC)
        if robot is None or robot == self.robot:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        self.neighbors.set_alive(robot, alive, time.monotonic())
        now_wall = time.time()
        with self._lock:
            # A token seen again after it was withdrawn: the robot rejoined.
            changed = not alive or robot in self._lost
            if alive:
                self._lost.discard(robot)
            else:
                self._lost.add(robot)
            events = self.report.liveliness_events
            if changed and len(events) < MAX_EVENTS:
                events.append((robot, "back" if alive else "lost", now_wall))
        if not alive:
            with self._lock:
                self.report.agents_lost[robot] = now_wall
            log.warning(
                "%s: agent %s is gone (liveliness token withdrawn): full responsibility at "
                "its last pose",
                self.robot,
                robot,
            )
