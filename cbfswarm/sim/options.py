"""How the simulator process runs (:class:`SimulatorOptions`) and what a run achieved
(:class:`SimulatorReport`): the configuration and result types of
:mod:`cbfswarm.sim.process`."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from cbfswarm.errors import InvalidParameterError
from cbfswarm.wire import DEFAULT_SWARM, validate_id
from cbfswarm.wire.faults import FaultConfig

__all__ = ["Clock", "SimulatorOptions", "SimulatorReport"]

Clock = Literal["lockstep", "realtime"]


@dataclass(frozen=True)
class SimulatorOptions:
    """How the simulator process runs (the scenario and SimConfig are separate).

    Attributes:
        swarm: Swarm id (the ``<swarm>`` of every key).
        clock: ``realtime`` (wall-clock period ``dt_s``) or ``lockstep`` (wait for
            every agent at each tick).
        tick_timeout_s: Lockstep: how long to wait for the commands of one tick (s).
        start_timeout_s: How long to wait for all agents before tick 0 (s).
        out_dir: Where ``trajectory.npz`` and ``sim_report.json`` go; ``None`` writes
            nothing.
        wheel_timeout_s: Realtime: a robot whose latest wheel command arrived longer ago
            than this stops, like a Duckiebot's own safety stop about 1 s after its last
            command (s).
        faults: Faults injected into what the simulator publishes (poses, frames,
            ticks), for testing; ``None`` for none.
        cell_size_m: Also publish one frame per grid cell of this size at every tick
            (agents with ``--pose-source cells`` hear only their own cell's, see
            :mod:`cbfswarm.wire.cells`); ``None`` for none (m).
        lost_timeout_s: How long no agent may hold its liveliness token before the run
            ends (``agents_lost``) (s). Meanwhile every robot brakes; lockstep waits
            for an agent before the next tick. A restarted Zenoh router withdraws every
            token at once and the clients declare them again once it is back (measured on
            a loaded 2-core machine: a Python router took up to 10 s to start), so this is
            not 0.
        hold: Keep running after every robot reached its goal (and past ``max_steps``)
            until stopped: a swarm for integration work (``cbfswarm launch --hold``).
        enforce_expiry: Realtime: a command acts only until its
            ``WheelCommand.valid_until_s`` (then the robot brakes), as the wheel drivers
            do; ``False`` applies it until the next one or ``wheel_timeout_s`` (the
            behaviour before commands expired, kept for comparisons: unsafe when the
            machine is overloaded).
    """

    swarm: str = DEFAULT_SWARM
    clock: Clock = "realtime"
    tick_timeout_s: float = 2.0
    start_timeout_s: float = 60.0
    out_dir: Path | None = None
    wheel_timeout_s: float = 1.0
    faults: FaultConfig | None = None
    cell_size_m: float | None = None
    lost_timeout_s: float = 30.0
    hold: bool = False
    enforce_expiry: bool = True

    def __post_init__(self) -> None:
        validate_id("swarm", self.swarm)
        if self.clock not in ("lockstep", "realtime"):
            raise InvalidParameterError(
                "clock", self.clock, "must be one of ('lockstep', 'realtime')"
            )
        for name in ("tick_timeout_s", "start_timeout_s", "wheel_timeout_s", "lost_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InvalidParameterError(name, value, "must be a number")
            if not (math.isfinite(value) and value > 0):
                raise InvalidParameterError(name, value, "must be finite and > 0")


@dataclass(frozen=True)
class SimulatorReport:
    """What a simulator run achieved. Times in s.

    Attributes:
        ticks: Steps integrated (the trajectory's T).
        timeouts: Lockstep: robot-ticks whose command did not arrive in time (the robot
            braked); 0 in realtime.
        missed_ticks: Realtime: robot-ticks whose applied command was computed from a
            pose older than the previous tick's, or that had no command at all; 0 in
            lockstep.
        tick_rate_hz: Achieved ticks per wall-clock second (tick 0 to the last step).
        overruns: Realtime: ticks that started more than half a period late.
        latency_median_s, latency_p99_s: Pose publication to reception of the command
            computed from it (receive time - ``WheelCommand.pose_stamp_s``, wall clock),
            over every command that carried a ``pose_stamp_s``; ``None`` without any.
        reached_all: Whether every robot got within the goal tolerance.
        reach_time_s: Simulated time when they all were (``None`` if never).
        wall_time_s: Duration of :meth:`SimulatorProcess.run`, startup included.
        decode_errors: Incoming payloads rejected (malformed, robot id not matching the
            key, single-integrator command without ``vx``/``vy``).
        started: Whether every agent showed up and tick 0 ran.
        end_reason: ``reached``, ``max_steps``, ``stopped`` (stop event), ``agents_lost``
            (no liveliness token for ``lost_timeout_s``) or ``start_timeout``.
        watchdog_stops: Realtime: robot-ticks braked because the robot's latest command
            was older than ``wheel_timeout_s`` (the driver-side watchdog).
        expired_stops: Realtime: robot-ticks that ended braked because the command in
            force had passed its ``valid_until_s`` (no newer command in time).
        faults: Fault-injection counters (offered, dropped, delayed, reordered, failed)
            when faults were injected, else ``None``.
        saturated_commands: Wheel commands beyond the robots' limits (cut to them).
        goal_changes: Live goal changes recorded (a robot's goal replaced during the run).
    """

    ticks: int
    timeouts: int
    missed_ticks: int
    tick_rate_hz: float
    overruns: int
    latency_median_s: float | None
    latency_p99_s: float | None
    reached_all: bool
    reach_time_s: float | None
    wall_time_s: float
    decode_errors: int
    started: bool
    end_reason: str
    watchdog_stops: int = 0
    expired_stops: int = 0
    faults: dict[str, int] | None = None
    saturated_commands: int = 0
    goal_changes: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (non-finite floats become None)."""
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in asdict(self).items()
        }
