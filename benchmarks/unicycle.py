"""Issue 12: unicycle (Duckiebot) circle-swap makespans, certified vs unsafe vs rps v2.

Circle swaps N = 16 (R = 1 m), 32 (R = 1 m) and 32 (R = 2 m), start seeds 0-4 (1 mm
start noise), unicycles, dt 0.033 s, Ds 0.17 m, 0.2 m/s, gamma 1/s, the right-hand
deadlock rule, 6,000-step limit, for both filters and both mappers, each with the
executed-motion certificate (``--certificate turn``, the default; ``clip``: the bare
speed clip) and without it (``none``: the behaviour before issue 12, unsafe). Every
variant runs from the same starts in the same run; the figures are medians over the
seeds.

Baseline: the Robotarium's safe unicycle certificate, rps v2's
``create_uni_barrier_certificate(safety_radius=Ds, projection_distance=0.05,
velocity_magnitude_limit=0.2)`` (cvxopt), from the same starts, with the same P
commander and exact integration; the desired unicycle command is the near-identity map
(l = 0.05 m, the certificate's own inverse) of the P command; rps has no deadlock rule.
rps is not a dependency of the project: pass a checkout of
github.com/robotarium/robotarium_python_simulator (v2, commit b23069e) with ``--rps DIR``
(the directory holding ``rps/``), or a bare git directory of it with ``--rps-git DIR``;
without either the baseline is skipped.

    python -m benchmarks.unicycle [--seeds 0 1 2 3 4] [--rps DIR | --rps-git DIR]
        [--certificates none turn] [--cases 16:1 32:1 32:2] [--skip-rps]
        [--mappers near_identity --point-distances 0.17 0.22 0.27]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._common import write
from cbfswarm.agent.controller import PController
from cbfswarm.agent.mapper import near_identity_batch
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap
from cbfswarm.sim.world import integrate_unicycle, pair_distances

DS, DT, SPEED, PROJECTION_M = 0.17, 0.033, 0.2, 0.05
MAX_STEPS = 6000
BREACH_M = 1e-4
"""The issue's target: robot-steps below Ds by more than this (m)."""
CASES = ((16, 1.0), (32, 1.0), (32, 2.0))
FILTERS = ("local", "central")
MAPPERS = ("algorithm1", "near_identity")


def run_cbfswarm(
    count: int,
    radius: float,
    seed: int,
    filter_name: str,
    mapper: str,
    certificate: str,
    point_distance_m: float | None = None,
) -> dict[str, Any]:
    started = time.perf_counter()
    result = simulate(
        circle_swap(count, radius_m=radius, seed=seed),
        SimConfig(
            filter=filter_name,  # type: ignore[arg-type]
            dynamics="unicycle",
            mapper=mapper,  # type: ignore[arg-type]
            certificate=certificate,  # type: ignore[arg-type]
            point_distance_m=point_distance_m,
            max_steps=MAX_STEPS,
        ),
        lone_baseline=False,
    )
    m = result.metrics
    distance = result.trajectory.min_pair_distance_per_step()
    return {
        "steps": m.steps if m.reached_all else None,
        "agents_at_goal": m.agents_at_goal,
        "min_distance_m": m.min_pair_distance_m,
        "collision_steps": m.collision_steps,
        "steps_below_breach": int(np.count_nonzero(distance < DS - BREACH_M)),
        "turned_fraction": m.turned_fraction,
        "clipped_fraction": m.clipped_fraction,
        "wall_s": time.perf_counter() - started,
    }


def load_rps(checkout: Path | None, git_dir: Path | None) -> Callable[..., Any] | None:
    """rps' ``create_uni_barrier_certificate``, from a checkout or a bare git dir."""
    if checkout is None and git_dir is not None:
        checkout = Path(tempfile.mkdtemp(prefix="rps-"))
        archive = subprocess.run(
            ["git", f"--git-dir={git_dir}", "archive", "HEAD", "rps"],
            capture_output=True,
            check=True,
        )
        subprocess.run(["tar", "-x", "-C", str(checkout)], input=archive.stdout, check=True)
    if checkout is None:
        return None
    sys.path.insert(0, str(checkout))
    from rps.utilities.barrier_certificates import create_uni_barrier_certificate

    return create_uni_barrier_certificate  # type: ignore[no-any-return]


def run_rps(certificate_factory: Callable[..., Any], count: int, radius: float, seed: int) -> dict:
    """rps v2's unicycle certificate on the near-identity map of the P command."""
    started = time.perf_counter()
    scenario = circle_swap(count, radius_m=radius, seed=seed)
    positions = scenario.start_positions.copy()
    headings = scenario.start_headings.copy()
    goals = scenario.goals
    certify = certificate_factory(
        safety_radius=DS, projection_distance=PROJECTION_M, velocity_magnitude_limit=SPEED
    )
    commander = PController(1.0, SPEED)
    distances = [float(pair_distances(positions).min())]
    reached = None
    failures = 0
    for step in range(MAX_STEPS):
        if np.all(np.linalg.norm(positions - goals, axis=1) <= 0.05):
            reached = step
            break
        desired = commander.command_batch(positions, goals)
        v, omega = near_identity_batch(desired, headings, PROJECTION_M)
        state = np.vstack([positions.T, headings])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            safe = certify(np.vstack([v, omega]), state)
        failures += any("QP failed" in str(w.message) for w in caught)
        positions, headings = integrate_unicycle(positions, headings, safe[0], safe[1], DT)
        distances.append(float(pair_distances(positions).min()))
    distance = np.array(distances)
    return {
        "steps": reached,
        "agents_at_goal": int(np.sum(np.linalg.norm(positions - goals, axis=1) <= 0.05)),
        "min_distance_m": float(distance.min()),
        "collision_steps": int(np.count_nonzero(distance < DS - 1e-9)),
        "steps_below_breach": int(np.count_nonzero(distance < DS - BREACH_M)),
        "qp_failures": failures,
        "wall_s": time.perf_counter() - started,
    }


def _median(values: list[int | None]) -> float | None:
    """Median makespan over seeds; None if any seed did not finish (a deadlock)."""
    if not values or any(v is None for v in values):
        return None
    return float(np.median([v for v in values if v is not None]))


def summarize(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (variant, case): median makespan, finished seeds, worst distance,
    total breaches."""
    rows: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for run in runs:
        key = (run["variant"], run["filter"], run["mapper"], run["agents"], run["radius_m"])
        rows.setdefault(key, []).append(run)
    out = []
    for (variant, filter_name, mapper, count, radius), group in rows.items():
        steps = [r["steps"] for r in group]
        out.append(
            {
                "variant": variant,
                "filter": filter_name,
                "mapper": mapper,
                "agents": count,
                "radius_m": radius,
                "seeds": len(group),
                "finished": sum(s is not None for s in steps),
                "median_steps": _median(steps),
                "median_finished_steps": float(np.median([s for s in steps if s is not None]))
                if any(s is not None for s in steps)
                else None,
                "min_distance_m": min(r["min_distance_m"] for r in group),
                "collision_steps": sum(r["collision_steps"] for r in group),
                "steps_below_breach": sum(r["steps_below_breach"] for r in group),
            }
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--certificates", nargs="+", default=["none", "turn"])
    parser.add_argument("--filters", nargs="+", default=list(FILTERS))
    parser.add_argument("--mappers", nargs="+", default=list(MAPPERS))
    parser.add_argument("--cases", nargs="+", default=[f"{n}:{r:g}" for n, r in CASES])
    parser.add_argument("--rps", type=Path, default=None, help="checkout holding rps/")
    parser.add_argument("--rps-git", type=Path, default=None, help="bare git dir of rps")
    parser.add_argument("--skip-rps", action="store_true")
    parser.add_argument(
        "--point-distances",
        type=float,
        nargs="+",
        default=None,
        metavar="M",
        help="near-identity only: certified runs with the look-ahead points kept this far "
        "apart (m) instead of the default (a variant each)",
    )
    parser.add_argument("--name", default="unicycle")
    args = parser.parse_args()
    cases = [(int(c.split(":")[0]), float(c.split(":")[1])) for c in args.cases]
    rps = None if args.skip_rps else load_rps(args.rps, args.rps_git)
    runs: list[dict[str, Any]] = []
    for count, radius in cases:
        for seed in args.seeds:
            for filter_name in args.filters:
                for mapper in args.mappers:
                    variants: list[tuple[str, str, float | None]] = [
                        (c, c, None) for c in args.certificates
                    ]
                    if args.point_distances and mapper == "near_identity":
                        variants = [(f"turn@{d:g}", "turn", d) for d in args.point_distances]
                    for label, certificate, distance in variants:
                        record = run_cbfswarm(
                            count, radius, seed, filter_name, mapper, certificate, distance
                        )
                        record.update(
                            variant=label,
                            filter=filter_name,
                            mapper=mapper,
                            agents=count,
                            radius_m=radius,
                            seed=seed,
                        )
                        runs.append(record)
                        print(
                            f"N={count} R={radius:g} seed {seed} {filter_name}/{mapper}/"
                            f"{label}: {record['steps']} steps, min "
                            f"{record['min_distance_m']:.4f} m, {record['steps_below_breach']} "
                            f"steps below Ds-0.1mm ({record['wall_s']:.0f} s)",
                            flush=True,
                        )
            if rps is not None:
                record = run_rps(rps, count, radius, seed)
                record.update(
                    variant="rps-v2",
                    filter="rps",
                    mapper="near_identity",
                    agents=count,
                    radius_m=radius,
                    seed=seed,
                )
                runs.append(record)
                print(
                    f"N={count} R={radius:g} seed {seed} rps v2: {record['steps']} steps "
                    f"({record['agents_at_goal']}/{count} at goal), min "
                    f"{record['min_distance_m']:.4f} m, {record['steps_below_breach']} steps "
                    f"below Ds-0.1mm ({record['wall_s']:.0f} s)",
                    flush=True,
                )
    summary = summarize(runs)
    for row in summary:
        print(row, flush=True)
    path = write(args.name, {"runs": runs, "summary": summary, "seeds": args.seeds})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
