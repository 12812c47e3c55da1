"""The figures of the comparison report (matplotlib, Agg canvas, no pyplot).

:func:`write_figures` draws, into ``figures/`` of the output directory, the smallest
pair distance, the trajectories and the optimality gap of one featured circle case, and
the makespan and solve time against N. Without matplotlib and pillow it draws nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cbfswarm.experiments.compare.analysis import LocalAnalysis, RunOutcome, scaling_runs
from cbfswarm.experiments.compare.suite import RunSpec
from cbfswarm.sim.plots import new_figure
from cbfswarm.sim.trajectory import Trajectory

__all__ = ["write_figures"]


_COLOURS = {"none": "0.55", "central": "tab:blue", "local": "tab:orange", "local-mp": "tab:green"}


def _featured(
    runs: list[RunSpec], outcomes: list[RunOutcome]
) -> tuple[str, dict[str, RunOutcome]] | None:
    """The circle case shown in the time plots: reference settings, both filters, the
    largest N up to 32."""
    by_case: dict[str, dict[str, RunOutcome]] = {}
    for spec, outcome in zip(runs, outcomes, strict=True):
        by_case.setdefault(spec.case, {})[spec.variant] = outcome
    candidates = [
        (s.agents, s.gamma_per_s == 1.0, -s.seed, s.case)
        for s in runs
        if s.scenario == "circle"
        and s.dynamics == "single"
        and s.agents <= 32
        and {"central", "local"} <= set(by_case[s.case])
    ]
    if not candidates:
        return None
    case = max(candidates, key=lambda c: (c[1], c[0], c[2]))[3]
    return case, by_case[case]


def _label(variant: str) -> str:
    """Legend text of a filter variant (``local-R0.5`` -> ``local filter, R = 0.5 m``)."""
    kind, _, radius = variant.partition("-R")
    return f"{kind} filter" + (f", sensing radius {radius} m" if radius else "")


def write_figures(
    runs: list[RunSpec], outcomes: list[RunOutcome], fits: dict[str, Any], out: Path
) -> dict[str, str]:
    """Every figure of the report; returns {name: path relative to out}."""
    try:
        import matplotlib  # noqa: F401
        import PIL  # noqa: F401
    except ImportError:
        return {}
    from cbfswarm.sim import plots

    folder = out / "figures"
    folder.mkdir(exist_ok=True)
    written: dict[str, str] = {}
    records = [o.record for o in outcomes]
    featured = _featured(runs, outcomes)
    if featured is not None:
        case, variants = featured
        series = [
            (_label(name), variants[name].trajectory)
            for name in sorted(variants, key=lambda v: (v != "central", v))
            if name not in ("none", "local-mp")
        ]
        _plot_min_distance(series, folder / "min_distance.png")
        written["min_distance"] = "figures/min_distance.png"
        # Same instants in both figures (within the shorter run), each ending at its end.
        shorter = min(variants[n].trajectory.times_s[-1] for n in ("central", "local"))
        for name in ("central", "local"):
            trajectory = variants[name].trajectory
            path = folder / f"trajectories_{name}.png"
            instants = [0.0, shorter / 3.0, 2.0 * shorter / 3.0, float(trajectory.times_s[-1])]
            plots.plot_trajectories(trajectory, path, instants)
            written[f"trajectories_{name}"] = f"figures/{path.name}"
        analysis = variants["local"].analysis
        if analysis is not None and analysis.gap_steps:
            _plot_gap(analysis, case, folder / "optimality_gap.png")
            written["optimality_gap"] = "figures/optimality_gap.png"
        written["featured_case"] = case
    if scaling_runs(records, "central") or scaling_runs(records, "local"):
        _plot_makespan(records, folder / "makespan_vs_n.png")
        written["makespan_vs_n"] = "figures/makespan_vs_n.png"
        _plot_solve_time(records, fits, folder / "solve_time_vs_n.png")
        written["solve_time_vs_n"] = "figures/solve_time_vs_n.png"
    return written


def _plot_min_distance(series: list[tuple[str, Trajectory]], path: Path) -> None:
    """Smallest pair distance over time, y axis zoomed on the band near Ds (the helper
    in sim/plots.py starts at 0, which flattens curves that all hug Ds)."""
    figure = new_figure(7.5, 4.4)
    axes = figure.add_subplot()
    ds = series[0][1].safety_distance_m
    low, high = ds, ds
    styles = ["-", "-", "--", ":"]
    for index, (label, trajectory) in enumerate(series):
        distance = trajectory.min_pair_distance_per_step()
        kind = label.split(" ")[0]
        low = min(low, float(distance.min()))
        high = max(high, float(np.percentile(distance, 99)))
        done = float(trajectory.times_s[-1])
        axes.plot(
            trajectory.times_s,
            distance,
            styles[index % len(styles)],
            color=_COLOURS.get(kind) if index < 2 else "tab:green",
            linewidth=1.2,
            label=f"{label}: min {distance.min():.4f} m, run ends at {done:.0f} s",
        )
    axes.axhline(ds, color="tab:red", linestyle="--", linewidth=1.0, label=f"Ds = {ds:g} m")
    high = min(high, 4.0 * ds)
    span = max(high - low, 0.01)
    axes.set_ylim(low - 0.08 * span, high + 0.15 * span)
    axes.set_xlabel("time (s)")
    axes.set_ylabel("min pair distance (m)")
    axes.set_title(
        "Smallest centre-to-centre distance between any two robots (below the red line: "
        "closer than Ds)",
        fontsize=10,
    )
    axes.grid(True, linewidth=0.4, alpha=0.5)
    figure.legend(loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    figure.savefig(path, dpi=110)


def _plot_gap(analysis: LocalAnalysis, case: str, path: Path) -> None:
    figure = new_figure(7.0, 3.6)
    axes = figure.add_subplot()
    t = np.array(analysis.gap_steps) * analysis.config.dt_s
    axes.plot(
        t, analysis.cost_local, color=_COLOURS["local"], linewidth=1.2, label="local solution"
    )
    axes.plot(
        t, analysis.cost_central, color=_COLOURS["central"], linewidth=1.2, label="central optimum"
    )
    axes.set_xlabel("time (s)")
    axes.set_ylabel("Σ_i ||u_i - û_i||²  (m²/s²)")
    every = f", sampled every {analysis.gap_every} steps" if analysis.gap_every > 1 else ""
    axes.set_title(
        f"Deviation cost, local solution vs central optimum in the same states\n{case}{every}",
        fontsize=10,
    )
    axes.grid(True, linewidth=0.4, alpha=0.5)
    axes.legend(fontsize=8)
    figure.savefig(path, dpi=110)


def _plot_makespan(records: list[dict[str, Any]], path: Path) -> None:
    figure = new_figure(6.5, 4.0)
    axes = figure.add_subplot()
    lone: dict[int, float] = {}
    unfinished = False
    for kind in ("central", "local"):
        runs = sorted(scaling_runs(records, kind), key=lambda r: (r["agents"], r["seed"]))
        if not runs:
            continue
        counts = sorted({r["agents"] for r in runs})
        done = [(r["agents"], r["reach_time_s"]) for r in runs if r["reach_time_s"] is not None]
        open_ = [(r["agents"], r["steps"] * r["dt_s"]) for r in runs if r["reach_time_s"] is None]
        for r in runs:
            if r["lone_reach_time_s"]:
                lone[r["agents"]] = r["lone_reach_time_s"]
        means = [
            np.mean([t for n, t in done if n == c]) for c in counts if any(n == c for n, _ in done)
        ]
        axes.plot(
            [c for c in counts if any(n == c for n, _ in done)],
            means,
            "-",
            color=_COLOURS[kind],
            linewidth=1.0,
            alpha=0.7,
        )
        if done:
            axes.plot(*zip(*done, strict=True), "o", color=_COLOURS[kind], label=f"{kind} filter")
        if open_:
            unfinished = True
            axes.plot(
                *zip(*open_, strict=True),
                "o",
                markerfacecolor="none",
                color=_COLOURS[kind],
                markersize=9,
                label=f"{kind}: not all at goal by the step limit (end of run)",
            )
    if lone:
        counts = sorted(lone)
        axes.plot(
            counts, [lone[c] for c in counts], "--", color="0.4", label="lone robot (no others)"
        )
    axes.set_xscale("log", base=2)
    axes.set_xticks(sorted({r["agents"] for r in records if r["scenario"] == "circle"}))
    axes.get_xaxis().set_major_formatter("{x:g}")
    axes.set_xlabel("robots N (circle swap)")
    axes.set_ylabel("makespan: time until all at goal (s)")
    note = "; hollow: run ended first" if unfinished else ""
    axes.set_title(f"Makespan vs N (line: mean over seeds{note})", fontsize=10)
    axes.grid(True, linewidth=0.4, alpha=0.5)
    axes.legend(fontsize=8)
    figure.savefig(path, dpi=110)


def _plot_solve_time(records: list[dict[str, Any]], fits: dict[str, Any], path: Path) -> None:
    figure = new_figure(6.5, 4.2)
    axes = figure.add_subplot()
    for kind in ("central", "local"):
        runs = [r for r in scaling_runs(records, kind) if r["solve_time_median_s"]]
        if not runs:
            continue
        n = np.array([r["agents"] for r in runs], dtype=float)
        median = np.array([r["solve_time_median_s"] for r in runs]) * 1e3
        p99 = np.array([r["solve_time_p99_s"] for r in runs]) * 1e3
        axes.errorbar(
            n,
            median,
            yerr=[np.zeros_like(median), p99 - median],
            fmt="o",
            color=_COLOURS[kind],
            capsize=3,
            label=f"{kind}: median per step (bar to p99)",
        )
        fit = fits.get(kind)
        if fit:
            grid = np.geomspace(n.min(), n.max(), 50)
            axes.plot(
                grid,
                1e3 * fit["a_s"] * grid ** fit["b"],
                "--",
                color=_COLOURS[kind],
                label=f"{kind} fit: t ≈ {1e3 * fit['a_s']:.3g} ms · N^{fit['b']:.2f}",
            )
    mp = [r for r in records if r["filter"] == "local-mp" and r["solve_time_median_s"]]
    if mp:
        axes.plot(
            [r["agents"] for r in mp],
            [1e3 * r["solve_time_median_s"] for r in mp],
            "s",
            color=_COLOURS["local-mp"],
            label="local, one robot's QP (multi-process agents)",
        )
    axes.set_xscale("log", base=2)
    axes.set_yscale("log")
    axes.set_xticks(sorted({r["agents"] for r in records if r["scenario"] == "circle"}))
    axes.get_xaxis().set_major_formatter("{x:g}")
    axes.set_xlabel("robots N (circle swap)")
    axes.set_ylabel("filter time per control step (ms)")
    axes.set_title("Solve time for the whole swarm's step vs N (log-log)", fontsize=10)
    axes.grid(True, which="both", linewidth=0.4, alpha=0.4)
    axes.legend(fontsize=8)
    figure.savefig(path, dpi=110)
