"""Running the comparison suite: in-process runs, multi-process runs, the output files.

:func:`run_suite` simulates every :class:`~.suite.RunSpec` (in-process with
:func:`cbfswarm.sim.runner.simulate`, or ``local-mp`` through ``cbfswarm launch`` in a
child process), analyses it (:mod:`.analysis`), cross-references the runs of one case,
and writes ``compare.json``, ``compare.csv``, the figures (:mod:`.figures`) and
``report.md`` (:mod:`.report`).
"""

from __future__ import annotations

import csv
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from cbfswarm.cbf import no_bind_radius_m, safe_sensing_radius_m
from cbfswarm.errors import CbfSwarmError
from cbfswarm.experiments.compare.analysis import (
    ROW_TOLERANCE,
    STALL_WINDOW_S,
    LocalAnalysis,
    RunOutcome,
    count_stalls,
    fit_power_laws,
)
from cbfswarm.experiments.compare.figures import write_figures
from cbfswarm.experiments.compare.report import report_markdown
from cbfswarm.experiments.compare.suite import GAP_TARGET_PAIRS, RunSpec, sorted_runs
from cbfswarm.sim.runner import SimConfig, simulate
from cbfswarm.sim.trajectory import Trajectory

__all__ = [
    "MP_TIMEOUT_S",
    "CompareError",
    "Progress",
    "StepBar",
    "machine_info",
    "run_suite",
]

Progress = Callable[[int], None]
StepBar = Callable[[str, int], tuple[Progress | None, Callable[[], None]]]

MP_TIMEOUT_S = 900.0


class CompareError(CbfSwarmError, RuntimeError):
    """A comparison run could not be carried out (e.g. ``cbfswarm launch`` failed)."""


_ANALYSIS_KEYS = tuple(LocalAnalysis(SimConfig(), 1).summary())


def _base_record(spec: RunSpec) -> dict[str, Any]:
    config = spec.config()
    params = config.filter_params()
    return {
        "run_id": spec.run_id,
        "case": spec.case,
        "variant": spec.variant,
        "scenario": spec.scenario,
        "agents": spec.agents,
        "filter": spec.filter,
        "responsibility": spec.responsibility if spec.is_local else None,
        "speed_limit": spec.speed_limit,
        "gamma_per_s": spec.gamma_per_s,
        "dynamics": spec.dynamics,
        "seed": spec.seed,
        "radius_m": spec.radius_m if spec.scenario == "circle" else None,
        "sensing_radius_m": config.effective_sensing_radius_m() if spec.is_local else None,
        "no_bind_radius_m": no_bind_radius_m(params),
        "safe_sensing_radius_m": safe_sensing_radius_m(params, config.dt_s),
        "max_steps": spec.max_steps,
        "dt_s": config.dt_s,
    }


_METRIC_KEYS = (
    "steps",
    "collision_steps",
    "collision_pairs",
    "min_pair_distance_m",
    "reached_all",
    "reach_time_s",
    "lone_reach_time_s",
    "reach_time_ratio",
    "agents_at_goal",
    "mean_deviation_mps",
    "max_deviation_mps",
    "intervention_fraction",
    "solve_time_median_s",
    "solve_time_p99_s",
    "infeasible_count",
    "solver_failed_count",
    "deadlock_events",
    "perturbed_fraction",
)


def _metrics_record(
    metrics: dict[str, Any], spec: RunSpec, trajectory: Trajectory
) -> dict[str, Any]:
    record = {key: metrics.get(key) for key in _METRIC_KEYS}
    not_at_goal, stalled = count_stalls(trajectory, spec.config())
    record["robots_not_at_goal"] = not_at_goal
    record["stalled_robots"] = stalled
    record["fallback_count"] = int(metrics.get("infeasible_count") or 0) + int(
        metrics.get("solver_failed_count") or 0
    )
    record["solve_time_scope"] = {
        "none": None,
        "central": "swarm",
        "local": "swarm",
        "local-mp": "robot",
    }[spec.filter]
    if spec.filter == "none":
        record["solve_time_median_s"] = record["solve_time_p99_s"] = None
    return record


def _run_inprocess(spec: RunSpec, step_bar: StepBar | None) -> RunOutcome:
    scenario = spec.build()
    config = spec.config()
    analysis = LocalAnalysis(config, spec.effective_gap_every()) if spec.is_local else None
    update, close = step_bar(spec.run_id, spec.max_steps) if step_bar else (None, lambda: None)
    started = time.perf_counter()
    try:
        result = simulate(
            scenario,
            config,
            progress=update,
            observer=analysis.observe if analysis is not None else None,
        )
    finally:
        close()
    wall = time.perf_counter() - started
    record = _base_record(spec)
    record.update(_metrics_record(result.metrics.to_dict(), spec, result.trajectory))
    record["wall_time_s"] = wall
    record.update(dict.fromkeys(_ANALYSIS_KEYS))
    if analysis is not None:
        analysis.raise_if_violated(spec.run_id)
        record.update(analysis.summary())
    return RunOutcome(record, result.trajectory, analysis)


def _launch_argv(spec: RunSpec, out: Path) -> list[str]:
    argv = [
        sys.executable,
        "-m",
        "cbfswarm",
        "launch",
        "--clock",
        "lockstep",
        "--no-plots",
        "--quiet",
        "--out",
        str(out),
        "--timeout",
        str(MP_TIMEOUT_S),
        "--scenario",
        spec.scenario,
        "--agents",
        str(spec.agents),
        "--seed",
        str(spec.seed),
        "--radius",
        str(spec.radius_m),
        "--filter",
        "local",
        "--gamma",
        repr(spec.gamma_per_s),
        "--dynamics",
        spec.dynamics,
        "--max-steps",
        str(spec.max_steps),
        "--responsibility",
        spec.responsibility,
        "--speed-limit",
        spec.speed_limit,
    ]
    if spec.sensing_radius_m is not None:
        argv += ["--sensing-radius", repr(spec.sensing_radius_m)]
    return argv


def _run_multiprocess(spec: RunSpec, out_dir: Path) -> RunOutcome:
    spec.build()  # same validation as in-process
    out = out_dir / "multiprocess" / spec.case
    out.mkdir(parents=True, exist_ok=True)
    argv = _launch_argv(spec, out)
    started = time.perf_counter()
    done = subprocess.run(
        argv, capture_output=True, text=True, timeout=MP_TIMEOUT_S + 60.0, check=False
    )
    wall = time.perf_counter() - started
    metrics_path = out / "metrics.json"
    if done.returncode != 0 or not metrics_path.exists():
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
        raise CompareError(
            f"{spec.run_id}: `cbfswarm launch` exited with status {done.returncode} "
            f"(logs in {out / 'logs'}):\n{tail}"
        )
    metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
    trajectory = Trajectory.load(out / "trajectory.npz")
    config = spec.config()
    analysis = LocalAnalysis(config, spec.effective_gap_every())
    for step in range(trajectory.steps):
        analysis.observe(
            step, trajectory.positions[step], trajectory.desired[step], trajectory.safe[step]
        )
    analysis.raise_if_violated(spec.run_id)
    record = _base_record(spec)
    record.update(_metrics_record(metrics, spec, trajectory))
    record["wall_time_s"] = wall
    record.update(analysis.summary())
    simulator = metrics.get("simulator", {})
    record["mp_tick_rate_hz"] = simulator.get("tick_rate_hz")
    record["mp_agent_max_rss_mib"] = metrics.get("agent_max_rss_mib")
    record["mp_output_dir"] = str(out)
    return RunOutcome(record, trajectory, analysis)


def run_suite(
    runs: Sequence[RunSpec],
    out_dir: str | Path,
    progress: Progress | None = None,
    *,
    step_bar: StepBar | None = None,
    command: str | None = None,
) -> list[dict[str, Any]]:
    """Run every spec, then write ``compare.json``, ``compare.csv``, ``report.md`` and
    the figures into ``out_dir``.

    Args:
        runs: The suite (e.g. :func:`default_suite`).
        out_dir: Output directory (created; multi-process runs keep their own outputs
            and logs in ``multiprocess/<case>/``).
        progress: Called with the number of finished runs after each run.
        step_bar: ``step_bar(label, total_steps) -> (update, close)`` for a per-run bar
            (e.g. :func:`cbfswarm.experiments.reporting.progress_bar`).
        command: Command line to print in the report.

    Returns:
        One flat dictionary of metrics per run, in the order of ``runs``.

    Raises:
        LocalFeasibilityError: a local solution violated a centralized row it must hold.
        CompareError: a multi-process run failed.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = list(runs)
    sorted_runs(runs)  # unique ids
    started = time.perf_counter()
    outcomes: list[RunOutcome] = []
    for index, spec in enumerate(runs):
        if spec.filter == "local-mp":
            outcomes.append(_run_multiprocess(spec, out))
        else:
            outcomes.append(_run_inprocess(spec, step_bar))
        if progress is not None:
            progress(index + 1)
    wall = time.perf_counter() - started
    _cross_reference(runs, outcomes)
    records = [o.record for o in outcomes]
    fits = fit_power_laws(records)
    meta = {
        "command": command,
        "created": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "wall_time_s": wall,
        "machine": machine_info(),
        "settings": {
            "row_tolerance": ROW_TOLERANCE,
            "gap_target_pairs": GAP_TARGET_PAIRS,
            "stall_window_s": STALL_WINDOW_S,
            "solve_time_fit": "median filter time per step vs N, circle runs, "
            "least squares on log t = log a + b log N",
        },
    }
    document = {
        **meta,
        "suite": [{"run_id": s.run_id, **asdict(s)} for s in runs],
        "fits": fits,
        "runs": records,
    }
    (out / "compare.json").write_text(
        json.dumps(_json_safe(document), indent=2) + "\n", encoding="utf-8"
    )
    _write_csv(records, out / "compare.csv")
    figures = write_figures(runs, outcomes, fits, out)
    (out / "report.md").write_text(
        report_markdown(runs, records, fits, figures, meta), encoding="utf-8"
    )
    return records


def _cross_reference(runs: list[RunSpec], outcomes: list[RunOutcome]) -> None:
    """Makespan ratio against the central run of the same case; multi-process runs
    against the in-process local run of the same case."""
    by_key = {(s.case, s.variant): o for s, o in zip(runs, outcomes, strict=True)}
    for spec, outcome in zip(runs, outcomes, strict=True):
        record = outcome.record
        central = by_key.get((spec.case, "central"))
        ratio = None
        if spec.is_local and central is not None:
            mine, theirs = record["reach_time_s"], central.record["reach_time_s"]
            if mine is not None and theirs:
                ratio = mine / theirs
        record["makespan_ratio_vs_central"] = ratio
        if spec.filter == "local-mp":
            twin_key = spec.variant.replace("local-mp", "local", 1)
            twin = by_key.get((spec.case, twin_key))
            diff = None
            if twin is not None:
                a, b = outcome.trajectory.positions, twin.trajectory.positions
                length = min(len(a), len(b))
                diff = float(np.abs(a[:length] - b[:length]).max())
                record["mp_steps_vs_inprocess"] = [len(a) - 1, len(b) - 1]
            record["mp_vs_inprocess_max_position_diff_m"] = diff


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _write_csv(records: list[dict[str, Any]], path: Path) -> None:
    columns: list[str] = []
    for record in records:
        columns += [k for k in record if k not in columns]
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for record in records:
            writer.writerow(
                {
                    k: ("" if v is None else json.dumps(v) if isinstance(v, list) else v)
                    for k, v in _json_safe(record).items()
                }
            )


def machine_info() -> dict[str, Any]:
    """Where the suite ran: platform, CPUs, Python and library versions."""
    import proxsuite

    cpu_model = platform.processor() or None
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            for line in info:
                if line.startswith("model name"):
                    cpu_model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    usable: int | None
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    try:
        import matplotlib

        mpl_version: str | None = matplotlib.__version__
    except ImportError:
        mpl_version = None
    from cbfswarm import __version__

    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": cpu_model,
        "cpu_count": os.cpu_count(),
        "cpu_usable": usable,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "proxsuite": getattr(proxsuite, "__version__", None),
        "matplotlib": mpl_version,
        "cbfswarm": __version__,
    }
