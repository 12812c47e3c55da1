"""What an agent tells operators about itself: its :class:`~cbfswarm.wire.AgentStatus`."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cbfswarm import wire
from cbfswarm.agent.neighbors import NeighborPose
from cbfswarm.agent.pipeline import StepCommand
from cbfswarm.agent.shares import ShareCounters
from cbfswarm.agent.staleness import NeighborTrust

__all__ = ["StatusInputs", "agent_status"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class StatusInputs:
    """Everything a status reports, gathered by the agent (see :func:`agent_status`).

    Attributes:
        robot: This robot's id.
        tick: The agent's last step.
        filter_status: Overrides the last command's status (``idle``, ``stale_pose``,
            ``awaiting_cell``, ``error``); ``None``: the command's.
        command: The last step's decision, or ``None`` (none yet, or braked).
        trust: The stale-data rule's verdicts of the last step, or ``None``.
        own: This robot's pose the step used, or ``None``.
        neighbor_positions: (k, 2) the neighbours the step used (m), or ``None``.
        goal_in_world: The current goal (m), or ``None``.
        duty: The last (left, right) duty cycles the driver sent.
        pose_age_s: Age of the own pose (s), or ``None``.
    """

    robot: str
    tick: int
    filter_status: str | None
    command: StepCommand | None
    trust: NeighborTrust | None
    own: NeighborPose | None
    neighbor_positions: FloatArray | None
    goal_in_world: FloatArray | None
    duty: tuple[float, float]
    pose_age_s: float | None


def agent_status(
    inputs: StatusInputs,
    *,
    safety_distance_m: float,
    neighbors_seen: int,
    infeasible_count: int,
    dropped_messages: int,
    decode_errors: int,
    last_error: str | None,
    uptime_s: float,
    deadlock_events: int,
    shares: ShareCounters | None = None,
) -> wire.AgentStatus:
    """The status message of ``inputs`` and the agent's counters."""
    command, own, goal, trust = inputs.command, inputs.own, inputs.goal_in_world, inputs.trust
    min_distance = min_barrier = None
    positions = inputs.neighbor_positions
    if own is not None and positions is not None and len(positions):
        gaps = positions - own.position_in_world
        min_distance = float(np.sqrt((gaps**2).sum(axis=1)).min())
        min_barrier = min_distance**2 - safety_distance_m**2
    return wire.AgentStatus(
        robot=inputs.robot,
        stamp_s=time.time(),
        tick=inputs.tick,
        filter_status=inputs.filter_status or (command.status.value if command else "idle"),
        active_constraints=command.active_rows if command else 0,
        solve_time_s=command.solve_time_s if command else 0.0,
        neighbors_seen=neighbors_seen,
        last_error=last_error[: wire.MAX_TEXT_LEN] if last_error else None,
        desired_vx_mps=float(command.desired[0]) if command else 0.0,
        desired_vy_mps=float(command.desired[1]) if command else 0.0,
        safe_vx_mps=float(command.safe[0]) if command else 0.0,
        safe_vy_mps=float(command.safe[1]) if command else 0.0,
        wheel_left=inputs.duty[0],
        wheel_right=inputs.duty[1],
        infeasible_count=infeasible_count,
        dropped_messages=dropped_messages,
        decode_errors=decode_errors,
        pose_age_s=inputs.pose_age_s,
        x_m=float(own.position_in_world[0]) if own else None,
        y_m=float(own.position_in_world[1]) if own else None,
        theta_rad=own.heading_rad if own else None,
        goal_x_m=float(goal[0]) if goal is not None else None,
        goal_y_m=float(goal[1]) if goal is not None else None,
        min_neighbor_distance_m=min_distance,
        min_barrier=min_barrier,
        uptime_s=uptime_s,
        deadlock_events=deadlock_events,
        stale_neighbors=int(trust.stale.sum()) if trust is not None else 0,
        uncooperative_neighbors=int(trust.uncooperative.sum()) if trust is not None else 0,
        share_messages=shares.messages_sent if shares is not None else 0,
        share_fallbacks=shares.fallbacks if shares is not None else 0,
        share_stale=shares.stale if shares is not None else 0,
    )
