"""The checks a realtime agent makes before it lets a command out (issue 22).

A command may act only within its window (:mod:`cbfswarm.agent.timing`): the
:class:`StepGate` gives each command its deadline, refuses one computed too late to act
at all (``overrun``), brakes across a jump of the wall clock (``clock_jump``), and tells
when a step would only repeat the last command (no pose new since).
"""

from __future__ import annotations

from cbfswarm.agent.timing import ClockWatch, CommandWindow

__all__ = ["StepGate"]


class StepGate:
    """A realtime agent's timing checks (lockstep: ``hold_s`` None, no deadlines).

    Args:
        hold_s: How long each command may act after its own pose (s), or ``None``.
    """

    def __init__(self, hold_s: float | None) -> None:
        self.hold_s = hold_s
        self.clock_watch = ClockWatch()
        self._answered: tuple[float, int] | None = None  # (own pose stamp, table version)

    def clock_jump(self, now_monotonic_s: float, now_wall_s: float) -> str | None:
        """Why this step must brake because the wall clock jumped, or ``None``."""
        jump = self.clock_watch.jump_s(now_monotonic_s, now_wall_s)
        if jump is None:
            return None
        self.forget()  # answer the same data again once the clocks agree
        return f"wall clock jumped {jump:+.3f} s: braking"

    def repeats(self, own_stamp_s: float, table_version: int) -> bool:
        """Whether a step on this own pose and neighbour table would only repeat the last
        command (same data, same deadline); if not, it is now the data answered."""
        answering = (own_stamp_s, table_version)
        if answering == self._answered:
            return True
        self._answered = answering
        return False

    def forget(self) -> None:
        """The last answer no longer stands (the robot braked, a step failed)."""
        self._answered = None

    def deadline(self, own_stamp_s: float, other_until_s: float | None = None) -> float | None:
        """A command's ``valid_until_s``: its own pose's stamp plus the hold time, no later
        than ``other_until_s`` (a centralized answer's own deadline); lockstep: none."""
        if self.hold_s is None:
            return None
        deadline = CommandWindow(own_stamp_s, self.hold_s).valid_until_s
        return deadline if other_until_s is None else min(deadline, other_until_s)

    def overrun(self, valid_until_s: float | None, now_wall_s: float) -> str | None:
        """Why a command with this deadline must not go out at ``now_wall_s`` (it could
        not act at all), or ``None``."""
        if valid_until_s is None or now_wall_s < valid_until_s:
            return None
        return (
            f"step finished {now_wall_s - valid_until_s:.3f} s after its command's deadline "
            f"(hold {self.hold_s} s after its own pose): braking"
        )
