"""Target 6: a 10,000-robot decentralized simulation in-process, in steps per second.

The "grid swap" of benchmarks/local.py at 10,000 robots (100 x 100 jittered grid, 0.4 m
apart, every robot sent to its mirror image through the centre: the whole crowd
crosses itself). Each step does what ``cbfswarm.sim.runner.simulate`` does for single
integrators: P commander, deadlock rule (right-hand), ``LocalFilter.filter_batch``
(grid neighbour search, rows, pruning, exact solves), integration. ``simulate`` itself
is not used because its per-state metrics check every pair (O(N^2) per state); here
collisions are counted every step with the grid pair search instead (not timed).

    python -m benchmarks.large [--agents 10000] [--steps 600] [--gamma 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks._common import machine, write
from benchmarks.local import DS, DT, SPEED, grid_swap
from cbfswarm.agent.controller import PController
from cbfswarm.agent.deadlock import DeadlockResolver
from cbfswarm.agent.local_cbf import LocalFilter, candidate_pairs
from cbfswarm.cbf import FilterParams
from cbfswarm.sim.world import integrate_single_integrator

TARGET_STEPS_PER_S = 10.0


def run(count: int, steps: int, gamma: float) -> dict[str, float | int]:
    starts, goals = grid_swap(count)
    local = LocalFilter(FilterParams(DS, gamma, SPEED))
    controller = PController(1.0, SPEED)
    resolver = DeadlockResolver(count, DT)
    positions = starts.copy()
    local.filter_batch(positions, np.zeros_like(positions))  # compile outside the timing
    step_times, filter_times, rows = [], [], []
    collisions = 0
    min_distance = np.inf
    for _ in range(steps):
        started = time.perf_counter()
        desired = controller.command_batch(positions, goals)
        desired, _ = resolver.adjust(positions, goals, desired)
        result = local.filter_batch(positions, desired)
        resolver.observe(result.active_rows)
        positions = integrate_single_integrator(positions, result.velocities, DT)
        step_times.append(time.perf_counter() - started)
        filter_times.append(result.solve_time_s)
        rows.append(float(np.mean(result.rows)))
        first, second = candidate_pairs(positions, 2.0 * DS)
        gaps = np.linalg.norm(positions[first] - positions[second], axis=1)
        collisions += int(np.count_nonzero(gaps < DS - 1e-9))
        if len(gaps):
            min_distance = min(min_distance, float(gaps.min()))
    median_step = float(np.median(step_times))
    return {
        "agents": count,
        "steps": steps,
        "gamma_per_s": gamma,
        "steps_per_s_median": 1.0 / median_step,
        "steps_per_s_overall": steps / float(np.sum(step_times)),
        "step_ms_median": 1e3 * median_step,
        "filter_ms_median": 1e3 * float(np.median(filter_times)),
        "rows_per_robot_mean": float(np.mean(rows)),
        "collision_pairs_over_run": collisions,
        "min_pair_distance_m": min_distance,
        "moved_m_mean": float(np.mean(np.linalg.norm(positions - starts, axis=1))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", type=int, default=10_000)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--gamma", type=float, nargs="+", default=[3.0, 1.0])
    args = parser.parse_args()
    runs = [run(args.agents, args.steps, gamma) for gamma in args.gamma]
    print(f"load average: {machine()['load_average_1_5_15']} (shared machine)")
    for f in runs:
        met = "met" if f["steps_per_s_median"] >= TARGET_STEPS_PER_S else "MISSED"
        print(
            f"{f['agents']} robots, gamma {f['gamma_per_s']:g}: "
            f"{f['steps_per_s_median']:.1f} steps/s (median step {f['step_ms_median']:.1f} ms, "
            f"filter {f['filter_ms_median']:.1f} ms, {f['rows_per_robot_mean']:.1f} rows per "
            f"robot), target {TARGET_STEPS_PER_S:g} steps/s: {met}; collisions "
            f"{f['collision_pairs_over_run']}, min distance {f['min_pair_distance_m']:.4f} m"
        )
    path = write("large", {"runs": runs, "target_steps_per_s": TARGET_STEPS_PER_S})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
