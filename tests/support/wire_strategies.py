"""Hypothesis strategies of every wire message (valid by construction)."""

from __future__ import annotations

from hypothesis import strategies as st

from cbfswarm import wire as proto
from cbfswarm.wire import (
    MAX_TEXT_LEN,
    AgentStatus,
    DesiredVelocity,
    Goal,
    GoalAck,
    Message,
    Pose,
    SafeVelocity,
    ShareClaims,
    SimTick,
    WheelCommand,
)

ids = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
robot_ids = ids.filter(lambda s: s != "sim")
tokens = st.from_regex(r"[A-Za-z0-9_./-]{1,64}", fullmatch=True)
texts = st.text(max_size=MAX_TEXT_LEN)
finite = st.floats(allow_nan=False, allow_infinity=False)
positions = st.floats(min_value=-proto.MAX_ABS_POSITION_M, max_value=proto.MAX_ABS_POSITION_M)
non_negative = st.floats(min_value=0.0, max_value=proto.MAX_STAMP_S)  # stamps, durations
angles = st.floats(min_value=-proto.MAX_ABS_ANGLE_RAD, max_value=proto.MAX_ABS_ANGLE_RAD)
speeds = st.floats(min_value=-proto.MAX_ABS_SPEED_MPS, max_value=proto.MAX_ABS_SPEED_MPS)
rates = st.floats(min_value=-proto.MAX_ABS_TURN_RATE_RADPS, max_value=proto.MAX_ABS_TURN_RATE_RADPS)
distances = st.floats(min_value=0.0, max_value=1e7)
barriers = st.floats(min_value=-1e14, max_value=1e14)
duty = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)
counts = st.integers(min_value=0, max_value=proto.MAX_INT)
ticks = st.none() | counts

poses = st.builds(
    Pose,
    robot=robot_ids,
    stamp_s=non_negative,
    frame=tokens,
    x_m=positions,
    y_m=positions,
    theta_rad=angles,
    source=st.sampled_from(sorted(proto.POSE_SOURCES)),
    tick=ticks,
)
wheel_commands = st.builds(
    WheelCommand,
    robot=robot_ids,
    stamp_s=non_negative,
    left=duty,
    right=duty,
    v_mps=speeds,
    omega_radps=rates,
    tick=ticks,
)
goals = st.builds(
    Goal,
    robot=robot_ids,
    x_m=positions,
    y_m=positions,
    heading_rad=st.none() | angles,
    stamp_s=non_negative,
    issuer=ids,
)
goal_acks = st.builds(
    GoalAck,
    robot=robot_ids,
    accepted=st.booleans(),
    reason=texts,
    stamp_s=non_negative,
    issuer=ids,
    goal_stamp_s=st.none() | non_negative,
)
agent_statuses = st.builds(
    AgentStatus,
    robot=robot_ids,
    stamp_s=non_negative,
    tick=counts,
    filter_status=tokens,
    active_constraints=counts,
    solve_time_s=non_negative,
    neighbors_seen=counts,
    last_error=st.none() | texts,
    desired_vx_mps=speeds,
    desired_vy_mps=speeds,
    safe_vx_mps=speeds,
    safe_vy_mps=speeds,
    wheel_left=duty,
    wheel_right=duty,
    infeasible_count=counts,
    dropped_messages=counts,
    decode_errors=counts,
    pose_age_s=st.none() | non_negative,
    x_m=st.none() | positions,
    y_m=st.none() | positions,
    theta_rad=st.none() | angles,
    goal_x_m=st.none() | positions,
    goal_y_m=st.none() | positions,
    min_neighbor_distance_m=st.none() | distances,
    min_barrier=st.none() | barriers,
    uptime_s=non_negative,
)
desired_velocities = st.builds(
    DesiredVelocity,
    robot=robot_ids,
    stamp_s=non_negative,
    tick=counts,
    vx_mps=speeds,
    vy_mps=speeds,
)
safe_velocities = st.builds(
    SafeVelocity,
    robot=robot_ids,
    stamp_s=non_negative,
    tick=counts,
    vx_mps=speeds,
    vy_mps=speeds,
    status=tokens,
)
sim_ticks = st.builds(
    SimTick,
    tick=counts,
    sim_time_s=non_negative,
    stamp_s=non_negative,
    poses=st.lists(poses, max_size=8, unique_by=lambda p: p.robot).map(tuple),
)


def _share_claims(draw: st.DrawFn) -> ShareClaims:
    robot = draw(robot_ids)
    neighbours = draw(
        st.lists(robot_ids.filter(lambda r: r != robot), max_size=8, unique=True).map(tuple)
    )
    claims = tuple(
        draw(st.floats(-proto.MAX_SHARE_CLAIM_M2PS, proto.MAX_SHARE_CLAIM_M2PS)) for _ in neighbours
    )
    return ShareClaims(robot, draw(counts), draw(non_negative), neighbours, claims)


share_claims = st.composite(_share_claims)()
messages: st.SearchStrategy[Message] = st.one_of(
    share_claims,
    poses,
    wheel_commands,
    goals,
    goal_acks,
    agent_statuses,
    desired_velocities,
    safe_velocities,
    sim_ticks,
)

__all__ = [
    "agent_statuses",
    "angles",
    "barriers",
    "counts",
    "desired_velocities",
    "distances",
    "duty",
    "finite",
    "goal_acks",
    "goals",
    "ids",
    "messages",
    "non_negative",
    "poses",
    "positions",
    "rates",
    "robot_ids",
    "safe_velocities",
    "share_claims",
    "sim_ticks",
    "speeds",
    "texts",
    "ticks",
    "tokens",
    "wheel_commands",
]
