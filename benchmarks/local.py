"""Target 2: the decentralized filter's solve per agent, and a 1,000-robot step vs ORCA.

Part 1, per-agent solve with k = 0..10 neighbour rows (plus the 4 box rows): a robot
among k neighbours at 0.2-0.45 m whose rows all survive pruning, desired velocity
toward them. Timed per call from Python: the compiled exact solver
(``_kernels.project_single``, what ``LocalFilter.filter`` calls), the numpy exact solver
(the path before numba), daqp on the same 2-variable QP (the issue's reference, about
15 us), and the whole ``LocalFilter.filter`` call (argument checks and row building
included).

Part 2, a whole in-process step for 1,000 robots: a "grid swap" (robots on a jittered
square grid 0.4 m apart, each sent to its mirror image through the centre, so the
whole crowd crosses itself), run for ``--steps`` steps by ``LocalFilter.filter_batch``
(neighbour search included) and, from the same start, by ORCA (C++ RVO2 through the
``pyrvo`` wheel: ``pip install --no-deps pyrvo``). Only ORCA's ``do_step`` is timed
(its preferred velocities are set from Python beforehand, untimed), which favours ORCA.

    python -m benchmarks.local [--agents 1000] [--steps 300]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from benchmarks._common import machine, write
from cbfswarm.agent import _kernels
from cbfswarm.agent.controller import PController
from cbfswarm.agent.local_cbf import _BOX_NORMALS, LocalFilter, _search_radius
from cbfswarm.agent.qp2d import project_onto_polygons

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
        A, b, _ = local.rows(np.zeros(2), neighbours, np.full(k, 0.5))
        if spaced and len(b) == k:
            break
    heading = rng.uniform(0.0, 2.0 * np.pi)
    desired = SPEED * np.array([np.cos(heading), np.sin(heading)])
    A_all = np.ascontiguousarray(np.concatenate([A, _BOX_NORMALS]))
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
    local = LocalFilter(DS, GAMMA, SPEED)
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


def ours(count: int, steps: int, gamma: float) -> dict[str, Any]:
    starts, goals = grid_swap(count)
    local = LocalFilter(DS, gamma, SPEED)
    controller = PController(1.0, SPEED)
    positions = starts.copy()
    local.filter_batch(positions, np.zeros_like(positions))  # compile outside the timing
    times, rows = [], []
    for _ in range(steps):
        desired = controller.command_batch(positions, goals)
        started = time.perf_counter()
        result = local.filter_batch(positions, desired)
        times.append(time.perf_counter() - started)
        rows.append(result.rows)
        positions = positions + DT * result.velocities
    rows_a = np.concatenate(rows)
    return {
        "ms_median": 1e3 * float(np.median(times)),
        "ms_p90": 1e3 * float(np.percentile(times, 90)),
        "rows_per_robot_median": float(np.median(rows_a)),
        "rows_per_robot_max": int(rows_a.max()),
        "search_radius_m": _search_radius(local.params, local.sensing_radius_m),
        "gamma_per_s": gamma,
    }


def orca(count: int, steps: int, neighbour_distance_m: float) -> dict[str, Any] | None:
    try:
        import pyrvo
    except ImportError:
        print("pyrvo is not installed: `pip install --no-deps pyrvo` to run the ORCA baseline")
        return None
    starts, goals = grid_swap(count)
    # time step, neighbour distance, max neighbours, time horizons, radius, max speed
    sim = pyrvo.RVOSimulator(DT, neighbour_distance_m, 10, 2.0, 2.0, DS / 2.0, SPEED)
    for p in starts:
        sim.add_agent((float(p[0]), float(p[1])))
    controller = PController(1.0, SPEED)
    times = []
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
    return {
        "ms_median": 1e3 * float(np.median(times)),
        "ms_p90": 1e3 * float(np.percentile(times, 90)),
        "neighbour_distance_m": neighbour_distance_m,
        "max_neighbours": 10,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--problems", type=int, default=30, help="random problems per k")
    parser.add_argument("--repeat", type=int, default=2000, help="calls per problem")
    args = parser.parse_args()
    if not _kernels.AVAILABLE:
        print("numba is not installed: only the numpy path is timed")
    table = solve_times(args.problems, args.repeat)
    mine_all = [ours(args.agents, args.steps, gamma) for gamma in GAMMAS]
    theirs = orca(args.agents, args.steps, 1.0)
    print(f"load average: {machine()['load_average_1_5_15']} (shared machine)")
    print("per-agent solve (us, median per call), k neighbour rows + 4 box rows")
    print(f"{'k':>3} {'compiled':>9} {'numpy':>8} {'daqp':>7} {'filter()':>9}")
    for row in table:
        compiled = row["compiled_us_median"]
        print(
            f"{row['k']:>3} {compiled if compiled is not None else float('nan'):>9.2f} "
            f"{row['numpy_us_median']:>8.1f} {row['daqp_us_median']:>7.1f} "
            f"{row['filter_call_us_median']:>9.1f}"
        )
    ratios = []
    for mine in mine_all:
        print(
            f"{args.agents} robots, grid swap, {args.steps} steps, gamma {mine['gamma_per_s']:g}: "
            f"filter_batch {mine['ms_median']:.3f} ms/step (rows per robot median "
            f"{mine['rows_per_robot_median']:.0f}, max {mine['rows_per_robot_max']}, search "
            f"radius {mine['search_radius_m']:.2f} m)"
        )
        if theirs is not None:
            ratios.append(theirs["ms_median"] / mine["ms_median"])
            print(f"    ORCA / ours: {ratios[-1]:.2f}x")
    if theirs is not None:
        print(f"ORCA (RVO2 C++) do_step {theirs['ms_median']:.3f} ms/step")
    path = write(
        "local",
        {
            "per_agent_solve": table,
            "agents": args.agents,
            "steps": args.steps,
            "ours_filter_batch": mine_all,
            "orca": theirs,
            "orca_over_ours": ratios,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
