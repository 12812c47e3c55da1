"""Target 3 (issues 7 and 13): circle-swap makespan, our filters vs the Robotarium's.

Circle swaps of N = 16, 32 (R = 1 m) and 64 robots (R = 2 m, where 1 m would start
robots closer than Ds), start seeds 0-4 (``circle_swap(N, R, seed=s)``, 1 mm start
noise: the starts ``cbfswarm sim --seed s`` draws), single integrators, dt 0.033 s,
Ds 0.17 m, 0.2 m/s, gamma 1/s, the right-hand deadlock rule. Filters: central, local
with adaptive responsibility, local half-shared; each with the box limit
(``|u|_inf <= 0.2``) and the disc (``||u|| <= 0.2``, 32-gon): every comparison below
states its limit and runs every filter with it.

Baseline, from the same starts in the same run: the Robotarium's centralized
single-integrator barrier certificate, rps v1
(``create_single_integrator_barrier_certificate``: cubic class-K, gain 100, cvxopt;
desired velocities from the same P controller, which rps rescales to ``||u|| <= 0.2``
before its QP; there is no speed limit inside its QP). rps v1 is not a dependency and
is never copied into the project: extract it from the Robotarium's simulator history,
e.g. with the ``fetch`` tool on ``github:robotarium/robotarium_python_simulator`` (commit
ecb9103, directory ``rps``) or ``pip install
git+https://github.com/robotarium/robotarium_python_simulator@ecb9103``, and point
``--robotarium`` (default ``$ROBOTARIUM_RPS`` or ``/tmp/rps_v1``) at the folder that
holds ``rps/``. Without it the benchmark exits with an error (it does not skip the
baseline). A run counts as not finished if it has not within ``--max-steps``.

    python -m benchmarks.makespan [--seeds 5] [--baseline-seeds-64 5] [--max-steps 6000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._common import write
from cbfswarm.agent.controller import PController
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap

CASES = ((16, 1.0), (32, 1.0), (64, 2.0))
FILTERS = (("central", "adaptive"), ("local", "adaptive"), ("local", "half"))
LIMITS = ("box", "disc")
DS, SPEED, DT = 0.17, 0.2, 0.033


def load_robotarium(path: Path) -> Any:
    """rps v1's certificate factory, or SystemExit with how to get it."""
    if not (path / "rps" / "utilities" / "barrier_certificates.py").exists():
        raise SystemExit(
            f"benchmarks.makespan: the Robotarium baseline (rps v1) is not at {path}: extract "
            "directory rps/ of github:robotarium/robotarium_python_simulator at commit ecb9103 "
            "(e.g. with the fetch tool, or pip install "
            "git+https://github.com/robotarium/robotarium_python_simulator@ecb9103) and pass "
            "--robotarium FOLDER (or set ROBOTARIUM_RPS); the comparison is not run without it"
        )
    sys.path.insert(0, str(path))
    try:
        from rps.utilities.barrier_certificates import (
            create_single_integrator_barrier_certificate,
        )
    except ImportError as error:
        raise SystemExit(
            f"benchmarks.makespan: cannot import rps v1 from {path}: {error}"
        ) from None
    return create_single_integrator_barrier_certificate


def robotarium(factory: Any, count: int, radius: float, seed: int, max_steps: int) -> dict:
    scenario = circle_swap(count, radius_m=radius, seed=seed)
    certificate = factory(barrier_gain=100, safety_radius=DS, magnitude_limit=SPEED)
    controller = PController(1.0, SPEED)
    x = scenario.start_positions.copy()
    goals = scenario.goals
    first, second = np.triu_indices(count, 1)
    smallest, above, steps = np.inf, 0, None
    started = time.time()
    for step in range(max_steps):
        if np.all(np.linalg.norm(goals - x, axis=1) <= 0.05):
            steps = step
            break
        desired = controller.command_batch(x, goals)
        u = np.asarray(certificate(desired.T.copy(), x.T.copy())).T
        above += int(np.count_nonzero(np.linalg.norm(u, axis=1) > SPEED * (1 + 1e-6)))
        x = x + DT * u
        smallest = min(smallest, float(np.linalg.norm(x[first] - x[second], axis=1).min()))
    return {
        "agents": count,
        "seed": seed,
        "filter": "robotarium",
        "speed_limit": "rps v1's (desired rescaled to 0.2; none in its QP)",
        "steps": steps,
        "min_pair_distance_m": smallest,
        "robot_steps_above_speed": above,
        "wall_s": time.time() - started,
    }


def ours(
    count: int,
    radius: float,
    seed: int,
    filter_name: str,
    responsibility: str,
    limit: str,
    max_steps: int,
) -> dict:
    started = time.time()
    result = simulate(
        circle_swap(count, radius_m=radius, seed=seed),
        SimConfig(
            filter=filter_name,  # type: ignore[arg-type]
            responsibility=responsibility,  # type: ignore[arg-type]
            speed_limit=limit,  # type: ignore[arg-type]
            gamma_per_s=1.0,
            max_steps=max_steps,
        ),
        lone_baseline=False,
    )
    m = result.metrics
    speeds = np.linalg.norm(result.trajectory.safe, axis=2)
    return {
        "agents": count,
        "seed": seed,
        "filter": filter_name if filter_name == "central" else f"local-{responsibility}",
        "speed_limit": limit,
        "steps": m.steps if m.reached_all else None,
        "collision_steps": m.collision_steps,
        "min_pair_distance_m": m.min_pair_distance_m,
        "robot_steps_above_speed": int(np.count_nonzero(speeds > SPEED * (1 + 1e-9))),
        "wall_s": time.time() - started,
    }


def _median(steps: list[int | None]) -> float:
    return float(np.median([np.inf if s is None else s for s in steps]))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--max-steps", type=int, default=6000)
    parser.add_argument("--seeds", type=int, default=5, help="start seeds 0..SEEDS-1")
    parser.add_argument(
        "--baseline-seeds-64",
        type=int,
        default=None,
        help="Robotarium runs at N = 64 for seeds 0..K-1 only (each takes ~10 min) "
        "[default: all seeds]",
    )
    parser.add_argument(
        "--counts", default="16,32,64", help="circle sizes to run, e.g. 64 [default: all]"
    )
    parser.add_argument(
        "--first-seed", type=int, default=0, help="start seeds FIRST..SEEDS-1 [default: 0]"
    )
    parser.add_argument(
        "--baseline-only", action="store_true", help="only the Robotarium runs (for a split run)"
    )
    parser.add_argument(
        "--robotarium",
        type=Path,
        default=Path(os.environ.get("ROBOTARIUM_RPS", "/tmp/rps_v1")),
        help="folder holding rps v1's rps/ package",
    )
    args = parser.parse_args()
    factory = load_robotarium(args.robotarium)  # first: fails loudly when missing
    runs: list[dict[str, Any]] = []
    counts = {int(c) for c in args.counts.split(",")}
    for count, radius in CASES:
        if count not in counts:
            continue
        for seed in range(args.first_seed, args.seeds):
            for limit in () if args.baseline_only else LIMITS:
                for filter_name, responsibility in FILTERS:
                    runs.append(
                        ours(
                            count, radius, seed, filter_name, responsibility, limit, args.max_steps
                        )
                    )
                    r = runs[-1]
                    print(
                        f"N={count:<3} seed {seed} {limit:<4} {r['filter']:<14} {r['steps']} "
                        f"steps, min distance {r['min_pair_distance_m']:.4f} m, above 0.2 m/s "
                        f"{r['robot_steps_above_speed']}",
                        flush=True,
                    )
            limited = count == 64 and args.baseline_seeds_64 is not None
            if limited and seed >= args.baseline_seeds_64:
                continue
            runs.append(robotarium(factory, count, radius, seed, args.max_steps))
            r = runs[-1]
            print(
                f"N={count:<3} seed {seed} robotarium     {r['steps']} steps, min distance "
                f"{r['min_pair_distance_m']:.4f} m, above 0.2 m/s {r['robot_steps_above_speed']}",
                flush=True,
            )
    summary: dict[str, Any] = {}
    for count, _ in CASES:
        for name in sorted({(r["filter"], r["speed_limit"]) for r in runs}):
            steps = [
                r["steps"]
                for r in sorted(runs, key=lambda r: r["seed"])
                if r["agents"] == count and (r["filter"], r["speed_limit"]) == name
            ]
            if steps:
                summary[f"{count}/{name[0]}/{name[1]}"] = {
                    "seed0": steps[0],
                    "median": _median(steps),
                    "seeds": len(steps),
                    "all": steps,
                }
    print("N / filter / limit: seed 0, median over seeds")
    for key, value in summary.items():
        print(f"  {key}: {value['seed0']}, {value['median']:g} ({value['seeds']} seeds)")
    name = "makespan" if not args.baseline_only else f"makespan_baseline_{args.counts}"
    path = write(name, {"runs": runs, "summary": summary})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
