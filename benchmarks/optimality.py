"""Issue 13's optimality target: iterated on frozen states, how close do the adaptive
shares get to the central optimum?

States: every 25th step (N <= 16; every 60th at N = 32, 150th at N = 64) of the
half-shared local runs of the compare suite's single-integrator cases
(``cbfswarm.experiments.compare.default_suite``, in-process, default sensing radius),
each a frozen ``(x^{t-1}, x^t, û = P(x^t))``: states with binding rows only (the central
optimum differs from û). On each, :class:`AdaptiveLocalFilter` is called ``--iterations``
times with the state frozen (the anchored range from ``w = (x^t - x^{t-1}) / dt``;
default configuration: plan-following, rho 2, over-relaxation 1.8) and compared with:

- the central optimum (``CentralFilter``, same limit): error ``max |u - u*|`` (m/s)
  and the gap ``cost / cost* - 1`` with ``cost = sum ||u_i - û_i||^2``;
- whether the optimum's split is in range (every exchange pair has a split ``y_i in
  [lo_i, b - lo_j]`` with ``a_i u*_i <= y_i``, ``a_j u*_j <= b - y_i``);
- the in-range optimum (central rows plus ``a_i u_i <= b - lo_j``, ``a_j u_j <= b - lo_i``
  per exchange pair): the best any split in the range can do.

    python -m benchmarks.optimality [--iterations 800] [--range anchor|zero] [--limit box]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from benchmarks._common import write
from cbfswarm.agent import _share_kernels as sk
from cbfswarm.agent.adaptive_batch import AdaptiveLocalFilter
from cbfswarm.agent.controller import PController
from cbfswarm.agent.shares import ShareConfig, anchor_kappa, exchange_radius_m
from cbfswarm.coordinator.central_cbf import (
    CentralFilter,
    _solve_working_set,
    _with_limit_rows,
    central_rows,
)
from cbfswarm.experiments.compare import default_suite
from cbfswarm.sim.runner import simulate

REACHED_MPS = 1e-4


def _exchange_pairs(x: np.ndarray, params: Any) -> list[tuple[int, int]]:
    radius = exchange_radius_m(params)
    first, second = np.triu_indices(len(x), 1)
    gaps = np.linalg.norm(x[first] - x[second], axis=1)
    return [(int(i), int(j)) for i, j, g in zip(first, second, gaps, strict=True) if g <= radius]


def _lower_ends(
    x: np.ndarray, w: np.ndarray, i: int, j: int, params: Any, dt: float, anchored: bool
) -> tuple[float, float, float, np.ndarray]:
    d = x[i] - x[j]
    bound = sk.pair_bound(d[0], d[1], params.safety_distance_m, params.gamma_per_s, False)
    if not anchored:
        return 0.0, 0.0, bound, d
    lo_i, lo_j = sk.anchor_bounds(
        2 * d[0], 2 * d[1], w[i, 0], w[i, 1], w[j, 0], w[j, 1], bound, anchor_kappa(params, dt)
    )
    return lo_i, lo_j, bound, d


def in_range(x, w, optimum, params, dt, anchored) -> bool:  # type: ignore[no-untyped-def]
    for i, j in _exchange_pairs(x, params):
        lo_i, lo_j, bound, d = _lower_ends(x, w, i, j, params, dt, anchored)
        used_i, used_j = -2 * d @ optimum[i], 2 * d @ optimum[j]
        if max(used_i, lo_i) + max(used_j, lo_j) > bound + 1e-12 * (1 + abs(bound)):
            return False
    return True


def in_range_optimum(x, w, desired, params, dt, anchored) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Central QP plus the range rows of every exchange pair (exact, daqp)."""
    count = len(x)
    C, b, _, _ = central_rows(params, x)
    C, b = _with_limit_rows(params, count, C, b)
    extra_rows, extra_bounds = [], []
    for i, j in _exchange_pairs(x, params):
        lo_i, lo_j, bound, d = _lower_ends(x, w, i, j, params, dt, anchored)
        for owner, sign, other_lo in ((i, -1.0, lo_j), (j, 1.0, lo_i)):
            row = np.zeros(2 * count)
            row[2 * owner : 2 * owner + 2] = sign * 2 * d
            extra_rows.append(row)
            extra_bounds.append(bound - other_lo)
    if extra_rows:
        C = np.vstack([C, np.array(extra_rows)])
        b = np.concatenate([b, np.array(extra_bounds)])
    target = desired.reshape(-1)
    _, solution = _solve_working_set(
        target, C, b, params.max_speed_mps, "daqp", np.zeros(len(b), dtype=bool)
    )
    return solution.reshape(count, 2)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--iterations", type=int, default=800)
    parser.add_argument("--range", choices=("anchor", "zero"), default="anchor")
    parser.add_argument("--limit", choices=("box", "disc"), default="box")
    args = parser.parse_args()
    anchored = args.range == "anchor"
    specs = [
        s
        for s in default_suite(seeds=2, multiprocess=False, speed_limit=args.limit)
        if s.filter == "local"
        and s.responsibility == "half"
        and s.dynamics == "single"
        and s.sensing_radius_m is None
    ]
    rows: list[dict[str, Any]] = []
    started = time.time()
    for spec in specs:
        config = spec.config()
        params = config.filter_params()
        trajectory = simulate(spec.build(), config, lone_baseline=False).trajectory
        central = CentralFilter.from_config(config)
        controller = PController(1.0, config.max_speed_mps)
        every = 25 if spec.agents <= 16 else (60 if spec.agents <= 32 else 150)
        for t in range(every, len(trajectory.positions) - 1, every):
            x, before = trajectory.positions[t], trajectory.positions[t - 1]
            desired = controller.command_batch(x, trajectory.goals)
            solved = central.filter(x, desired)
            optimum = solved.velocities
            cost_star = float(np.sum((optimum - desired) ** 2))
            if solved.status.value != "optimal" or cost_star < 1e-10:
                continue
            w = (x - before) / config.dt_s
            adaptive = AdaptiveLocalFilter(
                params, config.dt_s, ShareConfig(args.range), robot_ids=trajectory.robot_ids
            )
            for _ in range(args.iterations):
                u = adaptive.filter_batch(x, desired, velocity_prev=w).velocities
            restricted = in_range_optimum(x, w, desired, params, config.dt_s, anchored)
            cost = float(np.sum((u - desired) ** 2))
            cost_restricted = float(np.sum((restricted - desired) ** 2))
            rows.append(
                {
                    "case": spec.case,
                    "step": t,
                    "agents": spec.agents,
                    "in_range": in_range(x, w, optimum, params, config.dt_s, anchored),
                    "error_mps": float(np.abs(u - optimum).max()),
                    "gap": cost / cost_star - 1.0,
                    "gap_in_range_optimum": cost_restricted / cost_star - 1.0,
                    "error_vs_in_range_optimum_mps": float(np.abs(u - restricted).max()),
                    "max_pair_excess": adaptive.max_pair_excess,
                }
            )
        print(f"{spec.case}: {len(rows)} states so far, {time.time() - started:.0f} s", flush=True)
    inside = [r for r in rows if r["in_range"]]
    gaps = np.array([r["gap"] for r in rows])
    summary = {
        "states": len(rows),
        "in_range": len(inside),
        "in_range_reached_1e-4": sum(r["error_mps"] <= REACHED_MPS for r in inside),
        "max_error_in_range_mps": max((r["error_mps"] for r in inside), default=None),
        "gap_median": float(np.median(gaps)),
        "gap_p90": float(np.percentile(gaps, 90)),
        "gap_median_out_of_range": float(
            np.median([r["gap"] for r in rows if not r["in_range"]] or [np.nan])
        ),
        "gap_in_range_optimum_median": float(np.median([r["gap_in_range_optimum"] for r in rows])),
        "reached_in_range_optimum_1e-4": sum(
            r["error_vs_in_range_optimum_mps"] <= REACHED_MPS for r in rows
        ),
        "max_pair_excess": max(r["max_pair_excess"] for r in rows),
    }
    print(
        f"{summary['states']} frozen states ({args.range} range, {args.limit} limit, "
        f"{args.iterations} iterations): optimum's split in range in {summary['in_range']}, "
        f"of which {summary['in_range_reached_1e-4']} reached it within 1e-4 m/s (max error "
        f"{summary['max_error_in_range_mps']}); gap median {100 * summary['gap_median']:.1f} % "
        f"(p90 {100 * summary['gap_p90']:.1f} %); best in-range split's gap median "
        f"{100 * summary['gap_in_range_optimum_median']:.1f} %; reached that in-range optimum "
        f"(1e-4) in {summary['reached_in_range_optimum_1e-4']}; max pair excess "
        f"{summary['max_pair_excess']:.2e}"
    )
    path = write(
        f"optimality_{args.range}_{args.limit}",
        {"iterations": args.iterations, "summary": summary, "states": rows},
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
