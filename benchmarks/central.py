"""Target 1: the centralized filter against a cvxopt formulation of the same QP.

Records a centralized circle swap (R = 1 m for N <= 32, 2 m above, where 1 m would
start robots closer than Ds), then replays every recorded state, in order, through:

* ``CentralFilter`` with proxsuite (the seed's configuration: one QP with every row
  that survives pruning, no working set) - the filter before issue 7;
* ``CentralFilter`` with proxsuite and with daqp, each with pruning and the warm-started
  working set (this module's defaults);
* on every ``--every``-th state, the baseline: cvxopt's ``solvers.qp`` on the same QP
  written as the Robotarium writes its barrier certificate (every pair, dense
  matrices, default tolerances), cvxopt with tight tolerances (1e-10), and quadprog
  (exact active set, the tests' reference) on the same unpruned QP: the optimum each
  filter returns is compared with quadprog's (target: 1e-6).

Times include building the matrices. The ratio is taken on the same states in the
same run (medians over those states). Parameters default to the Robotarium's
(cubic class-K, gain 100, 0.2 m/s, Ds 0.17 m, dt 0.033 s).

    python -m benchmarks.central [--agents 32 64] [--every 10]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from benchmarks._common import machine, median_ms, timed, write
from cbfswarm.cbf import FilterParams, FilterStatus
from cbfswarm.coordinator.central_cbf import CentralFilter, central_rows
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap

DS, SPEED, DT = 0.17, 0.2, 0.033
TIGHT = {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10, "show_progress": False}


def record(count: int, class_k: str, gamma: float, steps: int) -> list[tuple[np.ndarray, ...]]:
    """(positions, desired) of every step of a centralized circle swap."""
    states: list[tuple[np.ndarray, ...]] = []
    simulate(
        circle_swap(count, radius_m=1.0 if count <= 32 else 2.0),
        SimConfig(
            filter="central",
            class_k=class_k,
            gamma_per_s=gamma,
            max_steps=steps,
            safety_distance_m=DS,
            max_speed_mps=SPEED,
            dt_s=DT,
        ),
        lone_baseline=False,
        observer=lambda _, x, d, __: states.append((x.copy(), d.copy())),
    )
    return states


def cvxopt_step(
    central: CentralFilter, positions: np.ndarray, desired: np.ndarray, options: dict[str, Any]
) -> np.ndarray:
    """The same QP through cvxopt, every pair kept (the Robotarium's formulation)."""
    import cvxopt

    C, b, _, _ = central_rows(central.params, positions, prune=False)
    n = 2 * len(positions)
    G = np.vstack([C, np.eye(n), -np.eye(n)])
    h = np.concatenate([b, np.full(2 * n, central.params.max_speed_mps)])
    solution = cvxopt.solvers.qp(
        cvxopt.matrix(2.0 * np.eye(n)),
        cvxopt.matrix(-2.0 * desired.reshape(-1)),
        cvxopt.matrix(G),
        cvxopt.matrix(h),
        options=options,
    )
    return np.array(solution["x"]).reshape(-1, 2)


def quadprog_step(central: CentralFilter, positions: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """The same unpruned QP solved exactly by quadprog (Goldfarb-Idnani active set)."""
    import quadprog

    C, b, _, _ = central_rows(central.params, positions, prune=False)
    n = 2 * len(positions)
    G = np.vstack([-C, -np.eye(n), np.eye(n)])
    h = np.concatenate([-b, np.full(2 * n, -central.params.max_speed_mps)])
    return np.asarray(quadprog.solve_qp(np.eye(n), desired.reshape(-1), G.T, h)[0]).reshape(-1, 2)


def run(count: int, class_k: str, gamma: float, every: int, steps: int) -> dict[str, Any]:
    import cvxopt

    cvxopt.solvers.options["show_progress"] = False
    states = record(count, class_k, gamma, steps)
    filters = {
        "proxsuite_seed": CentralFilter(
            FilterParams(DS, gamma, SPEED, class_k=class_k), solver="proxsuite", working_set=False
        ),
        "proxsuite": CentralFilter(
            FilterParams(DS, gamma, SPEED, class_k=class_k), solver="proxsuite", working_set=True
        ),
        "daqp": CentralFilter(
            FilterParams(DS, gamma, SPEED, class_k=class_k), solver="daqp", working_set=True
        ),
    }
    times: dict[str, list[float]] = {name: [] for name in filters}
    times.update(cvxopt_default=[], cvxopt_tight=[])
    sampled: dict[str, list[float]] = {name: [] for name in filters}
    error = dict.fromkeys(filters, 0.0)
    error["cvxopt_default"] = error["cvxopt_tight"] = 0.0
    failures = dict.fromkeys(filters, 0)
    rows = []
    for step, (positions, desired) in enumerate(states):
        results = {}
        for name, central in filters.items():
            result = central.filter(positions, desired)
            results[name] = result
            times[name].append(result.solve_time_s)
            failures[name] += int(result.status is not FilterStatus.OPTIMAL)
        rows.append(results["daqp"].rows)
        if step % every:
            continue
        for name in filters:
            sampled[name].append(times[name][-1])
        quiet = {"show_progress": False}
        elapsed, loose = timed(cvxopt_step, filters["daqp"], positions, desired, quiet)
        times["cvxopt_default"].append(elapsed)
        elapsed, tight = timed(cvxopt_step, filters["daqp"], positions, desired, TIGHT)
        times["cvxopt_tight"].append(elapsed)
        exact = quadprog_step(filters["daqp"], positions, desired)
        for name, result in results.items():
            error[name] = max(error[name], float(np.abs(result.velocities - exact).max()))
        error["cvxopt_default"] = max(error["cvxopt_default"], float(np.abs(loose - exact).max()))
        error["cvxopt_tight"] = max(error["cvxopt_tight"], float(np.abs(tight - exact).max()))
    baseline = median_ms(times["cvxopt_default"])
    figures: dict[str, Any] = {
        "agents": count,
        "states": len(states),
        "sampled_states": len(times["cvxopt_default"]),
        "pairs": count * (count - 1) // 2,
        "rows_after_pruning_median": float(np.median(rows)),
        "cvxopt_default_ms_median": baseline,
        "cvxopt_tight_ms_median": median_ms(times["cvxopt_tight"]),
        "cvxopt_default_max_error_vs_quadprog_mps": error["cvxopt_default"],
        "cvxopt_tight_max_error_vs_quadprog_mps": error["cvxopt_tight"],
    }
    for name in filters:
        on_sample = median_ms(sampled[name])
        figures[f"{name}_ms_median_all_states"] = median_ms(times[name])
        figures[f"{name}_ms_p99_all_states"] = 1e3 * float(np.percentile(times[name], 99))
        figures[f"{name}_ms_median_sampled"] = on_sample
        figures[f"{name}_speedup_vs_cvxopt_default"] = baseline / on_sample
        figures[f"{name}_speedup_vs_cvxopt_tight"] = median_ms(times["cvxopt_tight"]) / on_sample
        figures[f"{name}_max_error_vs_quadprog_mps"] = error[name]
        figures[f"{name}_failures"] = failures[name]
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--class-k", default="cubic")
    parser.add_argument("--gamma", type=float, default=100.0)
    parser.add_argument("--every", type=int, default=10, help="cvxopt on every k-th state")
    parser.add_argument("--steps", type=int, default=700, help="steps recorded per run")
    parser.add_argument("--name", default="central", help="results file name (no .json)")
    args = parser.parse_args()
    started = time.time()
    runs = [run(n, args.class_k, args.gamma, args.every, args.steps) for n in args.agents]
    print(f"centralized filter, circle swap, {args.class_k} class-K, gain {args.gamma:g}")
    print(f"load average at the end: {machine()['load_average_1_5_15']} (shared machine)")
    header = f"{'N':>4} {'rows':>6} {'cvxopt':>9} {'seed prox':>10} {'proxsuite':>10} {'daqp':>9}"
    print(header + f" {'x prox':>7} {'x daqp':>7} {'err daqp':>9}")
    for f in runs:
        print(
            f"{f['agents']:>4} {f['rows_after_pruning_median']:>6.0f} "
            f"{f['cvxopt_default_ms_median']:>7.2f}ms "
            f"{f['proxsuite_seed_ms_median_sampled']:>8.2f}ms "
            f"{f['proxsuite_ms_median_sampled']:>8.2f}ms {f['daqp_ms_median_sampled']:>7.3f}ms "
            f"{f['proxsuite_speedup_vs_cvxopt_default']:>6.1f}x "
            f"{f['daqp_speedup_vs_cvxopt_default']:>6.1f}x "
            f"{f['daqp_max_error_vs_quadprog_mps']:>9.1e}"
        )
        print(
            f"     (cvxopt tight {f['cvxopt_tight_ms_median']:.2f} ms; max |u - quadprog|: "
            f"cvxopt {f['cvxopt_default_max_error_vs_quadprog_mps']:.1e}, tight "
            f"{f['cvxopt_tight_max_error_vs_quadprog_mps']:.1e}, proxsuite "
            f"{f['proxsuite_max_error_vs_quadprog_mps']:.1e} m/s; failures: "
            f"seed {f['proxsuite_seed_failures']}, proxsuite {f['proxsuite_failures']}, "
            f"daqp {f['daqp_failures']})"
        )
    path = write(
        args.name,
        {
            "class_k": args.class_k,
            "gamma": args.gamma,
            "runs": runs,
            "wall_s": time.time() - started,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
