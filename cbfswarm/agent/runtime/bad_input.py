"""What an agent checks in a message beyond strict decoding, and how it drops a bad one.

The decoders of :mod:`cbfswarm.wire` reject malformed payloads (types, NaN / inf,
ranges, sizes, version). A decoded message can still be wrong *for this receiver*: a
pose published on robot X's key that names robot Y, a stamp from the future, a safe
velocity for another robot or faster than any filter answer can be, a tick whose nested
poses disagree with it. The per-field range rules (stamps within the clock-skew bound,
positions within the arena, speeds within the configured limit) are
:class:`~cbfswarm.wire.receive.Limits`, applied by the receiver to every message; the
functions here add what only an agent checks and return the reason such a message must
be dropped (``None`` if it is fine); :class:`~cbfswarm.wire.receive.Receiver` counts the
drops per kind and rule and logs them without flooding the log.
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
    "Problem",
    "pose_problem",
    "safe_velocity_problem",
    "tick_problem",
]

MAX_SAFE_VELOCITY_TICKS_AHEAD = 10
"""A :class:`~cbfswarm.wire.SafeVelocity` for a tick more than this far ahead of the
agent's last step is dropped: it cannot answer a request, and a huge tick would evict
the genuine answers (the agent keeps only the newest ones)."""

from cbfswarm.wire.receive import (  # noqa: E402 - the receivers' types and rules
    SPEED_TOLERANCE,
    Check,
    Limits,
    Problem,
)

_SKEW = Limits()  # the clock-skew bound alone


class GoalPayload:
    """Decoder of a goal payload *for replying*: :meth:`decode` is
    :meth:`Goal.decode_for_reply <cbfswarm.wire.Goal.decode_for_reply>` (a
    :class:`~cbfswarm.wire.GoalReply`, or ``DecodeError`` if it cannot be answered)."""

    TYPE_TAG: ClassVar[str] = wire.Goal.TYPE_TAG

    @staticmethod
    def decode(payload: bytes) -> wire.GoalReply:
        return wire.Goal.decode_for_reply(payload)


def pose_problem(pose: wire.Pose, key_robot: str | None, now_s: float) -> str | Problem | None:
    """Why ``pose``, received on the pose key of ``key_robot``, must be dropped, or None.

    Args:
        pose: The decoded pose.
        key_robot: Robot id of the key it arrived on (``None`` if the key is not a valid
            pose key).
        now_s: The receiver's wall clock (``time.time()``).
    """
    if key_robot != pose.robot:
        return Problem(
            "key", f"pose names robot {pose.robot!r} but came on the key of {key_robot!r}"
        )
    return _SKEW.problem(pose, now_s)


def tick_problem(tick: wire.SimTick, now_s: float) -> str | Problem | None:
    """Why a :class:`~cbfswarm.wire.SimTick` (lockstep tick or realtime frame) must be
    dropped, or None: a stamp from the future, or a nested pose of another tick.

    Distinct, valid robot ids are already guaranteed by the decoder.
    """
    for pose in tick.poses:
        if pose.tick is not None and pose.tick != tick.tick:
            return Problem(
                "tick_mismatch",
                f"pose of {pose.robot!r} is for tick {pose.tick}, the tick is {tick.tick}",
            )
    return _SKEW.problem(tick, now_s)


_FILTER_STATUSES = frozenset(status.value for status in FilterStatus)


def safe_velocity_problem(
    answer: wire.SafeVelocity,
    robot: str,
    max_speed_mps: float,
    last_tick: int,
    now_s: float | None = None,
) -> str | Problem | None:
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
        return Problem(
            "key", f"safe velocity names robot {answer.robot!r} but came on the key of {robot!r}"
        )
    if answer.status not in _FILTER_STATUSES:
        return Problem(
            "status",
            f"unknown filter status {answer.status!r} (known: {sorted(_FILTER_STATUSES)})",
        )
    if answer.tick > last_tick + MAX_SAFE_VELOCITY_TICKS_AHEAD:
        return Problem(
            "tick_ahead",
            f"safe velocity for tick {answer.tick}, but the last step was tick {last_tick}",
        )
    limits = Limits(max_speed_mps=max_speed_mps)
    return limits.problem(answer, time.time() if now_s is None else now_s)
