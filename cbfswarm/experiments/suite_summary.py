"""The summary of a ``cbfswarm suite`` run (:mod:`cbfswarm.experiments.suite`): completion
rate and totals overall, per kind, per robot model and per unicycle mapper
(:func:`summarize`, in ``suite.json``), and ``summary.md`` (:func:`markdown`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cbfswarm.config import MAPPERS
from cbfswarm.experiments.suite_cases import ALL_KINDS

__all__ = ["TARGET_RATE", "json_default", "markdown", "summarize"]

TARGET_RATE = 0.99


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Completion rate and totals, overall and per kind (the randomized cases only;
    named cases are listed apart)."""
    randomized = [r for r in records if not r["named"]]

    def block(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
        finished = [r for r in rows if r["finished"]]
        makespans = [r["makespan_s"] for r in finished]
        distances = [r["min_distance_m"] for r in rows if r["min_distance_m"] is not None]
        episodes = sum(r["deadlock_episodes"] for r in rows)
        return {
            "cases": len(rows),
            "finished": len(finished),
            "stuck": sum(1 for r in rows if r.get("verdict") == "stuck"),
            "out_of_time": sum(1 for r in rows if r.get("verdict") == "out_of_time"),
            "completion_rate": len(finished) / len(rows) if rows else None,
            "median_makespan_s": float(np.median(makespans)) if makespans else None,
            "max_makespan_s": max(makespans) if makespans else None,
            "min_distance_m": min(distances) if distances else None,
            "collision_cases": sum(1 for r in rows if r["collision_steps"] > 0),
            "collision_steps": sum(r["collision_steps"] for r in rows),
            "deadlock_events": sum(r["deadlock_events"] for r in rows),
            "deadlock_episodes": episodes,
            "deadlock_resolved": sum(r["deadlock_resolved"] for r in rows),
            "deadlock_unresolved": sum(r["deadlock_unresolved"] for r in rows),
            "deadlock_blocked_s": sum(r["deadlock_blocked_s"] for r in rows),
            "cases_with_deadlock": sum(1 for r in rows if r["deadlock_events"] > 0),
        }

    single = [r for r in randomized if r["dynamics"] == "single"]
    return {
        "overall": block(randomized),
        "by_kind": {
            kind: block([r for r in randomized if r["kind"] == kind]) for kind in ALL_KINDS
        },
        "by_dynamics": {
            "single": block(single),
            "unicycle": block([r for r in randomized if r["dynamics"] == "unicycle"]),
        },
        "by_mapper": {
            f"unicycle/{mapper}": block(
                [r for r in randomized if r["dynamics"] == "unicycle" and r["mapper"] == mapper]
            )
            for mapper in MAPPERS
        },
        "by_filter_mapper_kind": {
            f"{filter_name}/{label}/{kind}": block(rows)
            for filter_name in sorted({r["filter"] for r in randomized})
            for label, model in _MODELS
            for kind in ALL_KINDS
            if (
                rows := [
                    r
                    for r in randomized
                    if r["filter"] == filter_name and model(r) and r["kind"] == kind
                ]
            )
        },
        "paired": paired_makespans(randomized),
        "unfinished": [r["name"] for r in records if not r["finished"]],
        "named": {r["name"]: r["finished"] for r in records if r["named"]},
    }


_MODELS = (
    ("single", lambda r: r["dynamics"] == "single"),
    *(
        (f"unicycle/{mapper}", lambda r, m=mapper: r["dynamics"] == "unicycle" and r["mapper"] == m)
        for mapper in MAPPERS
    ),
)


def paired_makespans(records: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """Unicycle twins against their single-integrator cases (``--dynamics both``): the
    pairs, the pairs both finished, and the median of the unicycle's makespan over the
    single integrator's on those (``None`` without twins)."""
    single = {r["name"]: r for r in records if r["dynamics"] == "single"}
    pairs = [
        (single[r["name"].rsplit("-", 1)[0]], r)
        for r in records
        if r["dynamics"] == "unicycle" and r["name"].rsplit("-", 1)[0] in single
    ]
    if not pairs:
        return None
    both = [(s, u) for s, u in pairs if s["finished"] and u["finished"]]
    ratios = [u["makespan_s"] / s["makespan_s"] for s, u in both if s["makespan_s"] > 0]
    return {
        "pairs": len(pairs),
        "both_finished": len(both),
        "single_only": sum(1 for s, u in pairs if s["finished"] and not u["finished"]),
        "unicycle_only": sum(1 for s, u in pairs if u["finished"] and not s["finished"]),
        "median_ratio": float(np.median(ratios)) if ratios else None,
        "p90_ratio": float(np.percentile(ratios, 90)) if ratios else None,
        "median_single_makespan_s": (
            float(np.median([s["makespan_s"] for s, _ in both])) if both else None
        ),
        "median_unicycle_makespan_s": (
            float(np.median([u["makespan_s"] for _, u in both])) if both else None
        ),
    }


_TABLE_HEAD = (
    "| cases | n | finished | stuck | out of time | rate | median makespan | max makespan "
    "| min distance | collision cases | collision steps | detections | episodes | resolved "
    "| unresolved | blocked s |",
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
)


def markdown(document: dict[str, Any]) -> str:
    """summary.md of a suite document."""
    summary = document["summary"]

    def num(value: Any, digits: int = 2) -> str:
        if value is None:
            return "-"
        if isinstance(value, float):
            return f"{value:.{digits}f}"
        return str(value)

    def row(label: str, b: dict[str, Any]) -> str:
        rate = b["completion_rate"]
        return (
            f"| {label} | {b['cases']} | {b['finished']} | {b['stuck']} | {b['out_of_time']} | "
            f"{_percent(rate)} | {num(b['median_makespan_s'], 1)} | "
            f"{num(b['max_makespan_s'], 1)} | {num(b['min_distance_m'], 4)} | "
            f"{b['collision_cases']} | {b['collision_steps']} | {b['deadlock_events']} | "
            f"{b['deadlock_episodes']} | "
            f"{b['deadlock_resolved']} | {b['deadlock_unresolved']} | "
            f"{num(b['deadlock_blocked_s'], 0)} |"
        )

    overall = summary["overall"]
    lines = [
        "# cbfswarm suite",
        "",
        f"Command: `{document['command']}`  ",
        f"{overall['cases']} randomized cases ({document.get('mix', 'default')} mix), seed "
        f"{document['seed']}, filter {document['filter']}"
        + (
            f" ({document.get('responsibility')} responsibility)"
            if document["filter"] == "local"
            else ""
        )
        + f", speed limit {document.get('speed_limit', 'box')}, unicycle certificate "
        f"{document.get('certificate', 'turn')}, deadlock rule {document['deadlock']}; "
        f"{document['wall_time_s']:.0f} s wall time with {document['jobs']} jobs.",
        "",
        f"**Completion: {overall['finished']}/{overall['cases']} = "
        f"{_percent(overall['completion_rate'])}** (target {100 * TARGET_RATE:.0f} %).",
        "",
        "Finished: every robot within the goal tolerance before the case's step limit; "
        "stuck: not finished and no robot moved 1 mm in the last 5 s; out of time: the "
        "others (still moving). "
        "Makespan: time until then (s). Collision cases / steps: cases, and steps summed "
        "over them, with a pair closer than Ds (by more than 1e-9 m); with the "
        "executed-motion certificate (the default) there are none for either robot model, "
        "see README. Deadlock: "
        "detections, episodes (a robot found blocked), resolved (it then got "
        "`resolved_m` closer to its goal), unresolved at the end, robot-seconds blocked.",
        "",
        *_TABLE_HEAD,
        row("all", overall),
    ]
    lines += [row(kind, b) for kind, b in summary["by_kind"].items() if b["cases"]]
    lines += [row(dyn, b) for dyn, b in summary["by_dynamics"].items() if b["cases"]]
    lines += [row(mapper, b) for mapper, b in summary.get("by_mapper", {}).items() if b["cases"]]
    detail = summary.get("by_filter_mapper_kind", {})
    if len({key.split("/", 1)[1] for key in detail}) > len(ALL_KINDS):  # more than one model
        lines += ["", "## Per filter, robot model and family", "", *_TABLE_HEAD]
        lines += [row(key, b) for key, b in detail.items()]
    paired = summary.get("paired")
    if paired:
        lines += [
            "",
            "## Unicycles against single integrators on the same cases",
            "",
            f"{paired['pairs']} pairs; both finished {paired['both_finished']}, only the single "
            f"integrator {paired['single_only']}, only the unicycle {paired['unicycle_only']}. "
            "Unicycle makespan over the single integrator's, where both finished: median "
            f"{num(paired['median_ratio'])}, p90 {num(paired['p90_ratio'])} (medians "
            f"{num(paired['median_unicycle_makespan_s'], 1)} s against "
            f"{num(paired['median_single_makespan_s'], 1)} s).",
        ]
    named = [r for r in document["cases"] if r["named"]]
    if named:
        lines += [
            "",
            "## Named cases",
            "",
            "| case | N | finished | makespan s | min distance | collision steps | detections "
            "| resolved | unresolved |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {r['name']} | {r['agents']} | {r['finished']} | {num(r['makespan_s'], 1)} | "
            f"{num(r['min_distance_m'], 4)} | {r['collision_steps']} | {r['deadlock_events']} | "
            f"{r['deadlock_resolved']} | {r['deadlock_unresolved']} |"
            for r in named
        ]
    unfinished = [r for r in document["cases"] if not r["finished"]]
    lines += ["", "## Unfinished cases", ""]
    if not unfinished:
        lines.append("None.")
    for r in unfinished:
        lines.append(
            f"- `{r['name']}` ({r['dynamics']}, seed {r['seed']}, {r.get('verdict')}): "
            f"{r['agents_at_goal']}/{r['agents']} at goal after {r['steps']} steps, "
            f"{r['deadlock_unresolved']} unresolved episodes; rerun with "
            f"`cbfswarm suite --seed {document['seed']} --only {r['name']}`"
        )
    return "\n".join(lines) + "\n"


def _percent(rate: float | None) -> str:
    return "-" if rate is None else f"{100 * rate:.1f} %"


def json_default(value: Any) -> Any:
    """JSON encoder hook for numpy scalars."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")
