"""Issue 22: does realtime finish like lockstep? The same cases as multi-process launches.

Cases: the 16-robot grid permutation (pitch 1.5 Ds, goals a random permutation of the
starts) and the single-integrator cases of ``cbfswarm suite --mix hard`` with N <= 16
(``--count`` of them drawn from ``--seed``). Each case runs as ``cbfswarm launch`` with
the same starts, goals, gamma and dt under:

- ``lockstep``: ``--clock lockstep`` (adaptive responsibility, the ADMM exchange);
- ``realtime``: ``--clock realtime``, ``--responsibility auto`` (agreed splits);
- ``realtime-half``: realtime with half shares (the seed's split, before issue 22);
- ``realtime-lossy``: realtime auto with 100 ms delay and 20 % loss on every link.

Reported per condition: finished runs, median makespan (simulated seconds to all at
goal) and its ratio to lockstep's on the cases both finished, the closest pair and steps
below Ds - 0.1 mm.

    python -m benchmarks.realtime_liveness [--count 6] [--seed 0] [--conditions ...]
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
from cbfswarm.experiments.suite_cases import SuiteCase, draw_hard_case
from cbfswarm.sim.trajectory import Trajectory

DS = 0.17
CONDITIONS: dict[str, list[str]] = {
    "lockstep": ["--clock", "lockstep"],
    "realtime": ["--clock", "realtime"],
    "realtime-half": ["--clock", "realtime", "--responsibility", "half"],
    "realtime-lossy": [
        "--clock",
        "realtime",
        "--drop",
        "0.2",
        "--delay-ms",
        "100",
        "--fault-seed",
        "1",
    ],
}


def scenario_file(case: SuiteCase, path: Path) -> Path:
    scenario = case.build()
    lines = [f'name = "{case.name}"', ""]
    for start, goal in zip(scenario.start_positions, scenario.goals, strict=True):
        lines += [
            "[[robot]]",
            f"start = [{float(start[0])!r}, {float(start[1])!r}]",
            f"goal = [{float(goal[0])!r}, {float(goal[1])!r}]",
            "",
        ]
    path.write_text("\n".join(lines))
    return path


def grid_case() -> SuiteCase:
    return SuiteCase("grid16-perm", "grid_perm", 16, seed=3, pitch_m=1.5 * DS, max_steps=6000)


def cases(count: int, seed: int) -> list[SuiteCase]:
    found = [grid_case()]
    index = 0
    while len(found) < count + 1 and index < 500:
        case = draw_hard_case(seed, index)
        index += 1
        if case.agents <= 16 and case.dynamics == "single":
            found.append(case)
    return found


def run(case: SuiteCase, condition: str, root: Path) -> dict[str, Any]:
    out = root / f"{case.name}-{condition}"
    flags = [*CONDITIONS[condition]]
    if case.gamma_per_s is not None:
        flags += ["--gamma", str(case.gamma_per_s)]
    if case.dt_s is not None:
        flags += ["--dt", str(case.dt_s)]
    argv = [
        sys.executable,
        "-m",
        "cbfswarm",
        "launch",
        "--scenario-file",
        str(scenario_file(case, root / f"{case.name}.toml")),
        "--max-steps",
        str(case.max_steps),
        "--timeout",
        "400",
        "--no-plots",
        "--quiet",
        "--out",
        str(out),
        *flags,
    ]
    started = time.time()
    done = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    try:
        metrics = json.loads((out / "metrics.json").read_text())
        gaps = Trajectory.load(out / "trajectory.npz").min_pair_distance_per_step()
    except (OSError, ValueError) as error:
        return {"error": f"{type(error).__name__}: {error}", "stderr": done.stderr[-500:]}
    return {
        "finished": bool(metrics["reached_all"]),
        "makespan_s": metrics["reach_time_s"],
        "min_distance_m": float(gaps.min()),
        "steps_below_ds": int(np.count_nonzero(gaps < DS - 1e-4)),
        "wall_s": time.time() - started,
        "stopped": metrics.get("stopped"),
    }


def summary(results: dict[str, dict[str, Any]], names: list[str]) -> dict[str, Any]:
    table: dict[str, Any] = {}
    lock = results.get("lockstep", {})
    for condition, by_case in results.items():
        done = [n for n in names if by_case.get(n, {}).get("finished")]
        both = [n for n in done if lock.get(n, {}).get("finished")]
        ratios = [by_case[n]["makespan_s"] / lock[n]["makespan_s"] for n in both]
        table[condition] = {
            "finished": f"{len(done)}/{len(names)}",
            "median_makespan_s": float(np.median([by_case[n]["makespan_s"] for n in done]))
            if done
            else None,
            "median_ratio_to_lockstep": float(np.median(ratios)) if ratios else None,
            "min_distance_m": min(
                (r.get("min_distance_m", np.inf) for r in by_case.values()), default=None
            ),
            "steps_below_ds": sum(r.get("steps_below_ds", 0) for r in by_case.values()),
        }
    return table


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=6, help="suite cases besides the grid")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--conditions", nargs="+", choices=list(CONDITIONS), default=None)
    args = parser.parse_args()
    chosen = args.conditions or list(CONDITIONS)
    picked = cases(args.count, args.seed)
    names = [c.name for c in picked]
    results: dict[str, dict[str, Any]] = {c: {} for c in chosen}
    with tempfile.TemporaryDirectory() as tmp:
        for case in picked:
            for condition in chosen:
                results[condition][case.name] = run(case, condition, Path(tmp))
                print(case.name, condition, json.dumps(results[condition][case.name]), flush=True)
    table = summary(results, names)
    for condition, row in table.items():
        print(condition, json.dumps(row))
    print(
        f"wrote {write('realtime_liveness', {'cases': names, 'runs': results, 'summary': table})}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
