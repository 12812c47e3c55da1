"""What a run leaves behind and shows while it goes: output folders, progress bars,
metrics files, plots and the summary printed at the end.

Used by ``cbfswarm sim``, ``launch``, ``compare`` and ``suite``, and importable by any
script that runs the swarm.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cbfswarm.errors import ConfigError
from cbfswarm.sim.trajectory import Trajectory

__all__ = ["Progress", "prepare_out_dir", "print_summary", "progress_bar", "write_run_outputs"]

Progress = Callable[[int], None]
"""Called with the number of steps (or cases) done so far."""


def prepare_out_dir(path: Path, flag: str = "--out") -> Path:
    """Create the output folder ``path`` (and its parents), or ConfigError saying why
    it cannot be one (a file is in the way, no permission)."""
    for parent in (path, *path.parents):
        if parent.exists() and not parent.is_dir():
            what = "is a file" if parent == path else f"is under {parent}, which is a file"
            raise ConfigError(f"{flag} {path} {what}, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f"{flag} {path}: cannot create it: {error.strerror}") from None
    return path


def write_run_outputs(
    trajectory: Trajectory,
    metrics: dict[str, Any],
    out: Path,
    *,
    plots: bool,
    gif: bool,
    quiet: bool,
) -> None:
    """metrics.json, trajectory.npz and (if matplotlib is installed) the plots."""
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    trajectory.save(out / "trajectory.npz")
    if plots:
        try:
            from cbfswarm.sim.plots import write_run_plots  # matplotlib: the [plot] extra

            write_run_plots(trajectory, out, gif=gif)
        except ModuleNotFoundError as error:
            if not quiet:
                print(f"plots skipped: {error}", file=sys.stderr)


def _fmt(value: Any, unit: str = "", digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def print_summary(metrics: dict[str, Any], out: Path) -> None:
    """The end-of-run summary of ``metrics`` (a ``RunMetrics.to_dict()``)."""
    ratio = metrics.get("reach_time_ratio")
    lines = [
        f"agents               {metrics['agents']}",
        f"steps                {metrics['steps']}",
        f"min pair distance    {_fmt(metrics['min_pair_distance_m'], ' m', 4)}",
        f"collisions           {metrics['collision_steps']} steps, "
        f"{metrics['collision_pairs']} pairs",
        f"all goals reached    {metrics['reached_all']} "
        f"({metrics['agents_at_goal']}/{metrics['agents']} at goal)",
        f"reach time           {_fmt(metrics['reach_time_s'], ' s', 2)}"
        + (f" ({ratio:.2f}x a lone robot)" if ratio else ""),
        f"filter intervened    {100 * metrics['intervention_fraction']:.1f} % of robot-steps",
        f"solve time / step    median {1e3 * metrics['solve_time_median_s']:.3f} ms, "
        f"p99 {1e3 * metrics['solve_time_p99_s']:.3f} ms",
        f"infeasible           {metrics['infeasible_count']}",
        f"deadlock events      {metrics['deadlock_events']}",
    ]
    if metrics.get("deadlock_episodes") is not None:  # not tracked across processes
        lines.append(
            f"deadlock episodes    {metrics['deadlock_episodes']}: "
            f"{metrics.get('deadlock_resolved', 0)} resolved, "
            f"{metrics.get('deadlock_unresolved', 0)} unresolved"
        )
    lines.append(f"written to           {out}")
    print("\n".join(lines))


def progress_bar(
    total: int, label: str, quiet: bool, unit: str = "step"
) -> tuple[Progress | None, Callable[[], None]]:
    """A tqdm bar that only appears for runs longer than a second (and on a terminal);
    returns ``(update(done), close())``."""
    if quiet:
        return None, lambda: None
    from tqdm import tqdm

    # disable=None: no bar when stderr is not a terminal (logs, CI).
    bar = tqdm(
        total=total, desc=label, unit=unit, delay=1.0, leave=False, file=sys.stderr, disable=None
    )
    state = {"done": 0}

    def update(done: int) -> None:
        bar.update(done - state["done"])
        state["done"] = done

    return update, bar.close
