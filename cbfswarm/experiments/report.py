"""``cbfswarm report``: a recorded run (MCAP) turned into the outputs of a simulated one.

:func:`load_run` replays a recording's messages in receive order and rebuilds the run
with the simulator's own pieces: the states go into a
:class:`~cbfswarm.sim.recorder.Recorder` (the simulator process's) and become a
:class:`~cbfswarm.sim.trajectory.Trajectory`, whose metrics come from
:func:`~cbfswarm.sim.runner.metrics_from_trajectory` and whose files from
:func:`~cbfswarm.experiments.reporting.write_run_outputs`, exactly as ``cbfswarm
launch`` does with the simulator's trajectory. Where the states come from:

``lockstep`` (wheel commands carry ticks)
    State k is the ``SimTick`` of tick k, the last one the final poses the simulator
    publishes (tick T); the velocities of step k are each agent's status of tick k
    (its last one received after ``SimTick`` k, the simulator's rule).
``realtime``
    State k is ``SimTick`` k; the velocities of step k are each agent's latest status
    when ``SimTick`` k + 1 arrived (what the simulator held when it integrated).
``poses`` (no ``SimTick``: motion capture, real robots)
    States every ``dt`` (``--dt``) from the first instant every robot has a pose: each
    robot's latest pose received by then (receive times: one clock, the recorder's).

Goals are those the agents report in their statuses (live goal changes included: the
trajectory's goals are the last ones, and every change is listed in ``metrics.json``);
a robot that never reported one keeps the last ``Goal`` sent to it. Pose-to-command
latencies are receive time of a ``WheelCommand`` minus its ``pose_stamp_s``, as the
simulator measures them. :func:`write_report` writes the simulator's files plus the
filter's decisions per robot (``filter/<robot>.png``), ``status_timeline.png`` and
``latency.png``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfswarm.errors import ConfigError
from cbfswarm.experiments.observe import MessageReader, status_totals
from cbfswarm.experiments.recorded_run import Mode, RecordedRun, RobotLog
from cbfswarm.experiments.recording import RECORDER_METADATA, Recording
from cbfswarm.experiments.reporting import print_summary, write_run_outputs
from cbfswarm.sim.inbox import NAN_VELOCITIES, VelocityRow, status_velocities
from cbfswarm.sim.recorder import Recorder
from cbfswarm.sim.runner import SimConfig, metrics_from_trajectory
from cbfswarm.sim.scenarios import Scenario
from cbfswarm.wire import AgentStatus, Goal, Pose, SimTick, WheelCommand
from cbfswarm.wire.keys import SIM_NAMESPACE, SIM_TICK_TOPIC

__all__ = ["RecordedRun", "RobotLog", "load_run", "run_config", "write_report"]

FloatArray = NDArray[np.float64]

log = logging.getLogger(__name__)


def run_config(recording: Recording, overrides: dict[str, Any] | None = None) -> SimConfig:
    """The run's configuration: what the recording says (``cbfswarm launch --record``
    stores it), then ``overrides`` (set flags), then the defaults."""
    stored = recording.run_info().get("config")
    known = {f.name for f in fields(SimConfig)}
    options = {k: v for k, v in (stored or {}).items() if k in known}
    options.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return SimConfig(**options)


@dataclass
class _Replay:
    """The state of a replay while messages go by (receive order)."""

    start_ns: int | None = None
    current_tick: int = -1
    ticks: dict[int, tuple[float, SimTick]] = field(default_factory=dict)
    final_poses: dict[int, dict[str, Pose]] = field(default_factory=dict)
    by_tick: dict[tuple[str, int], VelocityRow] = field(default_factory=dict)
    held_at_tick: dict[int, dict[str, VelocityRow]] = field(default_factory=dict)
    latest_status: dict[str, AgentStatus] = field(default_factory=dict)
    poses: dict[str, list[tuple[float, Pose]]] = field(default_factory=dict)
    last_goal: dict[str, Goal] = field(default_factory=dict)
    robots: dict[str, RobotLog] = field(default_factory=dict)
    solve_times_s: list[float] = field(default_factory=list)
    latencies_s: list[float] = field(default_factory=list)
    latency_times_s: list[float] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)

    def robot(self, robot: str) -> RobotLog:
        if robot not in self.robots:
            self.robots[robot] = RobotLog()
            if robot not in self.order:
                self.order.append(robot)
        return self.robots[robot]


def _replay(recording: Recording, reader: MessageReader, dt_s: float) -> _Replay:
    state = _Replay()
    tick_key_tail = f"/{SIM_NAMESPACE}/{SIM_TICK_TOPIC}"
    for recorded in recording.messages():
        if state.start_ns is None:
            state.start_ns = recorded.log_time_ns
        time_s = (recorded.log_time_ns - state.start_ns) * 1e-9
        message = reader.recorded(recorded.key, recorded.payload)
        if message is None:
            continue
        topic = type(message).__name__
        state.counts[topic] = state.counts.get(topic, 0) + 1
        if isinstance(message, SimTick):
            if not recorded.key.endswith(tick_key_tail) or message.tick in state.ticks:
                continue  # a cell's frame repeats poses of the tick; a tick is kept once
            state.ticks[message.tick] = (time_s, message)
            state.current_tick = max(state.current_tick, message.tick)
            state.held_at_tick[message.tick] = {
                robot: status_velocities(status) for robot, status in state.latest_status.items()
            }
            for pose in message.poses:
                if pose.robot not in state.order:
                    state.order.append(pose.robot)
        elif isinstance(message, AgentStatus):
            robot = message.robot
            sim_time_s = message.tick * dt_s if message.tick <= state.current_tick else 0.0
            state.robot(robot).add(time_s, sim_time_s, message)
            if message.filter_status != "idle":
                state.solve_times_s.append(message.solve_time_s)
            if state.current_tick >= 0:  # the simulator keeps statuses once tick 0 is out
                state.latest_status[robot] = message
            # Lockstep: a robot's last status of tick k (per-publisher order: its startup
            # statuses come before its status of tick 0), the simulator's rule.
            state.by_tick[(robot, message.tick)] = status_velocities(message)
        elif isinstance(message, Pose):
            state.poses.setdefault(message.robot, []).append((time_s, message))
            if message.tick is not None:
                state.final_poses.setdefault(message.tick, {})[message.robot] = message
            if message.robot not in state.order:
                state.order.append(message.robot)
        elif isinstance(message, WheelCommand):
            running = state.current_tick >= 0 or not state.ticks
            if running and message.pose_stamp_s is not None:
                state.latencies_s.append(recorded.log_time_s - message.pose_stamp_s)
                state.latency_times_s.append(time_s)
        elif isinstance(message, Goal):
            state.last_goal[message.robot] = message
    return state


def _mode(state: _Replay, clock: str | None, dt_s: float) -> Mode:
    """Where the states come from: ``clock`` if known (``launch --record`` stores it,
    ``report --clock`` says it), else from the ticks' stamps: a realtime simulator never
    publishes tick k before ``k dt`` after tick 0, a lockstep one as fast as its agents
    answer (so a lockstep run slower than real time reads as realtime: say ``--clock``)."""
    if not state.ticks:
        return "poses"
    if clock in ("lockstep", "realtime"):
        return clock  # type: ignore[return-value]
    first, last = min(state.ticks), max(state.ticks)
    if last == first:
        return "realtime"
    span_s = state.ticks[last][1].stamp_s - state.ticks[first][1].stamp_s
    return "lockstep" if span_s < 0.9 * (last - first) * dt_s else "realtime"


def _robot_ids(state: _Replay, stored: Any) -> tuple[str, ...]:
    if isinstance(stored, list) and stored:
        return tuple(str(robot) for robot in stored)
    if state.ticks:
        return tuple(pose.robot for pose in state.ticks[min(state.ticks)][1].poses)
    return tuple(state.order)


def _pose_arrays(poses: Iterable[Pose], ids: tuple[str, ...]) -> tuple[FloatArray, FloatArray]:
    by_robot = {pose.robot: pose for pose in poses}
    missing = [robot for robot in ids if robot not in by_robot]
    if missing:
        raise ConfigError(f"no pose of {missing[:5]} in a state of the recording")
    positions = np.array([[by_robot[r].x_m, by_robot[r].y_m] for r in ids], dtype=np.float64)
    headings = np.array([by_robot[r].theta_rad for r in ids], dtype=np.float64)
    return positions, headings


def _states(
    state: _Replay, ids: tuple[str, ...], mode: Mode, dt_s: float
) -> tuple[list[tuple[FloatArray, FloatArray]], list[list[VelocityRow]]]:
    """The states (positions, headings) and each step's velocity rows."""
    states: list[tuple[FloatArray, FloatArray]] = []
    rows: list[list[VelocityRow]] = []
    if mode != "poses":
        tick = min(state.ticks)
        while tick in state.ticks:
            states.append(_pose_arrays(state.ticks[tick][1].poses, ids))
            tick += 1
        final = state.final_poses.get(tick, {})
        if mode == "lockstep" and all(robot in final for robot in ids):
            states.append(_pose_arrays(final.values(), ids))
        first = min(state.ticks)
        for step in range(first, first + len(states) - 1):
            if mode == "lockstep":
                rows.append([state.by_tick.get((robot, step), NAN_VELOCITIES) for robot in ids])
            else:
                held = state.held_at_tick.get(step + 1, {})
                rows.append([held.get(robot, NAN_VELOCITIES) for robot in ids])
        return states, rows
    streams = [state.poses.get(robot, []) for robot in ids]
    if any(not stream for stream in streams):
        missing = [robot for robot, stream in zip(ids, streams, strict=True) if not stream]
        raise ConfigError(f"the recording has no pose of {missing[:5]}")
    start = max(stream[0][0] for stream in streams)
    end = max(stream[-1][0] for stream in streams)
    cursors = [0] * len(ids)
    statuses = {robot: state.robots.get(robot, RobotLog()) for robot in ids}
    status_cursors = dict.fromkeys(ids, -1)
    for k in range(math.floor((end - start) / dt_s) + 1):
        instant = start + k * dt_s
        poses = []
        for i, stream in enumerate(streams):
            while cursors[i] + 1 < len(stream) and stream[cursors[i] + 1][0] <= instant:
                cursors[i] += 1
            poses.append(stream[cursors[i]][1])
        states.append(_pose_arrays(poses, ids))
        if k == 0:
            continue
        row: list[VelocityRow] = []
        for robot in ids:
            robot_log = statuses[robot]
            cursor = status_cursors[robot]
            while cursor + 1 < len(robot_log.times_s) and robot_log.times_s[cursor + 1] <= instant:
                cursor += 1
            status_cursors[robot] = cursor
            row.append(
                (*robot_log.desired[cursor], *robot_log.safe[cursor])
                if cursor >= 0
                else NAN_VELOCITIES
            )
        rows.append(row)
    return states, rows


def load_run(
    recording: Recording,
    config: SimConfig | None = None,
    *,
    lone_baseline: bool = True,
    clock: str | None = None,
) -> RecordedRun:
    """Rebuild the run of ``recording`` (see the module doc).

    Args:
        recording: An opened recording.
        config: The run's configuration (default: :func:`run_config`).
        lone_baseline: Also simulate every robot alone from its start to its goal, for
            ``reach_time_ratio`` (as ``cbfswarm launch`` does).
        clock: ``lockstep`` or ``realtime`` if known (default: the recording's, else
            found from the ticks' stamps).

    Raises:
        ConfigError: the recording holds no state of the swarm (no tick, no pose of
            every robot).
    """
    config = config or run_config(recording)
    info = recording.run_info()
    reader = MessageReader("report", log)
    clock = clock or info.get("clock")
    state = _replay(recording, reader, config.dt_s)
    mode = _mode(state, clock, config.dt_s)
    ids = _robot_ids(state, info.get("robot_ids"))
    if not ids:
        raise ConfigError(f"{recording.path}: no pose and no tick in the recording")
    states, rows = _states(state, ids, mode, config.dt_s)
    if not states:
        raise ConfigError(f"{recording.path}: no complete state of the swarm in the recording")
    goals = []
    for index, robot in enumerate(ids):
        robot_log = state.robots.get(robot)
        goal = state.last_goal.get(robot)
        if robot_log is not None and robot_log.goals:
            goals.append(robot_log.goals[-1][1:])
        elif goal is not None:
            goals.append((goal.x_m, goal.y_m))
        else:
            goals.append(tuple(states[0][0][index]))
    positions0, headings0 = states[0]
    scenario = Scenario(
        name=str(info.get("scenario", recording.path.stem)),
        start_positions=positions0,
        start_headings=headings0,
        goals=np.array(goals, dtype=np.float64).reshape(len(ids), 2),
        robot_ids=ids,
    )
    record = Recorder(scenario, config, positions0, headings0)
    for (positions, headings), row in zip(states[1:], rows, strict=True):
        record.add_step(positions, headings)
        record.add_velocities(row)
    trajectory = record.trajectory(
        clock=mode, swarm=info.get("swarm"), recording=str(recording.path)
    )
    totals = status_totals(state.latest_status.get(r) for r in ids)
    metrics = metrics_from_trajectory(
        trajectory,
        config,
        state.solve_times_s,
        infeasible_count=totals["infeasible_count"],
        scenario=scenario if lone_baseline else None,
    )
    metrics = replace(metrics, deadlock_events=totals["deadlock_events"])
    result = {
        **metrics.to_dict(),
        "share_messages": totals["share_messages"],
        "share_fallbacks": totals["share_fallbacks"],
        "share_stale": totals["share_stale"],
        "clock": mode,
        # Each agent keeps its deadlock rule's state to itself (as with cbfswarm launch).
        "deadlock_episodes": None,
        "deadlock_resolved": None,
        "deadlock_unresolved": None,
        "deadlock_blocked_s": None,
        "deadlock_robots": None,
        "recording": _recording_figures(recording, state, reader, mode, config),
        "goal_changes": {
            robot: [list(goal) for goal in state.robots[robot].goals]
            for robot in ids
            if robot in state.robots and len(state.robots[robot].goals) > 1
        },
    }
    return RecordedRun(
        trajectory, result, state.robots, state.latencies_s, state.latency_times_s, mode
    )


def _recording_figures(
    recording: Recording, state: _Replay, reader: MessageReader, mode: Mode, config: SimConfig
) -> dict[str, Any]:
    """Tick rate, latencies, message counts and what the recorder dropped."""
    latencies = np.array(state.latencies_s, dtype=np.float64)
    tick_rate = None
    if len(state.ticks) > 1:
        times = sorted(time_s for time_s, _ in state.ticks.values())
        tick_rate = (len(times) - 1) / (times[-1] - times[0]) if times[-1] > times[0] else None
    recorder = recording.metadata.get(RECORDER_METADATA, {})
    return {
        "file": str(recording.path),
        "truncated": recording.truncated,
        "mode": mode,
        "dt_s": config.dt_s,
        "tick_rate_hz": tick_rate,
        "latency_median_s": float(np.median(latencies)) if latencies.size else None,
        "latency_p99_s": float(np.percentile(latencies, 99)) if latencies.size else None,
        "messages": dict(sorted(state.counts.items())),
        "decode_errors": reader.dropped,
        "recorder_dropped": int(recorder["dropped"]) if "dropped" in recorder else None,
    }


def write_report(run: RecordedRun, out: Path, *, plots: bool, gif: bool, quiet: bool) -> list[Path]:
    """The simulator's files (``metrics.json``, ``trajectory.npz``, ``trajectories.png``,
    ``min_distance.png``, ``run.gif``) and the filter's: one figure per robot, the
    status timeline and the latencies. Returns the filter figures written."""
    write_run_outputs(run.trajectory, run.metrics, out, plots=plots, gif=gif, quiet=quiet)
    written: list[Path] = []
    if plots:
        try:
            from cbfswarm.experiments.report_plots import write_filter_plots

            written = write_filter_plots(run, out)
        except ModuleNotFoundError as error:
            if not quiet:
                print(f"filter plots skipped: {error}")
    if not quiet:
        print_summary(run.metrics, out)
        figures = run.metrics["recording"]
        rate = figures["tick_rate_hz"]
        print(f"recording            {figures['file']} ({run.mode}); ", end="")
        print(f"ticks at {rate:.1f} Hz" if rate else "no ticks", end="")
        if figures["latency_median_s"] is not None:
            print(
                f"; pose->command median {1e3 * figures['latency_median_s']:.2f} ms, "
                f"p99 {1e3 * figures['latency_p99_s']:.2f} ms",
                end="",
            )
        print(f"; decode errors {figures['decode_errors']}")
    return written
