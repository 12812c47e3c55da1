"""Target 2: the decentralized filter's solve per agent, and a 1,000-robot step vs ORCA.

Part 1, per-agent solve with k = 0..10 neighbour rows (plus the 4 box rows): a robot
among k neighbours at 0.2-0.45 m whose rows all survive pruning, desired velocity
toward them. Timed per call from Python: the compiled exact solver
(``_kernels.project_single``, what ``LocalFilter.filter`` calls), the numpy exact solver
(the path before numba), daqp on the same 2-variable QP (the issue's reference, about
15 us), and the whole ``LocalFilter.filter`` call (argument checks and row building
included).

Part 2, a whole in-process step for 1,000 robots (issue 13's task by default: robots on
a jittered square grid 0.4 m apart, each sent to another robot's start, a random
permutation; ``--task mirror``: each to its mirror image through the centre), run for
``--steps`` steps, from the same starts in the same run, by today's half-shared
``LocalFilter.filter_batch`` (compiled), adaptive responsibility
(``AdaptiveLocalFilter``, compiled; box and disc limit), each with the right-hand
deadlock rule, at gamma 1 and 3 1/s, and by ORCA (C++ RVO2 through the ``pyrvo``
wheel, which is not a dependency: ``pip install --no-deps pyrvo``; without it the
benchmark exits with an error instead of skipping the comparison). Reported: mean
progress (start minus final goal distance), filter time per step (neighbour search
included; only ORCA's ``do_step`` is timed, its preferred velocities are set from
Python beforehand, untimed, which favours ORCA) and pair-steps closer than Ds.

    python -m benchmarks.local [--agents 1000] [--steps 300] [--skip-solve]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from benchmarks._common import machine, write
from cbfswarm.agent import _kernels
from cbfswarm.agent._kernels import BOX_NORMALS
from cbfswarm.agent.controller import PController
from cbfswarm.agent.deadlock import DeadlockResolver
from cbfswarm.agent.local_cbf import LocalFilter, candidate_pairs
from cbfswarm.agent.pipeline import make_adaptive_filter
from cbfswarm.agent.qp2d import project_onto_polygons
from cbfswarm.agent.rows import search_radius_m
from cbfswarm.cbf import FilterParams
from cbfswarm.sim.runner import SimConfig

DS, SPEED, DT = 0.17, 0.2, 0.033
GAMMA = 3.0  # per s; the gain the makespan benchmark uses for the local filter
GAMMAS = (1.0, 3.0)  # SimConfig's default and the tuned one, for the 1,000-robot step


def grid_swap(count: int, spacing_m: float = 0.4, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Starts on a jittered square grid and goals mirrored through the centre."""
    side = int(np.ceil(np.sqrt(count)))
    index = np.arange(count)
    grid = np.column_stack([index % side, index // side]).astype(float) * spacing_m
    grid -= grid.mean(axis=0)
    rng = np.random.default_rng(seed)
    starts = grid + rng.uniform(-0.02, 0.02, size=grid.shape)
    return starts, -grid


def one_robot_problem(k: int, rng: np.random.Generator, local: LocalFilter) -> tuple[Any, ...]:
    """A robot at the origin with k neighbours whose rows can all bind."""
    while True:
        angles = rng.uniform(0.0, 2.0 * np.pi, k)
        radii = rng.uniform(0.2, 0.45, k)
        neighbours = np.column_stack([radii * np.cos(angles), radii * np.sin(angles)])
        gaps = neighbours[:, None] - neighbours[None]
        spaced = k < 2 or np.min(np.linalg.norm(gaps, axis=2) + 9 * np.eye(k)) > DS
        rows = local.build(np.zeros(2), neighbours)
        A, b = rows.normals, rows.bounds
        if spaced and len(b) == k:
            break
    heading = rng.uniform(0.0, 2.0 * np.pi)
    desired = SPEED * np.array([np.cos(heading), np.sin(heading)])
    A_all = np.ascontiguousarray(np.concatenate([A, BOX_NORMALS]))
    b_all = np.concatenate([b, np.full(4, SPEED)])
    return neighbours, desired, A_all, b_all


def per_call_us(function: Any, args: tuple[Any, ...], repeat: int) -> float:
    function(*args)
    started = time.perf_counter()
    for _ in range(repeat):
        function(*args)
    return 1e6 * (time.perf_counter() - started) / repeat


def daqp_solve(desired: np.ndarray, A: np.ndarray, b: np.ndarray) -> Any:
    import daqp

    rows = A[:-4]
    return daqp.solve(
        np.eye(2),
        -desired,
        rows,
        np.concatenate([[SPEED, SPEED], b[:-4]]),
        np.concatenate([[-SPEED, -SPEED], np.full(len(rows), -1e30)]),
    )


def solve_times(problems: int, repeat: int) -> list[dict[str, Any]]:
    local = LocalFilter(FilterParams(DS, GAMMA, SPEED))
    rng = np.random.default_rng(0)
    table = []
    for k in range(11):
        figures: dict[str, list[float]] = {
            "compiled": [],
            "numpy": [],
            "daqp": [],
            "filter_call": [],
        }
        worst = 0.0
        for _ in range(problems):
            neighbours, desired, A, b = one_robot_problem(k, rng, local)
            if _kernels.AVAILABLE:
                figures["compiled"].append(
                    per_call_us(_kernels.project_single, (desired, A, b), repeat)
                )
            figures["numpy"].append(
                per_call_us(
                    project_onto_polygons,
                    (desired[None], A[None], b[None], None, False),
                    max(1, repeat // 10),
                )
            )
            figures["daqp"].append(per_call_us(daqp_solve, (desired, A, b), max(1, repeat // 5)))
            figures["filter_call"].append(
                per_call_us(local.filter, (np.zeros(2), desired, neighbours), max(1, repeat // 5))
            )
            exact = project_onto_polygons(desired[None], A[None], b[None], compiled=False)
            x = np.asarray(daqp_solve(desired, A, b)[0])
            worst = max(worst, float(np.abs(x - exact.solution[0]).max()))
        row: dict[str, Any] = {"k": k, "max_abs_difference_daqp_vs_exact_mps": worst}
        for name, values in figures.items():
            row[f"{name}_us_median"] = float(np.median(values)) if values else None
        table.append(row)
    return table


def permutation_task(count: int, spacing_m: float = 0.4, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Issue 13's task: the jittered grid of :func:`grid_swap`, each robot sent to the
    start of another (a random permutation, seed 0)."""
    starts, _ = grid_swap(count, spacing_m, seed)
    rng = np.random.default_rng(seed)
    rng.uniform(-0.02, 0.02, size=starts.shape)  # the jitter's draw, as grid_swap made it
    return starts, starts[rng.permutation(count)]


def task(name: str, count: int) -> tuple[np.ndarray, ...]:
    return permutation_task(count) if name == "permutation" else grid_swap(count)


def _pair_check(positions: np.ndarray) -> tuple[int, float]:
    """(pairs closer than Ds, smallest distance) of one state (pairs within 2 Ds)."""
    first, second = candidate_pairs(positions, 2 * DS)
    gaps = np.linalg.norm(positions[first] - positions[second], axis=1)
    if not len(gaps):
        return 0, float("inf")
    return int(np.count_nonzero(gaps < DS - 1e-9)), float(gaps.min())


def ours(
    count: int, steps: int, gamma: float, method: str, task_name: str, limit: str = "box"
) -> dict[str, Any]:
    """One of our filters on the task: ``half`` (LocalFilter.filter_batch, compiled) or
    ``adaptive`` (AdaptiveLocalFilter, compiled), with the right-hand deadlock rule."""
    starts, goals = task(task_name, count)
    config = SimConfig(gamma_per_s=gamma, speed_limit=limit, dt_s=DT)  # type: ignore[arg-type]
    ids = tuple(f"r{i}" for i in range(count))
    if method == "half":
        local = LocalFilter(FilterParams(DS, gamma, SPEED, speed_limit=limit))

        def step(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
            r = local.filter_batch(x, u)
            return r.velocities, r.active_rows, int(np.median(r.rows))

        reset: Any = None
    else:
        adaptive = make_adaptive_filter(config, ids)

        def step(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
            r = adaptive.filter_batch(x, u)
            return r.velocities, r.active_rows, int(np.median(r.rows))

        reset = adaptive.reset
    controller = PController(1.0, SPEED)
    resolver = DeadlockResolver(count, DT)
    positions = starts.copy()
    step(positions, np.zeros_like(positions))  # compile outside the timing
    if reset is not None:
        reset()
    times, rows = [], []
    below = 0
    smallest = float("inf")
    for _ in range(steps):
        desired = controller.command_batch(positions, goals)
        desired, _ = resolver.adjust(positions, goals, desired)
        started = time.perf_counter()
        velocities, active, row_median = step(positions, desired)
        times.append(time.perf_counter() - started)
        resolver.observe(active)
        rows.append(row_median)
        positions = positions + DT * velocities
        close, least = _pair_check(positions)
        below += close
        smallest = min(smallest, least)
    start_gap = np.linalg.norm(goals - starts, axis=1)
    progress = start_gap - np.linalg.norm(goals - positions, axis=1)
    return {
        "method": method,
        "speed_limit": limit,
        "gamma_per_s": gamma,
        "ms_median": 1e3 * float(np.median(times)),
        "ms_min": 1e3 * float(np.min(times)),
        "ms_p90": 1e3 * float(np.percentile(times, 90)),
        "rows_per_robot_median": float(np.median(rows)),
        "mean_progress_m": float(progress.mean()),
        "pair_steps_below_ds": below,
        "min_distance_m": smallest,
        "search_radius_m": search_radius_m(config.filter_params(), float("inf")),
    }


def orca(count: int, steps: int, neighbour_distance_m: float, task_name: str) -> dict[str, Any]:
    """ORCA (RVO2) on the same task; exits with an error if pyrvo is not installed."""
    try:
        import pyrvo
    except ImportError:
        raise SystemExit(
            "benchmarks.local: the ORCA baseline needs pyrvo, which is not installed: "
            "`pip install --no-deps pyrvo` (the comparison is not run without it)"
        ) from None
    starts, goals = task(task_name, count)
    # time step, neighbour distance, max neighbours, time horizons, radius, max speed
    sim = pyrvo.RVOSimulator(DT, neighbour_distance_m, 10, 2.0, 2.0, DS / 2.0, SPEED)
    for p in starts:
        sim.add_agent((float(p[0]), float(p[1])))
    controller = PController(1.0, SPEED)
    times = []
    below = 0
    smallest = float("inf")
    positions = starts.copy()
    for _ in range(steps):
        positions = np.array(
            [(q.x, q.y) for q in (sim.get_agent_position(i) for i in range(count))]
        )
        desired = controller.command_batch(positions, goals)
        for i in range(count):
            sim.set_agent_pref_velocity(i, (float(desired[i, 0]), float(desired[i, 1])))
        started = time.perf_counter()
        sim.do_step()
        times.append(time.perf_counter() - started)
        close, least = _pair_check(positions)
        below += close
        smallest = min(smallest, least)
    positions = np.array([(q.x, q.y) for q in (sim.get_agent_position(i) for i in range(count))])
    progress = np.linalg.norm(goals - starts, axis=1) - np.linalg.norm(goals - positions, axis=1)
    return {
        "method": "orca",
        "speed_limit": "disc (ORCA's own)",
        "ms_median": 1e3 * float(np.median(times)),
        "ms_min": 1e3 * float(np.min(times)),
        "ms_p90": 1e3 * float(np.percentile(times, 90)),
        "neighbour_distance_m": neighbour_distance_m,
        "max_neighbours": 10,
        "mean_progress_m": float(progress.mean()),
        "pair_steps_below_ds": below,
        "min_distance_m": smallest,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--problems", type=int, default=30, help="random problems per k")
    parser.add_argument("--repeat", type=int, default=2000, help="calls per problem")
    parser.add_argument("--task", choices=("permutation", "mirror"), default="permutation")
    parser.add_argument("--skip-solve", action="store_true", help="only the 1,000-robot part")
    args = parser.parse_args()
    if not _kernels.AVAILABLE:
        print("numba is not installed: only the numpy path is timed")
    table = [] if args.skip_solve else solve_times(args.problems, args.repeat)
    theirs = orca(args.agents, args.steps, 1.0, args.task)  # first: fails loudly
    mine_all = [
        ours(args.agents, args.steps, gamma, method, args.task, limit)
        for gamma in GAMMAS
        for method, limit in (("half", "box"), ("adaptive", "box"), ("adaptive", "disc"))
    ]
    print(f"load average: {machine()['load_average_1_5_15']} (shared machine)")
    if table:
        print("per-agent solve (us, median per call), k neighbour rows + 4 box rows")
        print(f"{'k':>3} {'compiled':>9} {'numpy':>8} {'daqp':>7} {'filter()':>9}")
        for row in table:
            compiled = row["compiled_us_median"]
            print(
                f"{row['k']:>3} {compiled if compiled is not None else float('nan'):>9.2f} "
                f"{row['numpy_us_median']:>8.1f} {row['daqp_us_median']:>7.1f} "
                f"{row['filter_call_us_median']:>9.1f}"
            )
    print(
        f"{args.agents} robots, {args.task} task, {args.steps} steps: mean progress, "
        "filter ms/step (median), pair-steps below Ds"
    )
    print(
        f"  ORCA (RVO2, disc)           {theirs['mean_progress_m']:.3f} m  "
        f"{theirs['ms_median']:.3f} ms (min {theirs['ms_min']:.3f})  "
        f"{theirs['pair_steps_below_ds']}"
    )
    for mine in mine_all:
        half = next(
            m for m in mine_all if m["method"] == "half" and m["gamma_per_s"] == mine["gamma_per_s"]
        )
        print(
            f"  {mine['method']:<8} {mine['speed_limit']:<4} gamma {mine['gamma_per_s']:g}  "
            f"{mine['mean_progress_m']:.3f} m  {mine['ms_median']:.3f} ms (min "
            f"{mine['ms_min']:.3f}; {mine['ms_median'] / half['ms_median']:.2f}x half's median, "
            f"{mine['ms_min'] / half['ms_min']:.2f}x its min; ORCA / this "
            f"{theirs['ms_median'] / mine['ms_median']:.2f}x)  {mine['pair_steps_below_ds']}"
        )
    path = write(
        "local",
        {
            "per_agent_solve": table,
            "agents": args.agents,
            "steps": args.steps,
            "task": args.task,
            "ours": mine_all,
            "orca": theirs,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
