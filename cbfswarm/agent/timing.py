"""How long a realtime command may act, and when an agent brakes instead of commanding.

In lockstep the simulator holds every command for exactly one step. In realtime nothing
holds still: a busy machine delays poses and commands, a process freezes, a link stalls,
the simulator falls behind. The safety argument therefore does not assume how long a
command acts; it bounds it, and the bound is enforced outside the agent's control loop.

**The hold time** ``H`` (:attr:`cbfswarm.config.SwarmConfig.hold_s`, ``--command-hold``).
A command computed from the own pose stamped ``t_p`` carries ``valid_until_s = t_p + H``
(:class:`cbfswarm.wire.WheelCommand`, on the pose stamps' clock). Whoever drives the
wheels applies it from its arrival until the next command or that deadline, whichever
comes first, and brakes from the deadline on: the simulator process does
(:func:`cbfswarm.sim.wheels.integrate_held`, whatever its own tick rate), so does the
Duckiebot driver (:class:`cbfswarm.agent.runtime.drivers.base.CommandWatchdog`, on its
own thread). A coordinator's :class:`~cbfswarm.wire.SafeVelocity` carries the same kind
of deadline; the agent brakes past it. The configuration refuses ``gamma * H > 1``.

**Theorem (realtime safety).** Let every robot be a single integrator with speed limit
``v_max`` (or a unicycle whose executed motion passes the certificate of
:mod:`cbfswarm.agent.certificate`, certified over ``H``), the class-K function linear,
``gamma * H <= 1``, and let the pose clocks of one swarm agree. Assume:

1. (*enforced: expiry*) no command acts later than its ``valid_until_s``; a robot with
   no valid command is stopped (velocity 0);
2. (*enforced: the agent's checks*) an agent commands only from an own pose younger
   than ``own_pose_timeout_s`` and a command whose deadline is still ahead when it is
   sent (else it brakes: ``stale_pose``, ``overrun``), and not across a jump of its wall
   clock against its monotonic one (``clock_jump``, :class:`ClockWatch`);
3. (*enforced: the stale-data rule*, :mod:`cbfswarm.agent.staleness`) each neighbour's
   distance is inflated by how far it may have moved since its pose was taken, and a
   neighbour whose agent is gone or unheard is taken alone (``rho = 1``) and robustly
   until it must have stopped: ``H`` after its last command where expiry is enforced
   outside the process (the simulator), the robot's own stop where only that is left
   (:meth:`~cbfswarm.agent.runtime.drivers.base.WheelDriver.motion_horizon_s`);
4. (*assumed*) pose errors stay within the bounds the stale-data rule is given
   (``own_error_m``, the motion-capture's noise), and both robots of a half-shared pair
   build their rows from views within those bounds.

Then no pair goes below Ds. *Why.* Between two command changes of a pair, both
velocities are constant: each is either a command within its window ``[t_p, t_p + H]``,
which satisfies its robot's share of the pair's row built for that window, or zero,
which satisfies any share while ``h >= 0`` (``-2 dᵀ0 = 0 <= rho gamma h``). With both
shares kept, ``-2 dᵀ(u_i - u_j) <= gamma h``, and for constant velocities over a stretch
``tau <= H``, ``h(tau) = h + 2 dᵀ(u_i - u_j) tau + |u_i - u_j|^2 tau^2 >= (1 - gamma
tau) h >= 0``. Inflated distances make the row's ``h`` a lower bound of the true one
(assumption 4); a neighbour taken alone is covered by the robust row whatever it does.
What the timing faults do: CPU overload and a stalled simulator only stretch the gaps
between commands, and no command outlives its window (1); a frozen agent's robot stops
within ``H`` (1) while its neighbours see it stop and keep their shares; lost and late
messages age the poses, which (2) and (3) turn into braking or larger distances.

Limits of the argument: it is continuous time per stretch, exact for single integrators;
a unicycle's arc leaves its certified chord by at most ``|v omega| H^2 / 8`` (the
sagitta, :func:`cbfswarm.agent.certificate.arc_margin_m` over ``H``). A Duckiebot whose
agent process is frozen as a whole is stopped by its own wheel driver only (about 1 s,
:data:`~cbfswarm.agent.runtime.drivers.duckiebot.ROBOT_SIDE_STOP_S`), which (3) covers
for lost agents but not for a frozen one still holding its liveliness token: use a
Zenoh lease shorter than that (``--lease-ms``). The multi-process overload and freeze
tests (``tests/experiments/test_realtime_timing.py``) measure what is left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["CLOCK_JUMP_S", "ClockWatch", "CommandWindow"]

CLOCK_JUMP_S = 0.05
"""A change of the wall clock against the monotonic one beyond this between two steps is
a clock jump (NTP step, suspended VM) (s): pose ages and deadlines computed across it
are wrong, so the agent brakes for that step."""


@dataclass(frozen=True)
class CommandWindow:
    """When one command may act: from the own pose it was computed from, for ``hold_s``.

    Attributes:
        pose_stamp_s: Stamp of that pose (pose clock, s).
        hold_s: The hold time (s).
    """

    pose_stamp_s: float
    hold_s: float

    @property
    def valid_until_s(self) -> float:
        """The command's deadline on the pose clock (s)."""
        return self.pose_stamp_s + self.hold_s

    def remaining_s(self, now_wall_s: float) -> float:
        """How long it may still act if sent at ``now_wall_s`` (s; <= 0: expired)."""
        return self.valid_until_s - now_wall_s

    def expired(self, now_wall_s: float) -> bool:
        """Whether a command sent at ``now_wall_s`` could not act at all (overrun)."""
        return self.remaining_s(now_wall_s) <= 0.0


class ClockWatch:
    """Watches the wall clock against the monotonic one between steps.

    Args:
        tolerance_s: A change of ``wall - monotonic`` beyond this is a jump (s).
    """

    def __init__(self, tolerance_s: float = CLOCK_JUMP_S) -> None:
        self.tolerance_s = tolerance_s
        self._offset_s = math.nan
        self.jumps = 0
        """Jumps seen so far."""

    def jump_s(self, now_monotonic_s: float, now_wall_s: float) -> float | None:
        """The jump since the last call (s, signed), or ``None`` if within tolerance
        (the first call only starts the watch)."""
        offset = now_wall_s - now_monotonic_s
        previous, self._offset_s = self._offset_s, offset
        if math.isnan(previous) or abs(offset - previous) <= self.tolerance_s:
            return None
        self.jumps += 1
        return offset - previous
