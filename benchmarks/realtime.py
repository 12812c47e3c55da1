"""A realtime multi-process swarm on this machine, and what the machine was doing.

Runs ``cbfswarm launch --clock realtime`` (32 agent processes + simulator + coordinator
by default, 50 Hz) and reports, per configuration:

- what the simulator measured: the tick rate it held, the share of robot-ticks whose
  applied command was computed from a pose older than the previous tick ("missed"),
  pose -> command latency (median, p99), infeasible robot-steps and the closest pair;
- what the agents measured on themselves (their ``--report``): CPU time of the whole
  process per step (median, p99; every thread, Zenoh's included: robust to other load),
  their thread count and peak memory;
- the machine: the load average before the run and its largest value during it (a
  rate measured on a busy machine is labelled so), and the CPU an agent with no poses
  uses (an idle agent, alone on loopback, for ``--idle-seconds``).

Configurations (all in the same run, same starts and step):

- ``baseline``: every pose of the swarm in one frame per tick, agents on their own timer;
- ``scoped``: agents hear only their grid cell (``--pose-source cells``), step on each
  new frame, status at 10 Hz;
- ``scoped-router``: the same through one router (N links instead of a mesh's N^2/2).

    python -m benchmarks.realtime [--agents 32] [--rate 50] [--seconds 20]

Targets (issue 23): >= 49.5 Hz, < 1 % missed, p99 <= 10 ms, 0 infeasible, CPU per agent
step <= 0.3 ms median, idle agent <= 1 % of a core, <= 3 threads, <= 60 MiB per agent.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks._common import launch_realtime, write

CONFIGS = {
    "baseline": ["--pose-source", "frames", "--trigger", "timer"],
    "scoped": ["--pose-source", "cells", "--status-rate", "10"],
    "scoped-router": [
        "--pose-source",
        "cells",
        "--status-rate",
        "10",
        "--topology",
        "router",
    ],
}

BUSY_LOAD = 1.0
"""A 1-minute load average above this before a run: the machine was not quiet."""
SETTLE_S = 120.0
"""How long a run waits for the load of the one before to fade."""


class LoadWatch:
    """The largest 1-minute load average seen while it runs (sampled every second)."""

    def __init__(self) -> None:
        self.peak = os.getloadavg()[0]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _watch(self) -> None:
        while not self._stop.wait(1.0):
            self.peak = max(self.peak, os.getloadavg()[0])

    def __enter__(self) -> LoadWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def process_cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far (s), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def idle_agent(seconds: float) -> dict[str, Any]:
    """CPU share (% of a core) and threads of an agent alone on loopback with no poses."""
    argv = [sys.executable, "-m", "cbfswarm", "agent", "--id", "idle", "--swarm", "idlebench"]
    argv += ["--clock", "realtime", "--listen", "tcp/127.0.0.1:0"]
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(3.0)  # imports, warm-up, session
        if process.poll() is not None:
            raise RuntimeError(f"the idle agent exited with {process.returncode}")
        before, started = process_cpu_s(process.pid), time.monotonic()
        time.sleep(seconds)
        used = process_cpu_s(process.pid) - before
        threads = len(os.listdir(f"/proc/{process.pid}/task"))
        return {"cpu_percent": 100 * used / (time.monotonic() - started), "threads": threads}
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def settle(limit_s: float = SETTLE_S) -> None:
    """Wait (at most ``limit_s``) for the 1-minute load average to fall below
    :data:`BUSY_LOAD`: the previous run's load lingers in it for a minute."""
    deadline = time.monotonic() + limit_s
    while os.getloadavg()[0] > BUSY_LOAD and time.monotonic() < deadline:
        time.sleep(2.0)


def run(agents: int, rate_hz: float, seconds: float, extra: list[str], out: Path) -> dict[str, Any]:
    steps = int(seconds * rate_hz)
    settle()
    load_before = os.getloadavg()[0]
    with LoadWatch() as load:
        metrics = launch_realtime(agents, 1.0 / rate_hz, steps, out, *extra)
    sim = metrics["simulator"]
    cpu = metrics.get("agent_cpu") or {}
    robot_ticks = max(1, sim["ticks"] * agents)
    return {
        "load_before": load_before,
        "load_peak": load.peak,
        "busy_before": load_before > BUSY_LOAD,
        "tick_rate_hz": sim["tick_rate_hz"],
        "target_rate_hz": rate_hz,
        "missed_share": sim["missed_ticks"] / robot_ticks,
        "latency_median_ms": 1e3 * (sim["latency_median_s"] or float("nan")),
        "latency_p99_ms": 1e3 * (sim["latency_p99_s"] or float("nan")),
        "infeasible_robot_steps": metrics["infeasible_count"],
        "cpu_ms_per_step_median": cpu.get("cpu_ms_per_step_median"),
        "cpu_ms_per_step_p99": cpu.get("cpu_ms_per_step_p99"),
        "agent_threads_max": cpu.get("threads_max"),
        "agent_max_rss_mib": metrics["agent_max_rss_mib"],
        "agent_mean_rss_mib": metrics["agent_mean_rss_mib"],
        "collision_steps": metrics["collision_steps"],
        "min_pair_distance_m": metrics["min_pair_distance_m"],
        "agents_at_goal": metrics["agents_at_goal"],
    }


def _figure(value: float | None, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, default=32)
    parser.add_argument("--rate", type=float, default=50.0, help="control rate in Hz [50]")
    parser.add_argument("--seconds", type=float, default=20.0, help="run length [20 s]")
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument(
        "--idle-seconds",
        type=float,
        default=10.0,
        help="how long the idle agent is measured (0: not measured) [10 s]",
    )
    parser.add_argument("--out", type=Path, default=None, help="JSON output")
    args = parser.parse_args(argv)
    idle = idle_agent(args.idle_seconds) if args.idle_seconds > 0 else None
    if idle is not None:
        print(
            f"idle agent (no poses): {idle['cpu_percent']:.2f} % of a core, "
            f"{idle['threads']} threads",
            flush=True,
        )
    rows = {}
    print(
        f"{'config':>13} {'load':>10} {'Hz':>6} {'missed':>7} {'p50 ms':>7} {'p99 ms':>7} "
        f"{'infeas':>6} {'CPU ms/step':>12} {'thr':>4} {'RSS MiB':>8} {'at goal':>7}"
    )
    for name in args.configs:
        with tempfile.TemporaryDirectory() as tmp:
            row = run(args.agents, args.rate, args.seconds, CONFIGS[name], Path(tmp) / name)
        rows[name] = row
        load = f"{row['load_before']:.1f}/{row['load_peak']:.0f}"
        cpu = _figure(row["cpu_ms_per_step_median"], 5, 2) + "/"
        cpu += _figure(row["cpu_ms_per_step_p99"], 5, 2).strip()
        print(
            f"{name:>13} {load:>10} {row['tick_rate_hz']:>6.1f} "
            f"{100 * row['missed_share']:>6.1f}% {row['latency_median_ms']:>7.1f} "
            f"{row['latency_p99_ms']:>7.1f} {row['infeasible_robot_steps']:>6} {cpu:>12} "
            f"{row['agent_threads_max'] or '-':>4} {row['agent_max_rss_mib']:>8.1f} "
            f"{row['agents_at_goal']:>4}/{args.agents}"
            + ("  (machine busy before the run)" if row["busy_before"] else ""),
            flush=True,
        )
    print("load: 1-minute load average before the run / its peak during it")
    path = write(
        "realtime",
        {
            "agents": args.agents,
            "rate_hz": args.rate,
            "seconds": args.seconds,
            "idle_agent": idle,
            "rows": rows,
        },
        args.out,
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
