"""Goal intake: the goals an agent accepts and the answer each gets.

Zenoh delivers goals on its own threads; :class:`GoalIntake` validates each (key,
decoder, robot, arena), keeps the newest (largest stamp, from any issuer), answers every
readable one with a :class:`~cbfswarm.wire.GoalAck`, and hands the control loop the
current goal under a lock.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh
from numpy.typing import NDArray

from cbfswarm import wire
from cbfswarm.agent.runtime import bad_input
from cbfswarm.agent.runtime.options import AgentReport
from cbfswarm.wire.receive import Receiver

__all__ = ["GoalIntake"]

FloatArray = NDArray[np.float64]


class GoalIntake:
    """One robot's goals.

    Args:
        session: The agent's Zenoh session (acknowledgements go out on it).
        swarm, robot: Whose goals.
        receiver: Decodes, checks and counts (the agent's).
        report: Counters ``goals_accepted``/``goals_rejected`` and ``last_error``.
        lock: Guards the goal and the report (shared with the agent).
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        robot: str,
        receiver: Receiver,
        report: AgentReport,
        lock: threading.Lock,
    ) -> None:
        self.session = session
        self.swarm = swarm
        self.robot = robot
        self.key = wire.goal_key(swarm, robot)
        self.receiver = receiver
        self.report = report
        self._lock = lock
        self._goal: FloatArray | None = None
        self._goal_from: tuple[float, str] | None = None  # (stamp_s, issuer) of the goal
        self._new_goal = False

    @property
    def goal(self) -> FloatArray | None:
        """The current goal (m, world frame), ``None`` before the first."""
        with self._lock:
            return self._goal

    def take(self) -> tuple[FloatArray | None, bool]:
        """``(goal, fresh)``: the current goal, and whether it is new since the last call."""
        with self._lock:
            fresh, self._new_goal = self._new_goal, False
            return self._goal, fresh

    def on_goal(self, sample: zenoh.Sample) -> None:
        """Zenoh callback of the goal key."""
        # A goal that fails strict validation is still answered (rejected, with the
        # decoder's reason) when its issuer can be read; otherwise it is only dropped.
        if str(sample.key_expr) != self.key:
            # A put on a wildcard key (cbfswarm/S/*/goal, cbfswarm/S/**) reaches every
            # matching subscriber: it is nobody's goal.
            self.receiver.drop(
                "goal", f"not this robot's goal key {self.key!r}", sample.key_expr, "key"
            )
            return
        reply = self.receiver.decode(sample, bad_input.GoalPayload)
        if reply is None:
            return
        goal = reply.goal
        accepted, reason = False, ""
        if goal is None:
            reason = f"invalid goal: {reply.reason}"
            self.receiver.drop("goal", reason, category="decode")
        elif goal.robot != self.robot:
            reason = f"goal is for {goal.robot!r}, this is {self.robot!r}"
        else:
            problem = self.receiver.limits.problem(goal)
            if problem is not None:  # answered, not counted as bad input
                reason = f"goal ({goal.x_m}, {goal.y_m}): {problem.text}"
            else:
                accepted, reason = self._supersedes(goal)
        reason = reason[: wire.MAX_TEXT_LEN]
        with self._lock:
            if accepted:
                assert goal is not None
                if self._goal_from != (goal.stamp_s, goal.issuer):
                    self._goal = np.array([goal.x_m, goal.y_m])
                    self._goal_from = (goal.stamp_s, goal.issuer)
                    self._new_goal = True
                self.report.goals_accepted += 1
            else:
                self.report.goals_rejected += 1
                if not reason.startswith(wire.GOAL_SUPERSEDED):
                    self.report.last_error = reason
        ack = wire.GoalAck(
            robot=self.robot,
            accepted=accepted,
            reason=reason,
            stamp_s=time.time(),
            issuer=reply.issuer,
            goal_stamp_s=reply.goal_stamp_s,
        )
        self.session.put(wire.goal_ack_key(self.swarm, self.robot), ack.encode())

    def _supersedes(self, goal: wire.Goal) -> tuple[bool, str]:
        """(accepted, reason): the newest goal (largest stamp) wins, from any issuer; a
        repeat of the current goal (same stamp and issuer: a retry) is accepted again."""
        with self._lock:
            current = self._goal_from
        if current is None or goal.stamp_s > current[0] or (goal.stamp_s, goal.issuer) == current:
            return True, ""
        stamp_s, issuer = current
        return False, (
            f"{wire.GOAL_SUPERSEDED}: following a newer goal (stamp {stamp_s:.3f} s from "
            f"{issuer!r}) than this one (stamp {goal.stamp_s:.3f} s)"
        )
