"""``cbfswarm compare``: the decentralized filter against the centralized one."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

HELP = (
    "run a suite of scenarios under no filter, central, local and local multi-process, and "
    "write a table, JSON/CSV and a Markdown report with plots"
)
DESCRIPTION = (
    "Compare the decentralized filter against the centralized one on the same runs (see "
    "docs/compare.md for how to read the report)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--quick",
        action="store_true",
        help="a small suite (circle 4 and 8, gamma 1, single integrators, one seed, no "
        "multi-process runs) that finishes in seconds",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("results/compare"),
        help="output directory for compare.json, compare.csv, report.md and figures/ "
        "[default: results/compare]",
    )
    parser.add_argument(
        "--no-multiprocess",
        action="store_true",
        help="skip the runs through `cbfswarm launch` (one process per robot)",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="number of seeds for the seeded cases [default: 2, --quick: 1]",
    )
    parser.add_argument(
        "--speed-limit",
        choices=("box", "disc"),
        default="box",
        help="speed limit of every run (every filter gets the same): box (|u|_inf <= alpha) "
        "or disc (||u|| <= alpha) [default: box]",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no table")


def run(args: argparse.Namespace) -> int:
    """``cbfswarm compare``: run the suite, print the table, write the outputs."""
    from cbfswarm.experiments.compare import default_suite, format_table, quick_suite, run_suite
    from cbfswarm.experiments.reporting import Progress, prepare_out_dir, progress_bar

    prepare_out_dir(args.out)

    if args.quick:
        runs = quick_suite(args.seeds or 1, speed_limit=args.speed_limit)
    else:
        runs = default_suite(
            args.seeds or 2, multiprocess=not args.no_multiprocess, speed_limit=args.speed_limit
        )
    command = "cbfswarm compare" + " ".join(
        [""]
        + (["--quick"] if args.quick else [])
        + (["--no-multiprocess"] if args.no_multiprocess and not args.quick else [])
        + ([f"--seeds {args.seeds}"] if args.seeds is not None else [])
        + ([f"--speed-limit {args.speed_limit}"] if args.speed_limit != "box" else [])
        + [f"--out {args.out}"]
    )
    if not args.quiet:
        print(f"cbfswarm compare: {len(runs)} runs, writing to {args.out}", flush=True)
    update, close = progress_bar(len(runs), "compare", args.quiet, unit="run")

    def step_bar(label: str, total: int) -> tuple[Progress | None, Callable[[], None]]:
        return progress_bar(total, label, args.quiet)

    started = time.perf_counter()
    try:
        records = run_suite(runs, args.out, update, step_bar=step_bar, command=command)
    finally:
        close()
    if not args.quiet:
        print(format_table(records))
        fits = json.loads((args.out / "compare.json").read_text(encoding="utf-8"))["fits"]
        for kind, fit in fits.items():
            if fit:
                print(f"solve time fit, {kind}: t ~ {1e3 * fit['a_s']:.3g} ms * N^{fit['b']:.2f}")
        print(
            f"{len(records)} runs in {time.perf_counter() - started:.0f} s; report: "
            f"{args.out / 'report.md'}"
        )
    return 0
