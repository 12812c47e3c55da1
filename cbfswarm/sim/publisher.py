"""What the simulator process publishes: the world's state, as a motion-capture rig would.

At every tick one :class:`~cbfswarm.wire.SimTick` with all poses (lockstep agents answer
it), each :class:`~cbfswarm.wire.Pose` on its own key (for outside tools), and with a
cell size one frame per grid cell (:mod:`cbfswarm.wire.cells`); everything through the
fault injector when faults are injected.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm.wire import Pose, SimTick, pose_key, sim_cell_key, sim_tick_key
from cbfswarm.wire.cells import cells_covering
from cbfswarm.wire.faults import FaultConfig, FaultInjector

__all__ = ["POSE_FRAME", "POSE_SOURCE", "StatePublisher"]

FloatArray = NDArray[np.float64]

POSE_FRAME = "world"
POSE_SOURCE = "sim"


class StatePublisher:
    """Publishes the simulated world's state over ``session`` (the caller owns it).

    Args:
        session: An open Zenoh session.
        swarm: Swarm id.
        robot_ids: The robots, in the order of the state arrays.
        dt_s: Simulation step (a tick's simulated time is ``tick * dt_s``).
        cell_size_m: Also publish one frame per grid cell of this size; ``None``: none.
        faults: Faults injected into everything published; ``None`` for none.
        lockstep: Whether every tick must reach every agent (the tick publisher then
            blocks when a subscriber's queue is full); realtime frames are dropped
            instead, as a newer one supersedes them and the world's clock must not wait.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        robot_ids: tuple[str, ...],
        dt_s: float,
        cell_size_m: float | None,
        faults: FaultConfig | None,
        lockstep: bool = True,
    ) -> None:
        self.lockstep = lockstep
        self.session = session
        self.swarm = swarm
        self.robot_ids = robot_ids
        self.dt_s = dt_s
        self.cell_size_m = cell_size_m
        # Key builders validate the ids (raise InvalidParameterError for a bad one).
        self._pose_keys = [pose_key(swarm, robot) for robot in robot_ids]
        self._tick_key = sim_tick_key(swarm)
        self._faults = FaultInjector(faults) if faults is not None else None
        self._tick_publisher: zenoh.Publisher  # declare() sets them
        self._pose_publishers: list[zenoh.Publisher] = []

    def declare(self, publishers: list[zenoh.Publisher]) -> None:
        """Declare the tick publisher and one pose publisher per robot, each appended to
        ``publishers`` as soon as it exists (the caller undeclares them)."""
        # Lockstep cannot afford a lost tick: block rather than drop when the queue
        # is full (Zenoh's default for put is to drop). Realtime: drop; a starved
        # subscriber blocked the world's loop, and its signal handler with it.
        self._tick_publisher = self.session.declare_publisher(
            self._tick_key,
            express=True,
            congestion_control=(
                zenoh.CongestionControl.BLOCK if self.lockstep else zenoh.CongestionControl.DROP
            ),
        )
        publishers.append(self._tick_publisher)
        start = len(publishers)
        publishers.extend(
            self.session.declare_publisher(key, express=True) for key in self._pose_keys
        )
        self._pose_publishers = publishers[start:]

    def close(self) -> None:
        """Stop the fault injector, if any (messages still in flight are lost)."""
        if self._faults is not None:
            self._faults.close()

    def fault_stats(self) -> dict[str, int] | None:
        """The fault injector's counters, or ``None`` without faults."""
        return None if self._faults is None else asdict(self._faults.stats)

    def _put(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        """Publish, through the fault injector when there is one."""
        if self._faults is None:
            publisher.put(payload)
        else:
            self._faults.put(lambda: publisher.put(payload))

    def _put_key(self, key: str, payload: bytes) -> None:
        """Put on a key without a declared publisher (cells come and go)."""

        def send() -> None:
            self.session.put(key, payload, express=True)

        if self._faults is None:
            send()
        else:
            self._faults.put(send)

    def poses(
        self, positions: FloatArray, headings: FloatArray, tick: int | None, stamp_s: float
    ) -> list[Pose]:
        return [
            Pose(
                robot,
                stamp_s,
                POSE_FRAME,
                float(positions[i, 0]),
                float(positions[i, 1]),
                float(headings[i]),
                POSE_SOURCE,
                tick,
            )
            for i, robot in enumerate(self.robot_ids)
        ]

    def publish_poses(
        self, positions: FloatArray, headings: FloatArray, tick: int | None, stamp_s: float
    ) -> None:
        """Each robot's pose on its own key (no SimTick: nobody is asked to answer)."""
        for publisher, pose in zip(
            self._pose_publishers, self.poses(positions, headings, tick, stamp_s), strict=True
        ):
            self._put(publisher, pose.encode())

    def publish_tick(
        self, tick: int, positions: FloatArray, headings: FloatArray, stamp_s: float
    ) -> None:
        """SimTick ``tick``, the cells' frames and the poses, all stamped ``stamp_s``."""
        poses = self.poses(positions, headings, tick, stamp_s)
        message = SimTick(tick, tick * self.dt_s, stamp_s, tuple(poses))
        self._put(self._tick_publisher, message.encode())
        if self.cell_size_m is not None:
            self._publish_cells(tick, poses, positions, stamp_s)
        for publisher, pose in zip(self._pose_publishers, poses, strict=True):
            self._put(publisher, pose.encode())

    def _publish_cells(
        self, tick: int, poses: list[Pose], positions: FloatArray, stamp_s: float
    ) -> None:
        assert self.cell_size_m is not None
        sim_time_s = tick * self.dt_s
        for (cell_x, cell_y), members in cells_covering(positions, self.cell_size_m).items():
            frame = SimTick(tick, sim_time_s, stamp_s, tuple(poses[i] for i in members))
            key = sim_cell_key(self.swarm, self.cell_size_m, cell_x, cell_y)
            payload = frame.encode()
            # A cell nobody is in has no subscriber: Zenoh sends nothing for it.
            self._put_key(key, payload)
