"""What the filter did, from a recording: per-robot figures, the status timeline and the
latencies (needs the ``plot`` extra; drawn like :mod:`cbfswarm.sim.plots`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cbfswarm.experiments.observe import STATUS_CLASSES, STATUS_COLOURS
from cbfswarm.sim.plots import new_figure, require_plotting

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from cbfswarm.experiments.recorded_run import RecordedRun, RobotLog

__all__ = ["FILTER_DIR", "write_filter_plots"]

FILTER_DIR = "filter"
"""Sub-folder of the per-robot figures (``filter/<robot>.png``)."""


def _class_band(axes: Axes, times_s: list[float], classes: list[str]) -> None:
    """Each status as a coloured span until the next one."""
    if not times_s:
        return
    ends = [*times_s[1:], times_s[-1]]
    start = 0
    for index in range(1, len(classes) + 1):
        if index == len(classes) or classes[index] != classes[start]:
            axes.axvspan(
                times_s[start], ends[index - 1], color=STATUS_COLOURS[classes[start]], lw=0
            )
            start = index


def time_label(run: RecordedRun) -> str:
    """The time axis of the status plots: simulated time in lockstep (the status's tick
    times dt), else the recorder's receive time."""
    return "simulated time (s)" if run.mode == "lockstep" else "receive time (s)"


def _times(run: RecordedRun, log: RobotLog) -> list[float]:
    return log.sim_times_s if run.mode == "lockstep" else log.times_s


def plot_robot(robot: str, log: RobotLog, path: Path, times_s: list[float], label: str) -> Path:
    """Desired vs safe speed, binding rows, and status class and token over time."""
    figure = new_figure(8.0, 6.0)
    speed, rows, status = figure.subplots(3, 1, sharex=True, height_ratios=(3, 2, 1.4))
    times = np.array(times_s)
    desired = np.hypot(*np.array(log.desired).reshape(-1, 2).T)
    safe = np.hypot(*np.array(log.safe).reshape(-1, 2).T)
    speed.plot(times, desired, color="0.45", lw=1.2, label="desired |û|")
    speed.plot(times, safe, color="#d62728", lw=1.0, label="safe |u|")
    speed.set_ylabel("speed (m/s)")
    speed.set_title(f"{robot}: what the filter did")
    speed.legend(loc="upper right", fontsize=8)
    rows.step(times, log.active, where="post", color="#1f77b4", lw=1.0)
    rows.set_ylabel("binding rows")
    _class_band(status, times_s, log.classes)
    status.set_yticks([])
    status.set_xlabel(label)
    tokens = sorted(set(log.tokens))
    status.set_ylabel("status")
    handles = [
        status.fill_between([], [], color=STATUS_COLOURS[name], label=name)
        for name in STATUS_CLASSES
        if name in log.classes
    ]
    status.legend(handles=handles, loc="upper right", fontsize=7, ncol=len(handles))
    status.set_title("filter status tokens: " + ", ".join(tokens), fontsize=8, loc="left")
    figure.savefig(path, dpi=90)
    return path


def plot_status_timeline(run: RecordedRun, path: Path) -> Path:
    """Every robot's status class over time, one row per robot."""
    ids = run.trajectory.robot_ids
    figure = new_figure(9.0, max(2.5, 0.22 * len(ids) + 1.2))
    axes = figure.subplots()
    for row, robot in enumerate(ids):
        log = run.robots.get(robot)
        if log is None or not log.times_s:
            continue
        times_s = _times(run, log)
        ends = [*times_s[1:], times_s[-1]]
        for start, end, name in zip(times_s, ends, log.classes, strict=True):
            axes.barh(row, end - start, left=start, height=0.8, color=STATUS_COLOURS[name], lw=0)
    axes.set_yticks(range(len(ids)), ids, fontsize=7)
    axes.invert_yaxis()
    axes.set_xlabel(time_label(run))
    axes.set_title("status of every robot")
    handles = [axes.fill_between([], [], color=STATUS_COLOURS[n], label=n) for n in STATUS_CLASSES]
    figure.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8)
    figure.savefig(path, dpi=90)
    return path


def plot_latency(run: RecordedRun, path: Path) -> Path:
    """Pose-to-command latency over time and its distribution."""
    figure = new_figure(9.0, 3.2)
    over_time, histogram = figure.subplots(1, 2, width_ratios=(2, 1))
    latencies_ms = 1e3 * np.array(run.latencies_s)
    over_time.plot(run.latency_times_s, latencies_ms, ".", ms=1.5, color="#1f77b4")
    over_time.set_xlabel("receive time (s)")
    over_time.set_ylabel("pose -> command (ms)")
    over_time.set_title("latency of every wheel command")
    if latencies_ms.size:
        histogram.hist(latencies_ms, bins=50, color="#1f77b4")
        median = float(np.median(latencies_ms))
        p99 = float(np.percentile(latencies_ms, 99))
        histogram.axvline(median, color="k", lw=1)
        histogram.set_title(f"median {median:.2f} ms, p99 {p99:.2f} ms", fontsize=9)
    histogram.set_xlabel("ms")
    figure.savefig(path, dpi=90)
    return path


def write_filter_plots(run: RecordedRun, out: Path) -> list[Path]:
    """``filter/<robot>.png`` for every robot that reported, ``status_timeline.png`` and
    ``latency.png``."""
    require_plotting()
    directory = out / FILTER_DIR
    directory.mkdir(parents=True, exist_ok=True)
    written = [
        plot_robot(
            robot,
            run.robots[robot],
            directory / f"{robot}.png",
            _times(run, run.robots[robot]),
            time_label(run),
        )
        for robot in run.trajectory.robot_ids
        if robot in run.robots
    ]
    written.append(plot_status_timeline(run, out / "status_timeline.png"))
    written.append(plot_latency(run, out / "latency.png"))
    return written
