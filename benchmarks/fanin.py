"""Issue 7 target 5: pose fan-in per agent, scoped (grid cells) against unscoped.

Runs real multi-process swarms (``cbfswarm launch --clock realtime``) of N agents on a
circle whose radius grows with N (constant spacing, so constant local density) and
reads each agent's own count of the pose-carrying messages it received (the summary
line every ``cbfswarm agent`` prints on exit). Three designs:

- ``poses``: one message per robot per tick on its pose key (what a mocap relay
  sends): an agent receives N messages per tick;
- ``frames``: the simulator's one frame per tick with every pose: one message per tick,
  but its size (bytes) grows with N;
- ``cells``: the agent's own pose plus the frame of the grid cell it is in: both the
  count and the size depend on the local density only.

    python -m benchmarks.fanin [--sizes 8 16 32 64 128] [--dt 0.1] [--steps 100]

Agents step at 1/dt; on 2 cores 128 agents cannot all hold the rate, so the figures
that matter are per tick (messages or bytes per agent per simulator tick).
"""

from __future__ import annotations

import argparse
import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks._common import launch_realtime, write

SUMMARY = re.compile(
    r"agent (\S+): .* (\d+) pose messages received \(([\d.]+) per s, ([\d.]+) KiB/s"
)
SPACING_M = 0.5  # arc length between neighbours on the start circle


def run_one(
    count: int, source: str, dt_s: float, steps: int, out: Path, topology: str = "mesh"
) -> dict[str, Any]:
    radius = max(1.0, SPACING_M * count / (2 * math.pi))
    started = time.monotonic()
    flags = ["--radius", f"{radius:.3f}", "--pose-source", source, "--topology", topology]
    report = launch_realtime(count, dt_s, steps, out, *flags)["simulator"]
    rates, kib = [], []
    for log in sorted((out / "logs").glob("agent-*.log")):
        match = SUMMARY.search(log.read_text(errors="replace"))
        if match:
            rates.append(float(match.group(3)))
            kib.append(float(match.group(4)))
    tick_hz = report["tick_rate_hz"] or float("nan")
    mean_rate = sum(rates) / len(rates) if rates else float("nan")
    mean_kib = sum(kib) / len(kib) if kib else float("nan")
    return {
        "agents": count,
        "source": source,
        "radius_m": radius,
        "agents_reporting": len(rates),
        "tick_rate_hz": tick_hz,
        "messages_per_agent_per_s": mean_rate,
        "kib_per_agent_per_s": mean_kib,
        "messages_per_agent_per_tick": mean_rate / tick_hz if tick_hz else float("nan"),
        "bytes_per_agent_per_tick": 1024 * mean_kib / tick_hz if tick_hz else float("nan"),
        "wall_s": time.monotonic() - started,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64, 128])
    parser.add_argument(
        "--sources", nargs="+", default=["poses", "frames", "cells"], help="designs to run"
    )
    parser.add_argument("--dt", type=float, default=0.1, help="control period in s [0.1]")
    parser.add_argument("--steps", type=int, default=100, help="simulator ticks per run")
    parser.add_argument(
        "--topology", choices=("mesh", "router"), default="mesh", help="Zenoh topology"
    )
    parser.add_argument("--out", type=Path, default=None, help="JSON output")
    args = parser.parse_args(argv)
    rows = []
    print(f"{'N':>5} {'design':>7} {'tick Hz':>8} {'msg/tick':>9} {'B/tick':>9} {'msg/s':>8}")
    for count in args.sizes:
        for source in args.sources:
            with tempfile.TemporaryDirectory() as tmp:
                try:
                    row = run_one(
                        count, source, args.dt, args.steps, Path(tmp) / "run", args.topology
                    )
                except (RuntimeError, subprocess.TimeoutExpired) as error:
                    # An overloaded run is a result too: record it and go on.
                    print(f"{count:>5} {source:>7} failed: {str(error)[:200]}", flush=True)
                    rows.append({"agents": count, "source": source, "error": str(error)[-500:]})
                    continue
            rows.append(row)
            print(
                f"{count:>5} {source:>7} {row['tick_rate_hz']:>8.1f} "
                f"{row['messages_per_agent_per_tick']:>9.2f} "
                f"{row['bytes_per_agent_per_tick']:>9.0f} "
                f"{row['messages_per_agent_per_s']:>8.1f}",
                flush=True,
            )
    path = write(
        "fanin",
        {"dt_s": args.dt, "steps": args.steps, "topology": args.topology, "rows": rows},
        args.out,
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
