"""Issue 7 target 4: a realtime multi-process swarm on this machine.

Runs ``cbfswarm launch --clock realtime`` (32 agent processes + simulator +
coordinator by default, 50 Hz) and reports what the simulator measured: the tick rate it
held, the share of robot-ticks whose applied command was computed from a pose older than
the previous tick ("missed"), pose -> command latency (median, p99), and the agents' peak
resident memory. Two configurations in the same run:

- ``baseline``: the design before this issue (every pose of the swarm in one frame per
  tick, agents stepping on their own timer);
- ``scoped``: agents hear only their grid cell (``--pose-source cells``), step as soon
  as a new frame arrives (``--trigger pose``, the default with cells) and report status
  at 10 Hz instead of every step (``--status-rate 10``);
- ``scoped-router``: the same, every process a Zenoh client of the launcher acting as
  router (``--topology router``: N links instead of a mesh's N^2/2).

    python -m benchmarks.realtime [--agents 32] [--rate 50] [--seconds 20]

Targets: 50 Hz held, < 1 % missed ticks, p99 latency <= 5 ms, <= 60 MB per agent.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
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


def run(agents: int, rate_hz: float, seconds: float, extra: list[str], out: Path) -> dict[str, Any]:
    steps = int(seconds * rate_hz)
    metrics = launch_realtime(agents, 1.0 / rate_hz, steps, out, *extra)
    sim = metrics["simulator"]
    robot_ticks = max(1, sim["ticks"] * agents)
    return {
        "tick_rate_hz": sim["tick_rate_hz"],
        "target_rate_hz": rate_hz,
        "missed_share": sim["missed_ticks"] / robot_ticks,
        "latency_median_ms": 1e3 * (sim["latency_median_s"] or float("nan")),
        "latency_p99_ms": 1e3 * (sim["latency_p99_s"] or float("nan")),
        "agent_max_rss_mib": metrics["agent_max_rss_mib"],
        "agent_mean_rss_mib": metrics["agent_mean_rss_mib"],
        "collision_steps": metrics["collision_steps"],
        "min_pair_distance_m": metrics["min_pair_distance_m"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, default=32)
    parser.add_argument("--rate", type=float, default=50.0, help="control rate in Hz [50]")
    parser.add_argument("--seconds", type=float, default=20.0, help="run length [20 s]")
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--out", type=Path, default=None, help="JSON output")
    args = parser.parse_args(argv)
    rows = {}
    print(f"{'config':>9} {'Hz':>6} {'missed':>7} {'p50 ms':>7} {'p99 ms':>7} {'RSS MiB':>8}")
    for name in args.configs:
        with tempfile.TemporaryDirectory() as tmp:
            row = run(args.agents, args.rate, args.seconds, CONFIGS[name], Path(tmp) / name)
        rows[name] = row
        print(
            f"{name:>9} {row['tick_rate_hz']:>6.1f} {100 * row['missed_share']:>6.1f}% "
            f"{row['latency_median_ms']:>7.1f} {row['latency_p99_ms']:>7.1f} "
            f"{row['agent_max_rss_mib']:>8.1f}",
            flush=True,
        )
    path = write(
        "realtime",
        {"agents": args.agents, "rate_hz": args.rate, "seconds": args.seconds, "rows": rows},
        args.out,
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
