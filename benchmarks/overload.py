"""Issue 22: realtime safety under CPU overload, with command expiry and without.

Runs realtime launches that overload this machine and reads each run's
``trajectory.npz``: the closest pair and the steps with a pair below ``Ds - 0.1 mm``,
beside the simulator's tick rate, its tick gaps and the robot-ticks braked because a
command expired. Families (each once with expiry, the default, and once with
``--ignore-expiry``, the simulator applying every command until the next one, as before):

- ``two-swarms``: two 32-agent swarms side by side (circle, radius 2 m, dt 0.02 s;
  the second ``--swarm other --seed 1``), each stopped by ``--timeout``;
- ``hogs``: one 32-agent swarm beside three busy CPU hogs.

    python -m benchmarks.overload [--agents 32] [--seconds 150] [--family two-swarms hogs]

Target: 0 steps below Ds - 0.1 mm in every run with expiry.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._common import write
from cbfswarm.sim.trajectory import Trajectory

BELOW_TOLERANCE_M = 1e-4
"""A step counts as below Ds when a pair is closer than Ds minus this (m)."""
HOG = "import time\nwhile True:\n    pass\n"


def launch_argv(agents: int, seconds: float, out: Path, *flags: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cbfswarm",
        "launch",
        "--agents",
        str(agents),
        "--scenario",
        "circle",
        "--radius",
        "2",
        "--clock",
        "realtime",
        "--dt",
        "0.02",
        "--max-steps",
        "100000",
        "--timeout",
        str(seconds),
        "--no-plots",
        "--quiet",
        "--out",
        str(out),
        *flags,
    ]


def safety(out: Path) -> dict[str, Any]:
    """Closest pair and steps below Ds (from trajectory.npz) and the simulator's timing."""
    trajectory = Trajectory.load(out / "trajectory.npz")
    positions = trajectory.positions
    gaps = trajectory.min_pair_distance_per_step()
    ds = trajectory.safety_distance_m
    ticks = np.diff(trajectory.times_s)
    report = json.loads((out / "sim_report.json").read_text())
    return {
        "min_distance_m": float(gaps.min()),
        "steps_below_ds": int(np.count_nonzero(gaps < ds - BELOW_TOLERANCE_M)),
        "steps": int(len(gaps) - 1),
        "tick_rate_hz": report["tick_rate_hz"],
        "tick_gap_median_s": float(np.median(ticks)) if ticks.size else None,
        "tick_gap_max_s": float(ticks.max()) if ticks.size else None,
        "expired_stops": report.get("expired_stops"),
        "latency_p99_s": report["latency_p99_s"],
        "at_goal": int(
            np.count_nonzero(
                np.linalg.norm(positions[-1] - trajectory.goals, axis=1)
                <= trajectory.config.get("goal_tolerance_m", 0.05)
            )
        ),
    }


def run_family(family: str, agents: int, seconds: float, expiry: bool, root: Path) -> list[Any]:
    flags = [] if expiry else ["--ignore-expiry"]
    outs = [root / f"{family}-{'expiry' if expiry else 'ignored'}-{k}" for k in range(2)]
    hogs: list[subprocess.Popen[bytes]] = []
    launches: list[subprocess.Popen[bytes]] = []
    try:
        if family == "hogs":
            hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(3)]
            runs = [launch_argv(agents, seconds, outs[0], *flags)]
        else:
            runs = [
                launch_argv(agents, seconds, outs[0], *flags),
                launch_argv(agents, seconds, outs[1], "--swarm", "other", "--seed", "1", *flags),
            ]
        launches = [subprocess.Popen(argv, stderr=subprocess.DEVNULL) for argv in runs]
        for launch in launches:
            launch.wait(timeout=seconds + 600)
    finally:
        for process in [*launches, *hogs]:
            if process.poll() is None:
                process.kill()
                process.wait()
    results = []
    for out in outs[: len(launches)]:
        try:
            results.append(safety(out))
        except (OSError, KeyError, ValueError) as error:
            results.append({"error": f"{type(error).__name__}: {error}"})
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=150.0)
    parser.add_argument(
        "--family", nargs="+", choices=("two-swarms", "hogs"), default=["two-swarms", "hogs"]
    )
    parser.add_argument("--only-expiry", action="store_true", help="skip --ignore-expiry runs")
    args = parser.parse_args()
    figures: dict[str, Any] = {"agents": args.agents, "seconds": args.seconds}
    with tempfile.TemporaryDirectory() as tmp:
        for family in args.family:
            for expiry in (True,) if args.only_expiry else (True, False):
                started = time.time()
                name = f"{family}/{'expiry' if expiry else 'ignore-expiry'}"
                figures[name] = run_family(family, args.agents, args.seconds, expiry, Path(tmp))
                print(f"{name} ({time.time() - started:.0f} s):", flush=True)
                for result in figures[name]:
                    print("   ", json.dumps(result), flush=True)
    print(f"wrote {write('overload', figures)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
