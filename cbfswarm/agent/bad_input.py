"""What an agent checks in a message beyond strict decoding, and how it drops a bad one.

The decoders of :mod:`cbfswarm.wire` reject malformed payloads (types, NaN / inf,
ranges, sizes, version). A decoded message can still be wrong *for this receiver*: a
pose published on robot X's key that names robot Y, a stamp from the future, a safe
velocity for another robot or faster than any filter answer can be, a tick whose nested
poses disagree with it. The functions here return the reason such a message must be
dropped (``None`` if it is fine); :class:`~cbfswarm.wire.receive.Receiver` counts the
drops per kind and logs them without flooding the log.
"""

from __future__ import annotations

import time
from typing import ClassVar

from cbfswarm import wire
from cbfswarm.cbf import FilterStatus

__all__ = [
    "MAX_SAFE_VELOCITY_TICKS_AHEAD",
    "SPEED_TOLERANCE",
    "Check",
    "GoalPayload",
    "pose_problem",
    "safe_velocity_problem",
    "tick_problem",
]

MAX_SAFE_VELOCITY_TICKS_AHEAD = 10
"""A :class:`~cbfswarm.wire.SafeVelocity` for a tick more than this far ahead of the
agent's last step is dropped: it cannot answer a request, and a huge tick would evict
the genuine answers (the agent keeps only the newest ones)."""

SPEED_TOLERANCE = 1e-3
"""Relative slack on the speed bound of a safe velocity (solver tolerances)."""

from cbfswarm.wire.receive import Check  # noqa: E402 - the receivers' check type


class GoalPayload:
    """Decoder of a goal payload *for replying*: :meth:`decode` is
    :meth:`Goal.decode_for_reply <cbfswarm.wire.Goal.decode_for_reply>` (a
    :class:`~cbfswarm.wire.GoalReply`, or ``DecodeError`` if it cannot be answered)."""

    TYPE_TAG: ClassVar[str] = wire.Goal.TYPE_TAG

    @staticmethod
    def decode(payload: bytes) -> wire.GoalReply:
        return wire.Goal.decode_for_reply(payload)


def _stamp_problem(what: str, stamp_s: float, now_s: float) -> str | None:
    if stamp_s > now_s + wire.MAX_FUTURE_STAMP_S:
        return (
            f"{what} stamp {stamp_s:.3f} s is {stamp_s - now_s:.3g} s ahead of this clock "
            f"(limit {wire.MAX_FUTURE_STAMP_S} s)"
        )
    return None


def pose_problem(pose: wire.Pose, key_robot: str | None, now_s: float) -> str | None:
    """Why ``pose``, received on the pose key of ``key_robot``, must be dropped, or None.

    Args:
        pose: The decoded pose.
        key_robot: Robot id of the key it arrived on (``None`` if the key is not a valid
            pose key).
        now_s: The receiver's wall clock (``time.time()``).
    """
    if key_robot != pose.robot:
        return f"pose names robot {pose.robot!r} but came on the key of {key_robot!r}"
    return _stamp_problem("pose", pose.stamp_s, now_s)


def tick_problem(tick: wire.SimTick, now_s: float) -> str | None:
    """Why a :class:`~cbfswarm.wire.SimTick` (lockstep tick or realtime frame) must be
    dropped, or None: a stamp from the future, or a nested pose of another tick.

    Distinct, valid robot ids are already guaranteed by the decoder.
    """
    problem = _stamp_problem("tick", tick.stamp_s, now_s)
    if problem is not None:
        return problem
    for pose in tick.poses:
        if pose.tick is not None and pose.tick != tick.tick:
            return f"pose of {pose.robot!r} is for tick {pose.tick}, the tick is {tick.tick}"
        problem = _stamp_problem(f"pose of {pose.robot!r}", pose.stamp_s, now_s)
        if problem is not None:
            return problem
    return None


_FILTER_STATUSES = frozenset(status.value for status in FilterStatus)


def safe_velocity_problem(
    answer: wire.SafeVelocity,
    robot: str,
    max_speed_mps: float,
    last_tick: int,
    now_s: float | None = None,
) -> str | None:
    """Why a coordinator's answer must be dropped, or None: another robot's, an unknown
    filter status, faster than the speed bound, for a tick far ahead, or stamped in the
    future.

    Args:
        answer: The decoded safe velocity.
        robot: This agent's robot id (the key it arrived on is this robot's).
        max_speed_mps: The bound alpha on each velocity component; the centralized
            filter never answers beyond it (up to :data:`SPEED_TOLERANCE`).
        last_tick: The agent's last step (tick).
        now_s: The receiver's wall clock (default ``time.time()``).
    """
    if answer.robot != robot:
        return f"safe velocity names robot {answer.robot!r} but came on the key of {robot!r}"
    if answer.status not in _FILTER_STATUSES:
        return f"unknown filter status {answer.status!r} (known: {sorted(_FILTER_STATUSES)})"
    limit = max_speed_mps * (1.0 + SPEED_TOLERANCE) + 1e-9
    if abs(answer.vx_mps) > limit or abs(answer.vy_mps) > limit:
        return (
            f"safe velocity ({answer.vx_mps:.3g}, {answer.vy_mps:.3g}) m/s exceeds the "
            f"speed bound {max_speed_mps} m/s"
        )
    if answer.tick > last_tick + MAX_SAFE_VELOCITY_TICKS_AHEAD:
        return f"safe velocity for tick {answer.tick}, but the last step was tick {last_tick}"
    return _stamp_problem("safe velocity", answer.stamp_s, time.time() if now_s is None else now_s)
