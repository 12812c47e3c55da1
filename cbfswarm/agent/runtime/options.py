"""What an agent process is told (:class:`AgentOptions`) and what it counts
(:class:`AgentReport`)."""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal

from cbfswarm import wire
from cbfswarm.config import SwarmConfig
from cbfswarm.errors import InvalidParameterError
from cbfswarm.wire.cells import CELL_SWITCH_MARGIN_M, default_cell_size_m
from cbfswarm.wire.faults import FaultConfig
from cbfswarm.wire.receive import DropLog, Limits

__all__ = ["MAX_EVENTS", "AgentOptions", "AgentReport", "Clock", "cell_size_of", "receiver_limits"]

log = logging.getLogger("cbfswarm.agent")

Clock = Literal["lockstep", "realtime"]

MAX_EVENTS = 1000  # per kind in AgentReport: a flapping link must not grow it forever


@dataclass(frozen=True)
class AgentOptions:
    """Settings of one agent process.

    Attributes:
        robot: This robot's id.
        swarm: Swarm namespace.
        clock: ``realtime`` (step on new poses or an own timer) or ``lockstep`` (answer
            the simulator's ticks).
        rate_hz: Realtime control rate (Hz); default 1 / dt.
        arena_half_size_m: Goals farther than this from the origin on either axis are
            rejected (m).
        central_timeout_s: With ``filter = "central"`` in lockstep: how long to wait for
            the coordinator's safe velocity before braking (s).
        pose_source: ``poses`` (one message per robot on its pose key, as a mocap relay
            publishes them) or ``frames`` (the simulator's tick message with every
            pose at once: one message per tick instead of N, so N agents cost the
            publisher N deliveries per tick instead of N^2), or ``cells`` (realtime):
            the simulator's frame of the grid cell it is in, so what it receives does
            not grow with the swarm (:mod:`cbfswarm.wire.cells`).
        stale_after_s, static_after_s, motion_horizon_s: The stale-data rule's
            thresholds (s), see :mod:`cbfswarm.agent.staleness`; ``motion_horizon_s``
            ``None``: the driver's (:meth:`~cbfswarm.agent.runtime.drivers.base.
            WheelDriver.motion_horizon_s`: the hold time in the simulator, which
            enforces command deadlines; a Duckiebot's own 1 s stop on hardware).
        liveliness_grace_s: A robot seen without a liveliness token for longer than this
            after its first pose is taken with full responsibility (s).
        own_pose_timeout_s: Realtime: with no pose of its own for longer than this, the
            agent brakes and reports ``stale_pose`` (s).
        own_error_m: Realtime: at least this much error (m) is assumed in the own pose
            predicted from the stamped one with the commands sent since
            (:mod:`cbfswarm.agent.prediction`); the stale-data rule keeps it as extra
            distance to every neighbour. The largest error measured over the last
            second (new poses against their predictions) is used when larger.
        faults: Faults injected into the wheel commands this agent publishes (testing).
        cell_size_m: Grid cell size for ``pose_source="cells"`` (m); default the
            sensing radius + :data:`cbfswarm.wire.cells.CELL_SWITCH_MARGIN_M`.
        trigger: Realtime: ``timer`` (step every period) or ``pose`` (step as soon as
            a new pose of this robot or frame arrives: no timer phase in the latency;
            the period then only paces the own-pose watchdog). Default: ``pose``
            with frames or cells, ``timer`` with per-robot poses.
        status_period_s: Realtime: publish a status at most this often (s); ``None``
            after every step. Lockstep always reports every tick.
        known_robots: The swarm's roster: a pose, frame or tick naming any other robot
            is dropped and counted as bad input. ``None`` accepts every valid id.
        compiled_kernels: Solve with the numba kernels (a few µs instead of ~100 µs per
            step, but numba adds ~140 MB to the process); off by default: one agent per
            robot, often on a small on-board computer.
        share_faults: Faults injected into the adaptive-responsibility messages this
            agent publishes (testing; ``faults`` is for its wheel commands).
        share_wait_s: Lockstep: how long a step waits for the neighbours' share
            messages of the previous tick before falling back without them (s).
    """

    robot: str
    swarm: str
    clock: Clock = "realtime"
    rate_hz: float | None = None
    arena_half_size_m: float = wire.DEFAULT_ARENA_HALF_SIZE_M
    central_timeout_s: float = 2.0
    pose_source: Literal["poses", "frames", "cells"] = "poses"
    stale_after_s: float = 0.1
    static_after_s: float = 1.0
    motion_horizon_s: float | None = None
    liveliness_grace_s: float = 1.0
    own_pose_timeout_s: float = 0.5
    own_error_m: float = 0.001
    faults: FaultConfig | None = None
    cell_size_m: float | None = None
    trigger: Literal["timer", "pose"] | None = None
    status_period_s: float | None = None
    known_robots: frozenset[str] | None = None
    compiled_kernels: bool = False
    share_faults: FaultConfig | None = None
    share_wait_s: float = 1.0


@dataclass
class AgentReport:
    """Counters of a finished agent run."""

    steps: int = 0
    infeasible: int = 0
    goals_accepted: int = 0
    goals_rejected: int = 0
    central_timeouts: int = 0
    """Steps braked because the centralized filter's answer did not come in time."""
    overrun_steps: int = 0
    """Realtime steps braked because the command would have expired before it was sent
    (the step started or finished too late for its own pose's hold time)."""
    repeat_steps_skipped: int = 0
    """Realtime periods with no new pose since the last command: nothing was sent (the
    last command's deadline stands)."""
    clock_jumps: int = 0
    """Realtime steps braked because the wall clock jumped against the monotonic one."""
    expired_answers: int = 0
    """Central filter: safe velocities dropped because their deadline had passed."""
    last_error: str | None = None
    solve_times_s: list[float] = field(default_factory=list)
    pose_messages: int = 0
    """Messages received carrying poses (pose keys, frames, ticks, cell frames): the
    fan-in this agent pays for."""
    pose_bytes: int = 0
    """Payload bytes of those messages."""
    run_started_s: float | None = None
    """``time.monotonic()`` of the first own pose with a tick (counting starts)."""
    last_pose_message_s: float | None = None
    """``time.monotonic()`` of the last message counted."""
    step_errors: int = 0
    """Steps that raised unexpectedly: the robot braked, the loop went on."""
    stale_pose_steps: int = 0
    """Realtime steps braked because the robot's own pose was missing or too old."""
    stale_neighbor_steps: int = 0
    """Steps that kept an inflated distance from at least one stale neighbour."""
    uncooperative_steps: int = 0
    """Steps that took at least one neighbour's whole row (its agent lost or silent)."""
    prediction_error_max_m: float = 0.0
    """Realtime: largest gap between a new own pose and its prediction (m)."""
    agents_lost: dict[str, float] = field(default_factory=dict)
    """Robot -> when (``time.time()``) its liveliness token was withdrawn (last time)."""
    liveliness_events: list[tuple[str, str, float]] = field(default_factory=list)
    """(robot, ``lost`` or ``back``, ``time.time()``): every neighbour's token withdrawn
    and declared again, in order (the first :data:`MAX_EVENTS`)."""
    stale_pose_episodes: list[list[float | None]] = field(default_factory=list)
    """[start, end] (``time.time()``) of each stretch braked for a stale own pose; end
    ``None`` while it lasts (the first :data:`MAX_EVENTS`)."""
    drops: DropLog = field(default_factory=lambda: DropLog(log), repr=False, compare=False)
    """Dropped bad messages per kind (``drops.counts``), logged at most once a second."""
    step_cpu_s: list[float] = field(default_factory=list, repr=False)
    """CPU time of the whole process (every thread: Zenoh's receive and send, the
    callbacks, the loop) between one step's end and the next's, the first
    :data:`MAX_CPU_SAMPLES`: what a step costs the machine, robust to other load."""
    threads_max: int = 0
    """The most threads this process had (sampled every :data:`THREAD_SAMPLE_STEPS`
    steps; Zenoh's native threads count)."""
    _cpu_mark_s: float | None = field(default=None, repr=False, compare=False)

    def note_step_cpu(self) -> None:
        """A step ended: sample the process CPU it took since the last one ended."""
        now = time.process_time()
        if self._cpu_mark_s is not None and len(self.step_cpu_s) < MAX_CPU_SAMPLES:
            self.step_cpu_s.append(now - self._cpu_mark_s)
            if len(self.step_cpu_s) % THREAD_SAMPLE_STEPS == 1:
                self.threads_max = max(self.threads_max, thread_count())
        self._cpu_mark_s = now

    def cpu_figures(self) -> dict[str, Any]:
        """CPU per step (ms: median, p99, samples), the process's CPU so far (s) and its
        thread count now."""
        samples = sorted(self.step_cpu_s)

        def quantile(q: float) -> float | None:
            if not samples:
                return None
            return 1e3 * samples[min(len(samples) - 1, int(q * len(samples)))]

        return {
            "cpu_ms_per_step_median": quantile(0.5),
            "cpu_ms_per_step_p99": quantile(0.99),
            "cpu_samples": len(samples),
            "cpu_s": time.process_time(),
            "threads": max(self.threads_max, thread_count()),
        }

    def stale_pose_began(self, now_wall_s: float) -> None:
        """A step braked for a stale own pose: counted, and an episode opened if none is."""
        self.stale_pose_steps += 1
        episodes = self.stale_pose_episodes
        if (not episodes or episodes[-1][1] is not None) and len(episodes) < MAX_EVENTS:
            episodes.append([now_wall_s, None])

    def stale_pose_ended(self, now_wall_s: float) -> None:
        """A step ran on a fresh own pose: an open stale-pose episode ends."""
        if self.stale_pose_episodes and self.stale_pose_episodes[-1][1] is None:
            self.stale_pose_episodes[-1][1] = now_wall_s

    @property
    def decode_errors(self) -> int:
        """Messages dropped as bad input: rejected by the decoder or by the receiver's
        checks (:mod:`cbfswarm.wire.receive`, :mod:`cbfswarm.agent.runtime.bad_input`)."""
        return self.drops.total

    def to_dict(self) -> dict[str, Any]:
        """The counters as JSON-ready values (what ``cbfswarm agent --report`` writes)."""
        messages_per_s, bytes_per_s = self.pose_message_rate_per_s()
        return {
            "steps": self.steps,
            "infeasible": self.infeasible,
            "goals_accepted": self.goals_accepted,
            "goals_rejected": self.goals_rejected,
            "central_timeouts": self.central_timeouts,
            "overrun_steps": self.overrun_steps,
            "clock_jumps": self.clock_jumps,
            "repeat_steps_skipped": self.repeat_steps_skipped,
            "expired_answers": self.expired_answers,
            "step_errors": self.step_errors,
            "stale_pose_steps": self.stale_pose_steps,
            "stale_neighbor_steps": self.stale_neighbor_steps,
            "uncooperative_steps": self.uncooperative_steps,
            "prediction_error_max_m": self.prediction_error_max_m,
            "agents_lost": dict(self.agents_lost),
            "liveliness_events": [list(event) for event in self.liveliness_events],
            "stale_pose_episodes": [list(episode) for episode in self.stale_pose_episodes],
            "decode_errors": self.decode_errors,
            "pose_messages": self.pose_messages,
            "pose_messages_per_s": None if math.isnan(messages_per_s) else messages_per_s,
            "pose_bytes_per_s": None if math.isnan(bytes_per_s) else bytes_per_s,
            "last_error": self.last_error,
            **self.cpu_figures(),
        }

    def pose_message_rate_per_s(self) -> tuple[float, float]:
        """(messages, bytes) per second over the counted window (NaN without one)."""
        if self.run_started_s is None or self.last_pose_message_s is None:
            return math.nan, math.nan
        window = max(self.last_pose_message_s - self.run_started_s, 1e-9)
        return self.pose_messages / window, self.pose_bytes / window


MAX_CPU_SAMPLES = 100_000
THREAD_SAMPLE_STEPS = 200


def thread_count() -> int:
    """Every thread of this process: Zenoh's native ones too, which Python does not see
    (``/proc``; Python's own count where there is none)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


def receiver_limits(options: AgentOptions, config: SwarmConfig) -> Limits:
    """An agent's per-field range rules: stamps within the clock-skew bound, goals within
    its arena, robots' positions within the arena plus its sensing radius (a robot just
    outside can still be in range of one inside), speeds within alpha."""
    sensing = config.effective_sensing_radius_m()
    arena = options.arena_half_size_m
    return Limits(
        arena_half_size_m=arena,
        position_margin_m=sensing if math.isfinite(sensing) else arena,
        max_speed_mps=config.max_speed_mps,
    )


def cell_size_of(options: AgentOptions, config: SwarmConfig) -> float:
    """The grid cell size an agent's ``cells`` pose source uses (m; ``inf`` without a
    finite sensing radius); refused where cells cannot work."""
    sensing = config.effective_sensing_radius_m()
    cell_size_m = options.cell_size_m or (
        default_cell_size_m(sensing) if math.isfinite(sensing) else math.inf
    )
    if options.pose_source == "cells" and (
        options.clock != "realtime" or sensing + CELL_SWITCH_MARGIN_M > cell_size_m
    ):
        raise InvalidParameterError(
            "pose_source",
            "cells",
            f"needs the realtime clock and a finite sensing radius ({sensing} m) at most "
            f"the cell size ({cell_size_m} m) - {CELL_SWITCH_MARGIN_M} m",
        )
    return cell_size_m
