"""Local filter: the exact 2-D solver against proxsuite on the same QPs.

Takes states from a 32-robot circle swap (crowded steps included), times one robot's
local QP with each solver, and checks that they agree. Both are timed in the same run
(ratios, not absolute figures, are what carries over between noisy machines).

    python -m benchmarks.local_solver [--agents 32] [--steps 40]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.cbf import FilterParams, FilterStatus
from cbfswarm.errors import SolverError
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap

Sample = tuple[np.ndarray, np.ndarray]


def states(count: int, steps: int) -> list[Sample]:
    """(positions, desired) at ``steps`` evenly spaced steps of a local circle swap."""
    recorded: list[Sample] = []
    simulate(
        circle_swap(count),
        SimConfig(filter="local", max_steps=3000),
        lone_baseline=False,
        observer=lambda _, x, d, __: recorded.append((x.copy(), d.copy())),
    )
    picks = np.linspace(0, len(recorded) - 1, steps).astype(int)
    return [recorded[i] for i in picks]


def per_robot_times(solver: str, samples: list[Sample]) -> tuple[np.ndarray, np.ndarray, int]:
    """Per-solve times (s), velocities (NaN where the solver failed), failure count."""
    local = LocalFilter(FilterParams(0.17, 1.0, 0.2), solver=solver)  # type: ignore[arg-type]
    times, velocities, failures = [], [], 0
    for positions, desired in samples:
        for i in range(len(positions)):
            others = np.delete(positions, i, axis=0)
            started = time.perf_counter()
            try:
                result = local.filter(positions[i], desired[i], others)
                velocity = result.velocity
                # Every h >= 0 in these states, so u = 0 is feasible: "infeasible" here
                # is a solver failure, not a property of the problem.
                if result.status is not FilterStatus.OPTIMAL:
                    failures += 1
                    velocity = np.full(2, np.nan)
            except SolverError:
                failures += 1
                velocity = np.full(2, np.nan)
            times.append(time.perf_counter() - started)
            velocities.append(velocity)
    return np.array(times), np.array(velocities), failures


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", type=int, default=32)
    parser.add_argument("--steps", type=int, default=40, help="states sampled from the run")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/local_solver.json"))
    args = parser.parse_args()
    samples = states(args.agents, args.steps)
    exact_t, exact_v, exact_failures = per_robot_times("exact", samples)
    prox_t, prox_v, prox_failures = per_robot_times("proxsuite", samples)
    batch = LocalFilter(FilterParams(0.17, 1.0, 0.2))
    batch_t = []
    for positions, desired in samples:
        started = time.perf_counter()
        batch.filter_batch(positions, desired)
        batch_t.append((time.perf_counter() - started) / len(positions))
    us = 1e6
    figures = {
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "agents": args.agents,
        "solves": len(exact_t),
        "exact_us_median": us * float(np.median(exact_t)),
        "exact_us_p99": us * float(np.percentile(exact_t, 99)),
        "proxsuite_us_median": us * float(np.median(prox_t)),
        "proxsuite_us_p99": us * float(np.percentile(prox_t, 99)),
        "batched_exact_us_per_robot_median": us * float(np.median(batch_t)),
        "speedup_median": float(np.median(prox_t) / np.median(exact_t)),
        "max_abs_difference_mps": float(np.nanmax(np.abs(exact_v - prox_v))),
        "exact_failures": exact_failures,
        "proxsuite_failures": prox_failures,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    f = figures
    print(f"{f['solves']} single-robot solves from a {args.agents}-robot circle swap")
    print(f"exact 2-D solver  median {f['exact_us_median']:.1f} us, p99 {f['exact_us_p99']:.1f} us")
    print(f"proxsuite         median {f['proxsuite_us_median']:.1f} us, ", end="")
    print(f"p99 {f['proxsuite_us_p99']:.1f} us")
    print(f"batched exact     median {f['batched_exact_us_per_robot_median']:.1f} us per robot")
    print(f"speed-up          {f['speedup_median']:.1f}x (median)")
    print(f"max |difference|  {f['max_abs_difference_mps']:.2e} m/s where both solved")
    print(f"solver failures   exact {exact_failures}, proxsuite {prox_failures}")


if __name__ == "__main__":
    main()
