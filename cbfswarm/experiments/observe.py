"""A swarm seen from outside: what its messages say, for the report and the live view.

Both ``cbfswarm report`` (a recording) and ``cbfswarm view`` (live or a recording) read
the same messages and must read them the same way; this module is that reading:

- :class:`MessageReader` decodes a message by its key through the one
  :class:`~cbfswarm.wire.receive.Receiver` (the same checks and counters as every
  process), from a Zenoh sample or a recorded message alike.
- :func:`status_class` puts an agent's status in one of :data:`STATUS_CLASSES`, the
  colours of the view and the rows of the report's status plot.
- :func:`binding_pairs` says which pairs' rows bind: each robot reports how many rows
  are active (``active_constraints``); its binding pairs are that many neighbours whose
  rows are tightest at the reported positions and safe velocities.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from cbfswarm.cbf import FilterParams, no_bind_radius_m
from cbfswarm.wire import AgentStatus, Message, SimTick
from cbfswarm.wire.keys import ALIVE_TOPIC
from cbfswarm.wire.messages import message_type_of_key
from cbfswarm.wire.receive import Receiver

__all__ = [
    "BRAKING_TOKENS",
    "DEADLOCK_ANGLE_RAD",
    "MODIFIED_TOLERANCE_MPS",
    "STALE_TOKENS",
    "STATUS_CLASSES",
    "STATUS_COLOURS",
    "MessageReader",
    "binding_pairs",
    "deadlock_rule_active",
    "status_class",
    "status_totals",
]

FloatArray = NDArray[np.float64]

STATUS_CLASSES = ("ok", "modified", "braking", "stale", "deadlock", "idle")
"""What a robot's status says, most urgent last but one (see :func:`status_class`)."""

STATUS_COLOURS = {
    "ok": "#2ca02c",
    "modified": "#ff7f0e",
    "braking": "#d62728",
    "stale": "#9467bd",
    "deadlock": "#1f77b4",
    "idle": "#7f7f7f",
}
"""Colour of each status class (the view's robots, the report's status plots)."""

BRAKING_TOKENS = frozenset({"infeasible", "solver_failed", "no_answer", "error"})
"""Filter outcomes after which the robot brakes (zero velocity)."""

STALE_TOKENS = frozenset({"stale_pose", "awaiting_cell", "overrun", "clock_jump"})
"""Filter outcomes that mean the agent's own data is too old, or its timing cannot be
trusted (a step past its command's deadline, a wall-clock jump): it brakes."""

MODIFIED_TOLERANCE_MPS = 1e-9
"""The filter changed the desired velocity when they differ by more than this (m/s);
the same threshold as the runs' ``intervention_fraction``."""

DEADLOCK_ANGLE_RAD = math.radians(20.0)
"""A desired velocity this far from the direction to the goal was rotated by the
deadlock rule (it rotates by at least 45 degrees; the P commander points straight at
the goal)."""


def deadlock_rule_active(status: AgentStatus, tolerance_m: float = 0.02) -> bool:
    """Whether the desired velocity points away from the goal: the deadlock rule has
    rotated it. A status carries no flag for it; the P commander's desired velocity
    points exactly at the goal and the rule turns it by 45 degrees or more, so an angle
    above :data:`DEADLOCK_ANGLE_RAD` tells (a PD commander's damping could also turn it:
    read this as a hint there)."""
    if None in (status.x_m, status.y_m, status.goal_x_m, status.goal_y_m):
        return False
    assert status.x_m is not None and status.y_m is not None
    assert status.goal_x_m is not None and status.goal_y_m is not None
    to_goal = (status.goal_x_m - status.x_m, status.goal_y_m - status.y_m)
    desired = (status.desired_vx_mps, status.desired_vy_mps)
    if math.hypot(*to_goal) <= tolerance_m or math.hypot(*desired) <= 1e-9:
        return False
    cross = to_goal[0] * desired[1] - to_goal[1] * desired[0]
    dot = to_goal[0] * desired[0] + to_goal[1] * desired[1]
    return abs(math.atan2(cross, dot)) > DEADLOCK_ANGLE_RAD


def status_class(status: AgentStatus | None) -> str:
    """One of :data:`STATUS_CLASSES` for an agent's status (``idle`` when none):

    ``braking`` (no solution, solver failure, central answer late, error), ``stale``
    (own pose too old or no cell frame yet, or neighbours treated conservatively because
    their data is old or their agent is gone), ``idle`` (no pose or goal yet),
    ``deadlock`` (the deadlock rule is rotating the desired velocity), ``modified`` (the
    filter changed the desired velocity), else ``ok``.
    """
    if status is None:
        return "idle"
    token = status.filter_status
    if token in BRAKING_TOKENS:
        return "braking"
    if token in STALE_TOKENS or status.stale_neighbors or status.uncooperative_neighbors:
        return "stale"
    if token == "idle":
        return "idle"
    if deadlock_rule_active(status):
        return "deadlock"
    change = math.hypot(
        status.safe_vx_mps - status.desired_vx_mps, status.safe_vy_mps - status.desired_vy_mps
    )
    return "modified" if change > MODIFIED_TOLERANCE_MPS else "ok"


def binding_pairs(
    positions: FloatArray,
    safe: FloatArray,
    active: Sequence[int],
    params: FilterParams,
    *,
    central: bool = False,
) -> list[tuple[int, int]]:
    """The pairs ``(i, j)``, ``i < j``, whose CBF rows bind.

    Robot i reports ``active[i]`` binding rows; they are its ``active[i]`` neighbours
    (within the no-bind radius, beyond which a row cannot bind) with the least slack:
    of its half row ``-2 dᵀu_i <= gamma kappa(h) / 2`` (local filter), or of the pair's
    row ``-2 dᵀ(u_i - u_j) <= gamma kappa(h)`` (``central``), d = x_i - x_j.

    Args:
        positions: (N, 2) positions (m); NaN rows are robots not seen yet.
        safe: (N, 2) safe velocities the robots reported (m/s).
        active: Binding rows each robot reported.
        params: The filter's Ds, gamma, alpha and class-K function.
    """
    count = len(positions)
    if count < 2:
        return []
    offsets = positions[:, None, :] - positions[None, :, :]  # d_ij = x_i - x_j
    normal, rhs = params.pair_terms(offsets)
    if central:
        slack = rhs + np.einsum("ijk,ijk->ij", normal, safe[:, None, :] - safe[None, :, :])
    else:
        slack = 0.5 * rhs + np.einsum("ijk,ik->ij", normal, safe)
    distance = np.hypot(offsets[..., 0], offsets[..., 1])
    reach = no_bind_radius_m(params)  # a pair row (4 alpha |d|_1) binds no farther out
    candidate = (distance <= reach) & np.isfinite(slack)
    np.fill_diagonal(candidate, False)
    pairs: set[tuple[int, int]] = set()
    for i in range(count):
        rows = int(active[i])
        if rows <= 0:
            continue
        neighbours = np.flatnonzero(candidate[i])
        if not len(neighbours):
            continue
        tightest = neighbours[np.argsort(slack[i, neighbours], kind="stable")[:rows]]
        pairs.update((min(i, int(j)), max(i, int(j))) for j in tightest)
    return sorted(pairs)


@dataclass(frozen=True)
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass(frozen=True)
class _Sample:
    """A recorded message in the shape of a Zenoh sample (for :class:`Receiver`)."""

    key_expr: str
    payload: _Payload


class MessageReader:
    """Decodes messages by their key through one :class:`Receiver` (checked, counted).

    Args:
        owner: Who reads, for the log (``"report"``, ``"view"``).
        logger: Where drops are logged (at most once a second per kind).
    """

    def __init__(self, owner: str, logger: logging.Logger | None = None) -> None:
        self.receiver = Receiver(owner, logger)

    @property
    def dropped(self) -> int:
        """Messages that did not decode or failed the receiver's checks."""
        return self.receiver.dropped

    def sample(self, sample: Any) -> Message | None:
        """The message of a Zenoh sample (None: no message, or dropped and counted)."""
        key = str(sample.key_expr)
        cls = message_type_of_key(key)
        if cls is None:
            return None
        return cast(
            "Message | None", self.receiver.decode(sample, cls, robot_key=cls is not SimTick)
        )

    def recorded(self, key: str, payload: bytes) -> Message | None:
        """The message of a recorded payload on ``key`` (None as for :meth:`sample`)."""
        if key.endswith(f"/{ALIVE_TOPIC}"):
            return None
        return self.sample(_Sample(key, _Payload(payload)))


STATUS_TOTALS = (
    "infeasible_count",
    "deadlock_events",
    "share_messages",
    "share_fallbacks",
    "share_stale",
)
"""Counters every agent's status carries since its start: a run's figure is their sum
over each robot's latest status."""


def status_totals(statuses: Iterable[AgentStatus | None]) -> dict[str, int]:
    """The run's totals of :data:`STATUS_TOTALS` from each robot's latest status (the
    launcher's live telemetry and a recording's report sum them the same way)."""
    latest = [s for s in statuses if s is not None]
    return {name: sum(getattr(s, name) for s in latest) for name in STATUS_TOTALS}
