"""Target 3: circle-swap makespan (steps until every robot is at its goal), no collisions.

Circle swaps of N = 16, 32 (R = 1 m) and 64 robots (R = 2 m, where 1 m would start
robots closer than Ds), single integrators, dt 0.033 s, Ds 0.17 m, 0.2 m/s, the
right-hand deadlock rule, with the local (decentralized) and the central filter, each
at SimConfig's default gain (linear, 1/s) and at 3/s. Baseline: the Robotarium's
barrier certificate solved by cvxopt (cubic class-K, gain 100, speed pre-scaled to
0.2 m/s), step counts quoted in issue 7 (step counts do not depend on the machine).
A run counts as deadlocked if it has not finished within ``--max-steps``.

    python -m benchmarks.makespan [--max-steps 6000]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from benchmarks._common import write
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap

BASELINE_STEPS = {4: 526, 16: 868, 32: 1825, 64: 2067}
"""Robotarium certificate (cvxopt), from issue 7 (64 robots at R = 2 m)."""
CASES = ((16, 1.0), (32, 1.0), (64, 2.0))
SETTINGS = (("local", 1.0), ("local", 3.0), ("central", 1.0), ("central", 3.0))


def run(count: int, radius: float, filter_name: str, gamma: float, max_steps: int) -> dict:
    started = time.time()
    result = simulate(
        circle_swap(count, radius_m=radius),
        SimConfig(filter=filter_name, gamma_per_s=gamma, max_steps=max_steps),  # type: ignore[arg-type]
    )
    m = result.metrics
    lone = None if m.lone_reach_time_s is None else round(m.lone_reach_time_s / 0.033)
    return {
        "agents": count,
        "radius_m": radius,
        "filter": filter_name,
        "gamma_per_s": gamma,
        "steps": m.steps if m.reached_all else None,
        "reached_all": m.reached_all,
        "collision_steps": m.collision_steps,
        "min_pair_distance_m": m.min_pair_distance_m,
        "deadlock_events": m.deadlock_events,
        "lone_steps": lone,
        "baseline_steps": BASELINE_STEPS[count],
        "wall_s": time.time() - started,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--max-steps", type=int, default=6000)
    args = parser.parse_args()
    runs: list[dict[str, Any]] = []
    for count, radius in CASES:
        for filter_name, gamma in SETTINGS:
            runs.append(run(count, radius, filter_name, gamma, args.max_steps))
            f = runs[-1]
            steps = f["steps"] if f["steps"] is not None else f"deadlock (> {args.max_steps})"
            met = (
                f["steps"] is not None
                and f["steps"] < f["baseline_steps"]
                and f["collision_steps"] == 0
            )
            print(
                f"N={count:<3} R={radius:g} {filter_name:<7} gamma {gamma:g}: {steps} steps "
                f"(baseline {f['baseline_steps']}, lone {f['lone_steps']}), collisions "
                f"{f['collision_steps']}, min distance {f['min_pair_distance_m']:.4f} m: "
                f"{'met' if met else 'MISSED'}",
                flush=True,
            )
    path = write("makespan", {"runs": runs, "baseline_steps": BASELINE_STEPS})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
