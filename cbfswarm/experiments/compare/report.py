"""The text of the comparison: the run tables and ``report.md``.

:func:`format_table` (terminal) and :func:`markdown_table` give one line per run;
:func:`report_markdown` writes the report, whose findings (the ``*_text`` functions)
are sentences computed from the run records: feasibility for the central problem, far
rows, conservativeness and gamma, scaling, safety and liveness, multi-process runs.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from cbfswarm.experiments.compare.analysis import ROW_TOLERANCE, scaling_runs
from cbfswarm.experiments.compare.suite import RunSpec

__all__ = ["format_table", "markdown_table", "report_markdown"]


def _fmt(value: Any, digits: int = 3, scale: float = 1.0) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{scale * value:.{digits}f}"
    return str(value)


def _table_rows(records: list[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    header = [
        "case",
        "filter",
        "min d m",
        "coll st/pr",
        "reach x",
        "vs central",
        "dev mean/max",
        "interv %",
        "solve ms med/p99",
        "gap rel",
        "infeas/fallb",
        "short/stall",
        "rows checked / viol",
    ]
    rows = []
    for r in records:
        solve = (
            "-"
            if r["solve_time_median_s"] is None
            else f"{1e3 * r['solve_time_median_s']:.3f}/{1e3 * r['solve_time_p99_s']:.3f}"
        )
        if r["feas_steps"] is None:
            check = "-"
        else:
            check = f"{r['feas_rows_checked']} / {r['feas_violations']}"
            if r["far_rows"]:
                check += f" (far exc {r['far_rows_exceeded']})"
        rows.append(
            [
                r["case"],
                r["variant"],
                _fmt(r["min_pair_distance_m"], 3),
                f"{r['collision_steps']}/{r['collision_pairs']}",
                _fmt(r["reach_time_ratio"], 2) if r["reached_all"] else "not all",
                _fmt(r["makespan_ratio_vs_central"], 2),
                f"{r['mean_deviation_mps']:.3f}/{r['max_deviation_mps']:.3f}",
                _fmt(r["intervention_fraction"], 1, 100.0),
                solve,
                _fmt(r["gap_relative"], 3),
                f"{r['infeasible_count']}/{r['fallback_count']}",
                f"{r['robots_not_at_goal']}/{r['stalled_robots']}",
                check,
            ]
        )
    return header, rows


def format_table(records: list[dict[str, Any]]) -> str:
    """The terminal table: one line per run."""
    header, rows = _table_rows(records)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    previous = None
    for record, row in zip(records, rows, strict=True):
        if previous is not None and record["case"] != previous:
            lines.append("")
        previous = record["case"]
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    return "\n".join(lines)


def markdown_table(records: list[dict[str, Any]]) -> str:
    """The same table in Markdown."""
    header, rows = _table_rows(records)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else math.nan


def report_markdown(
    runs: list[RunSpec],
    records: list[dict[str, Any]],
    fits: dict[str, Any],
    figures: dict[str, str],
    meta: dict[str, Any],
) -> str:
    machine = meta["machine"]
    lines = [
        "# Centralized vs decentralized CBF filter",
        "",
        f"Generated {meta['created']} by `{meta['command'] or 'run_suite(...)'}`: "
        f"{len(records)} runs in {meta['wall_time_s']:.0f} s on {machine['cpu_model']} "
        f"({machine['cpu_usable']} usable CPUs), Python {machine['python']}, numpy "
        f"{machine['numpy']}, proxsuite {machine['proxsuite']}. Every number below is "
        "computed from `compare.json` in this folder; the metrics are defined in "
        "`docs/compare.md`.",
        "",
        "## Findings",
        "",
    ]
    lines += _feasibility_text(records)
    lines += _far_rows_text(records)
    lines += _responsibility_text(records)
    lines += _conservativeness_text(records)
    lines += _scaling_text(records, fits)
    lines += _safety_text(records)
    lines += _mp_text(records)
    if figures:
        lines += ["## Figures", ""]
        case = figures.get("featured_case")
        if "min_distance" in figures:
            lines += [
                f"Smallest pair distance over time, {case}, both filters (dashed: Ds):",
                "",
                f"![min distance]({figures['min_distance']})",
                "",
            ]
        if "optimality_gap" in figures:
            lines += [
                f"Cost Σ||u - û||² of the local solution and of the central optimum in the "
                f"same states, {case}:",
                "",
                f"![optimality gap]({figures['optimality_gap']})",
                "",
            ]
        if "makespan_vs_n" in figures:
            lines += ["![makespan vs N](" + figures["makespan_vs_n"] + ")", ""]
        if "solve_time_vs_n" in figures:
            lines += ["![solve time vs N](" + figures["solve_time_vs_n"] + ")", ""]
        for name in ("central", "local"):
            key = f"trajectories_{name}"
            if key in figures:
                lines += [
                    f"{name.capitalize()} filter, {case}:",
                    "",
                    f"![{key}]({figures[key]})",
                    "",
                ]
    else:
        lines += ["(Figures skipped: matplotlib and pillow are not installed.)", ""]
    lines += [
        "## All runs",
        "",
        "`reach x`: makespan over a lone robot's; `vs central`: makespan over the central "
        "run of the same case; `gap rel`: Σ(cost_local - cost_central) / Σ cost_central; "
        "`short/stall`: robots not at goal at the end / of those, stopped; `rows checked / "
        "viol`: centralized rows checked against the local solution / violations.",
        "",
        markdown_table(records),
        "",
    ]
    return "\n".join(lines)


def _local(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [
        r for r in records if r["filter"] in ("local", "local-mp") and r["feas_steps"] is not None
    ]


def _feasibility_text(records: list[dict[str, Any]]) -> list[str]:
    full = [r for r in _local(records) if r["sensing_radius_m"] >= r["no_bind_radius_m"]]
    if not full:
        return []
    steps = sum(r["feas_steps"] for r in full)
    rows = sum(r["feas_rows_checked"] for r in full)
    violations = sum(r["feas_violations"] + r["feas_box_violations"] for r in full)
    exempt = sum(r["feas_rows_exempt"] for r in full)
    text = (
        f"**The local solution is feasible for the central problem.** In {len(full)} local "
        f"runs with the sensing radius at the no-bind radius, {steps} steps were checked: "
        f"at every one, the local velocities of all robots were put into every centralized "
        f"pair row that can bind ({rows} row evaluations) and the box. Violations: "
        f"**{violations}** (tolerance {ROW_TOLERANCE:g} relative; the code raises "
        "`LocalFeasibilityError` otherwise). This is what the construction predicts: a pair "
        "within the radius is seen by both robots, each keeps its share of the bound (half, "
        "or its adaptive share), and the two shares add up to at most the full row; a pair "
        "beyond the no-bind radius has a row the box already implies. Every step of the "
        "decentralized filter therefore carries the centralized filter's guarantee (its "
        "velocities satisfy the same rows); what it gives up is optimality, measured next."
    )
    if exempt:
        text += (
            f" {exempt} row evaluations were not checked because a robot of the pair was "
            "already closer than Ds to some robot (possible only for unicycles without "
            "the executed-motion certificate), where its QP may be infeasible and it brakes."
        )
    return [text, ""]


def _far_rows_text(records: list[dict[str, Any]]) -> list[str]:
    small = [r for r in _local(records) if r["sensing_radius_m"] < r["no_bind_radius_m"]]
    if not small:
        return []
    parts = []
    for r in small:
        parts.append(
            f"{r['run_id']}: {r['far_rows_exceeded']} of {r['far_rows']} far-row evaluations "
            f"exceeded ({100 * r['far_exceeded_fraction']:.2f} %, in {r['far_steps_exceeded']} "
            f"of {r['feas_steps']} steps), by at most {r['far_max_excess_m2ps']:.4f} m²/s "
            f"(up to {100 * r['far_max_relative_excess']:.0f} % of the row's bound "
            f"gamma*kappa(h)); collisions {r['collision_steps']}, "
            f"min distance {r['min_pair_distance_m']:.4f} m"
        )
    twins = []
    for r in small:
        twin = next(
            (t for t in records if t["case"] == r["case"] and t["variant"] == "local"), None
        )
        if twin is not None and r["reach_time_ratio"] and twin["reach_time_ratio"]:
            twins.append(
                f"{r['case']} {r['reach_time_ratio']:.2f}x a lone robot against "
                f"{twin['reach_time_ratio']:.2f}x at the no-bind radius"
            )
    cheaper = [r for r in small if (r["gap_min_m2ps2"] or 0.0) < -1e-7]
    collisions = sum(r["collision_steps"] for r in small)
    radius = small[0]["sensing_radius_m"]
    safe = max(r["safe_sensing_radius_m"] for r in small)
    single = all(r["dynamics"] == "single" for r in small)
    verdict = (
        "No collision followed in any of them"
        if collisions == 0
        else f"{collisions} collision steps followed"
    )
    text = (
        f"**Sensing radius below the no-bind radius.** With R = {radius:g} m (no-bind radius "
        f"{small[0]['no_bind_radius_m']:.3f} m), rows of pairs farther apart than R are not "
        "in any robot's QP, so the local solution can exceed them: "
        + "; ".join(parts)
        + f". {verdict}: a far pair is more than R apart, and R is above the safe sensing "
        f"radius ({safe:.3f} m), so it cannot close to Ds before both robots see it and "
        "the half rows take over. Exceeding a far row only means the barrier of a distant "
        "pair decays faster than gamma allows, not that the pair gets unsafe"
        + ("." if single else " (single-integrator argument).")
    )
    if twins:
        text += " Makespan with the smaller radius: " + "; ".join(twins) + "."
    if cheaper:
        text += (
            f" In {len(cheaper)} of these runs the local cost even fell below the central "
            "optimum at some steps (most negative gap "
            f"{min(r['gap_min_m2ps2'] for r in cheaper):.4f} m²/s²), which only a point "
            "outside the central feasible set can do."
        )
    return [text, ""]


def _responsibility_text(records: list[dict[str, Any]]) -> list[str]:
    """Adaptive vs half-shared responsibility, side by side on the same cases."""
    by_case: dict[str, dict[str, dict[str, Any]]] = {}
    for r in records:
        by_case.setdefault(r["case"], {})[r["variant"]] = r
    rows = []
    summary: dict[str, dict[str, list[float]]] = {
        "local": {"gap": [], "ratio": []},
        "local-half": {"gap": [], "ratio": []},
    }
    finished = {"local": 0, "local-half": 0}
    for case, variants in by_case.items():
        central = variants.get("central")
        adaptive, half = variants.get("local"), variants.get("local-half")
        if central is None or adaptive is None or half is None:
            continue
        cells = [case, _steps(central)]
        for name, run in (("local", adaptive), ("local-half", half)):
            finished[name] += bool(run["reached_all"])
            gap, ratio = run["gap_relative"], run["makespan_ratio_vs_central"]
            if gap is not None:
                summary[name]["gap"].append(gap)
            summary[name]["ratio"].append(ratio if ratio else math.inf)
            cells += [
                _steps(run),
                "-" if ratio is None else f"{ratio:.2f}x",
                "-" if gap is None else f"{100 * gap:.0f} %",
            ]
        rows.append("| " + " | ".join(cells) + " |")
    if not rows:
        return []
    limit = records[0].get("speed_limit", "box")
    lines = [
        f"**Adaptive vs half-shared responsibility** (speed limit {limit} for every filter). "
        "Deviation cost above the central optimum on the same states (gap) and makespan "
        "over the central one, per case:",
        "",
        "| case | central steps | adaptive steps | adaptive / central | adaptive gap | half "
        "steps | half / central | half gap |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]
    for name, label in (("local", "adaptive"), ("local-half", "half-shared")):
        gaps, ratios = summary[name]["gap"], summary[name]["ratio"]
        lines.append(
            f"- {label}: finished {finished[name]} of {len(rows)}; median gap "
            f"{100 * _median(gaps):.1f} % (range {100 * min(gaps):.1f}-{100 * max(gaps):.1f} %); "
            f"makespan / central median {_median(ratios):.2f}x (max "
            f"{max(ratios):.2f}x; inf = not finished)."
            if gaps
            else f"- {label}: no gap computed."
        )
    return [*lines, ""]


def _steps(run: dict[str, Any]) -> str:
    return str(run["steps"]) if run["reached_all"] else f"not finished ({run['steps']})"


def _conservativeness_text(records: list[dict[str, Any]]) -> list[str]:
    local = [
        r
        for r in _local(records)
        if r["filter"] == "local" and "-R" not in r["variant"] and "-half" not in r["variant"]
    ]
    gaps = [r["gap_relative"] for r in local if r["gap_relative"] is not None]
    ratios = [r["makespan_ratio_vs_central"] for r in local if r["makespan_ratio_vs_central"]]
    if not local:
        return []
    sampled = sorted({r["gap_every"] for r in local})
    sub = [r for r in local if r["gap_every"] > 1]
    sampling = (
        "The central optimum was solved at every step"
        if not sub
        else "The central optimum was solved at every step up to 32 robots and every "
        + ", ".join(f"{r['gap_every']}th step for {r['run_id']}" for r in sub)
        + " (the central solve at large N is the expensive part)"
    )
    worst = max(local, key=lambda r: r["gap_relative"] or 0.0)
    unfinished = [r["run_id"] for r in local if not r["reached_all"]]
    lines = [
        "**How much more conservative the local filter (adaptive responsibility) is.** "
        "Optimality gap: over the "
        f"{len(local)} in-process local runs at the no-bind radius, the local solution's "
        "total deviation cost Σ_i ||u_i - û_i||² exceeds the central optimum for the same "
        f"states by a median {100 * _median(gaps):.1f} % (range "
        f"{100 * min(gaps):.1f} to {100 * max(gaps):.1f} %; largest in {worst['run_id']}, "
        f"mean absolute gap {worst['gap_mean_m2ps2']:.4f} m²/s², max "
        f"{worst['gap_max_m2ps2']:.4f} m²/s²). {sampling}. Each pair's split moves toward "
        "the central optimum's by one ADMM iteration per tick, within the range where both "
        "local QPs stay feasible; the velocity sets the local QPs allow are a subset of the "
        "central feasible set, and the closest point in them can be farther from û."
        if gaps
        else "No optimality gap was computed.",
        "",
    ]
    del sampled
    if ratios:
        lines += [
            "Makespan (time until every robot is at its goal) of the local filter over the "
            f"central one, same case: median {_median(ratios):.2f}x, range "
            f"{min(ratios):.2f}x to {max(ratios):.2f}x over {len(ratios)} cases where both "
            "finished."
            + (
                " Not finished within the step limit (local): " + ", ".join(unfinished) + "."
                if unfinished
                else ""
            ),
            "",
        ]
    lines += _gamma_text(local)
    return lines


def _gamma_text(local: list[dict[str, Any]]) -> list[str]:
    """Gap and makespan ratio against gamma, per circle size with several gammas."""
    sentences = []
    for count in sorted({r["agents"] for r in local if r["scenario"] == "circle"}):
        runs = [
            r
            for r in local
            if r["scenario"] == "circle"
            and r["agents"] == count
            and r["dynamics"] == "single"
            and r["seed"] == 0
        ]
        gammas = sorted({r["gamma_per_s"] for r in runs})
        if len(gammas) < 2:
            continue
        parts = []
        gaps = []
        for gamma in gammas:
            r = next(r for r in runs if r["gamma_per_s"] == gamma)
            ratio = r["makespan_ratio_vs_central"]
            gaps.append(r["gap_relative"])
            parts.append(
                f"gamma = {gamma:g} 1/s (no-bind radius {r['no_bind_radius_m']:.2f} m): gap "
                f"{_fmt(r['gap_relative'], 0, 100.0)} %, makespan "
                + (f"{ratio:.2f}x" if ratio else "not finished")
            )
        text = f"circle {count}: " + "; ".join(parts)
        if all(g is not None for g in gaps):
            if all(a > b for a, b in itertools.pairwise(gaps)):
                text += " (the gap shrinks as gamma grows)"
            elif all(a < b for a, b in itertools.pairwise(gaps)):
                text += " (the gap grows with gamma)"
        sentences.append(text)
    if not sentences:
        return []
    return [
        "Effect of gamma (local vs central, same case): "
        + ". ".join(sentences)
        + ". A smaller gamma lets rows bind from farther away (the no-bind radius grows "
        "like 1/gamma), so more rows are halved; the makespan also depends on how the "
        "deadlock rule untangles the crowd, so it need not follow the gap.",
        "",
    ]


def _scaling_text(records: list[dict[str, Any]], fits: dict[str, Any]) -> list[str]:
    central, local = fits.get("central"), fits.get("local")
    if not central and not local:
        return []
    parts = []
    for name, fit in (("central", central), ("local (in-process, all robots)", local)):
        if fit:
            parts.append(
                f"{name}: t ≈ {1e3 * fit['a_s']:.3g} ms · N^**{fit['b']:.2f}** "
                f"(R² = {fit['r2']:.2f}, N = {', '.join(str(n) for n in fit['agents'])})"
            )
    largest = max(
        (r for r in scaling_runs(records, "central")), key=lambda r: r["agents"], default=None
    )
    lines = [
        "**How solve time grows with N** (median filter time per control step for the whole "
        "swarm, circle runs, fit of t = a N^b): " + "; ".join(parts) + ".",
    ]
    if largest is not None:
        twin = next(
            (
                r
                for r in scaling_runs(records, "local")
                if r["agents"] == largest["agents"] and r["seed"] == largest["seed"]
            ),
            None,
        )
        if twin is not None and twin["solve_time_median_s"]:
            lines[-1] += (
                f" At N = {largest['agents']} the central QP takes "
                f"{1e3 * largest['solve_time_median_s']:.2f} ms (p99 "
                f"{1e3 * largest['solve_time_p99_s']:.2f} ms) per step against "
                f"{1e3 * twin['solve_time_median_s']:.2f} ms for all {largest['agents']} local "
                "QPs together."
            )
    lines[-1] += (
        " The central QP has 2N variables and up to N(N-1)/2 rows, solved by one machine; "
        "each local QP has 2 variables and one row per neighbour that can bind, so in a "
        "deployment a robot's cost depends on how crowded its neighbourhood is, not on N. "
        "The in-process local time is all N robots' QPs in one vectorized call: its "
        "median is dominated by fixed numpy overhead at small N, and its p99 by crowded "
        "steps, where the exact 2-D solver's enumeration (cubic in a robot's rows) grows."
    )
    mp = [r for r in records if r["filter"] == "local-mp" and r["solve_time_median_s"]]
    if mp:
        lines[-1] += (
            " Measured on the multi-process agents, one robot's QP takes "
            + ", ".join(f"{1e3 * r['solve_time_median_s']:.3f} ms (N = {r['agents']})" for r in mp)
            + " at the median."
        )
    return [lines[0], ""]


def _safety_text(records: list[dict[str, Any]]) -> list[str]:
    lines = []
    none = [r for r in records if r["filter"] == "none" and r["agents"] > 1]
    if none:
        colliding = sum(1 for r in none if r["collision_steps"] > 0)
        lines.append(f"Without a filter, {colliding} of {len(none)} cases collide (reference).")
    for dynamics in ("single", "unicycle"):
        for kind in ("central", "local", "local-mp"):
            group = [r for r in records if r["filter"] == kind and r["dynamics"] == dynamics]
            if not group:
                continue
            steps = sum(r["collision_steps"] for r in group)
            worst = min(r["min_pair_distance_m"] for r in group)
            lines.append(
                f"{kind}, {dynamics}: {len(group)} runs, {steps} collision steps, smallest "
                f"distance {worst:.4f} m (Ds = 0.17 m)."
            )
    uni = [
        r
        for r in records
        if r["dynamics"] == "unicycle" and r["filter"] != "none" and r["collision_steps"]
    ]
    if uni:
        dip = 1e3 * (0.17 - min(r["min_pair_distance_m"] for r in uni))
        lines.append(
            f"With unicycles, pairs dip below Ds by up to {dip:.1f} mm: the executed motion "
            "was not certified (`--certificate none`?), so it only approximates the safe "
            "planar velocity."
        )
    elif any(r["dynamics"] == "unicycle" and r["filter"] != "none" for r in records):
        lines.append(
            "Unicycles never came closer than Ds either: each robot's executed arc is "
            "certified against its own rows (cbfswarm/agent/certificate.py)."
        )
    stuck = [r for r in records if r["filter"] != "none" and r["robots_not_at_goal"]]
    if stuck:
        lines.append(
            "Robots short of their goal at the end (step limit reached): "
            + ", ".join(
                f"{r['run_id']} {r['robots_not_at_goal']} ({r['stalled_robots']} stopped)"
                for r in stuck
            )
            + "."
        )
    else:
        lines.append("Every filtered run brought every robot to its goal (no deadlock left).")
    infeasible = [r for r in records if r["fallback_count"]]
    if infeasible:
        lines.append(
            "Brake fallbacks (infeasible or failed QPs): "
            + ", ".join(f"{r['run_id']} {r['fallback_count']}" for r in infeasible)
            + (
                " (unicycle runs only: a QP can only be infeasible once a pair is closer than Ds)."
                if all(r["dynamics"] == "unicycle" for r in infeasible)
                else "."
            )
        )
    else:
        lines.append("No QP was infeasible and no solver failed (no brake fallback).")
    return ["**Safety and liveness.** " + " ".join(lines), ""]


def _mp_text(records: list[dict[str, Any]]) -> list[str]:
    mp = [r for r in records if r["filter"] == "local-mp"]
    if not mp:
        return []
    parts = []
    for r in mp:
        diff = r.get("mp_vs_inprocess_max_position_diff_m")
        parts.append(
            f"{r['run_id']}: {r['steps']} steps at {r['mp_tick_rate_hz'] or 0:.0f} ticks/s, "
            f"{r['collision_steps']} collision steps, "
            + (
                "no in-process twin"
                if diff is None
                else "trajectory identical to the in-process run"
                if diff == 0.0
                else f"max position difference to the in-process run {diff:.1e} m"
            )
        )
    return [
        "**Multi-process runs** (`cbfswarm launch --clock lockstep`, one process per robot; "
        "feasibility and gap computed from the recorded trajectory): " + "; ".join(parts) + ".",
        "",
    ]
