"""``cbfswarm suite``: a seeded randomized suite of scenarios and how many finish."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import time
from pathlib import Path

from cbfswarm.errors import InvalidParameterError

HELP = "run a seeded randomized suite of scenarios and measure how many finish"
DESCRIPTION = (
    "Run a seeded randomized suite of scenarios (random start/goal sets in an arena, "
    "circle swaps with and without start noise, head-on pairs, antipodal swaps, "
    "crossings; N = 2..24; half single integrators, half unicycles through either mapper "
    "with gamma up to 3 1/s and dt up to 0.05 s) plus named cases (exact head-on, circle "
    "swaps with noise 0, the dense 64-robot circle, unicycle circles), and measure the share "
    "that finishes (every robot at its goal within the step limit) and the smallest distance "
    "per robot model. Writes suite.json and summary.md and prints both."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.cbf import SPEED_LIMITS
    from cbfswarm.config import CERTIFICATES, RESPONSIBILITIES
    from cbfswarm.experiments.suite_cases import (
        DEFAULT_COUNT,
        DYNAMICS_CHOICES,
        GOAL_SPACING_FACTOR,
    )

    parser.add_argument(
        "--count",
        type=int,
        default=DEFAULT_COUNT,
        help=f"number of randomized cases [default: {DEFAULT_COUNT}]",
    )
    parser.add_argument("--seed", type=int, default=0, help="suite seed [default: 0]")
    parser.add_argument(
        "--goal-spacing",
        type=float,
        default=GOAL_SPACING_FACTOR,
        metavar="FACTOR",
        help="random cases: goals at least FACTOR x Ds apart; below 2, robots parked at "
        f"their goals can wall another goal in [default: {GOAL_SPACING_FACTOR}]",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="worker processes [default: the number of CPUs, at most 2]",
    )
    parser.add_argument(
        "--filter",
        choices=("local", "central"),
        default="local",
        help="safety filter of every run [default: local]",
    )
    parser.add_argument(
        "--certificate",
        choices=CERTIFICATES,
        default="turn",
        help="unicycles' executed-motion certificate (none: the unsafe behaviour before "
        "it, for comparison) [default: turn]",
    )
    parser.add_argument(
        "--responsibility",
        choices=RESPONSIBILITIES,
        default="adaptive",
        help="local filter: adaptive or half-shared responsibility (auto is adaptive "
        "in-process; unicycles certify their chords against their shares) [default: adaptive]",
    )
    parser.add_argument(
        "--speed-limit",
        choices=SPEED_LIMITS,
        default="box",
        help="speed limit of every run: box (|u|_inf <= 0.2) or disc (||u|| <= 0.2) [default: box]",
    )
    parser.add_argument(
        "--mix",
        choices=("default", "hard"),
        default="default",
        help="default: the deadlock suite (N <= 24, gamma 1); hard: issue 13's families (grid "
        "permutations at pitch 1.3-2.5 Ds, goals 1.6 Ds apart, circle swaps, grid to circle, "
        "and low-gain grid permutations with a third of the robots parked on their goals; "
        "N 2-48, gamma 0.1-3, dt 0.01-0.05) [default: default]",
    )
    parser.add_argument(
        "--dynamics",
        choices=DYNAMICS_CHOICES,
        default=None,
        help="hard mix: single (as drawn), unicycle (every case as a unicycle, the mappers "
        "alternating: Algorithm 1 for even cases, near-identity for odd ones) or both (each "
        "case twice; the summary compares the unicycle makespan with the single "
        "integrator's on the same case) [default: single; the default mix alternates "
        "single integrators and unicycles by itself]",
    )
    parser.add_argument(
        "--deadlock",
        choices=("right_hand", "none"),
        default="right_hand",
        help="deadlock handling (none: the plain formulation, for comparison) "
        "[default: right_hand]",
    )
    parser.add_argument(
        "--no-named",
        action="store_true",
        help="skip the named cases (head-on and circle swaps with noise 0, circle of 64)",
    )
    parser.add_argument(
        "--only",
        action="append",
        default=None,
        metavar="NAME",
        help="run only this case of the suite (repeatable), e.g. 017-circle12 or circle64-r2",
    )
    parser.add_argument(
        "--fail-below",
        type=float,
        default=None,
        metavar="RATE",
        help="exit with status 1 if the completion rate is below RATE (0..1), for CI",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("results/suite"),
        help="output directory for suite.json and summary.md [default: results/suite]",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no summary")


def run(args: argparse.Namespace) -> int:
    """``cbfswarm suite``: run the suite, write suite.json and summary.md."""
    from cbfswarm.experiments.reporting import prepare_out_dir, progress_bar
    from cbfswarm.experiments.suite import run_suite
    from cbfswarm.experiments.suite_cases import draw_suite, named_cases, with_dynamics
    from cbfswarm.experiments.suite_summary import TARGET_RATE, json_default, markdown, summarize

    prepare_out_dir(args.out)
    jobs = args.jobs if args.jobs is not None else max(1, min(2, os.cpu_count() or 1))
    if args.fail_below is not None and not 0.0 <= args.fail_below <= 1.0:
        raise InvalidParameterError("fail_below", args.fail_below, "must be in [0, 1]")
    if args.dynamics is not None and args.mix != "hard":
        raise InvalidParameterError(
            "dynamics", args.dynamics, "applies to --mix hard (the default mix alternates)"
        )
    dynamics = args.dynamics or "single"
    cases = draw_suite(args.count, args.seed, args.goal_spacing, args.mix)
    if args.mix == "hard":
        cases = with_dynamics(cases, dynamics)  # type: ignore[arg-type]  # argparse checked it
    cases += [] if args.no_named or args.mix == "hard" else named_cases()
    if args.only:
        known = {case.name for case in cases}
        missing = sorted(set(args.only) - known)
        if missing:
            raise InvalidParameterError("only", missing, "no such case in this suite")
        cases = [case for case in cases if case.name in set(args.only)]
    command = (
        f"cbfswarm suite --count {args.count} --seed {args.seed} --mix {args.mix} "
        f"--filter {args.filter} --responsibility {args.responsibility} "
        f"--speed-limit {args.speed_limit} --certificate {args.certificate} "
        f"--deadlock {args.deadlock} "
        + (f"--dynamics {dynamics} " if args.mix == "hard" else "")
        + f"--goal-spacing {args.goal_spacing:g}"
        + (" --no-named" if args.no_named else "")
        + "".join(f" --only {name}" for name in args.only or [])
        + f" --out {args.out}"
    )
    if not args.quiet:
        print(f"cbfswarm suite: {len(cases)} cases, {jobs} jobs, writing to {args.out}", flush=True)
    update, close = progress_bar(len(cases), "suite", args.quiet, unit="case")
    started = time.perf_counter()
    try:
        records = run_suite(
            cases,
            args.filter,
            args.deadlock,
            jobs,
            update,
            responsibility=args.responsibility,
            speed_limit=args.speed_limit,
            certificate=args.certificate,
        )
    finally:
        close()
    summary = summarize(records)
    document = {
        "command": command,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "seed": args.seed,
        "count": args.count,
        "goal_spacing_factor": args.goal_spacing,
        "filter": args.filter,
        "certificate": args.certificate,
        "responsibility": args.responsibility,
        "speed_limit": args.speed_limit,
        "mix": args.mix,
        "dynamics": dynamics if args.mix == "hard" else "alternating",
        "deadlock": args.deadlock,
        "jobs": jobs,
        "wall_time_s": time.perf_counter() - started,
        "target_rate": TARGET_RATE,
        "summary": summary,
        "cases": records,
    }
    prepare_out_dir(args.out)
    (args.out / "suite.json").write_text(
        json.dumps(document, indent=2, default=json_default) + "\n", encoding="utf-8"
    )
    (args.out / "summary.md").write_text(markdown(document), encoding="utf-8")
    overall = summary["overall"]
    rate = overall["completion_rate"]
    if not args.quiet:
        if rate is not None:
            print(
                f"completion: {overall['finished']}/{overall['cases']} randomized cases "
                f"({100 * rate:.1f} %), target {100 * TARGET_RATE:.0f} %"
            )
        for dynamics, block in summary["by_dynamics"].items():
            if block["cases"]:
                print(
                    f"  {dynamics}: smallest distance {block['min_distance_m']:.5f} m, "
                    f"{block['collision_cases']} cases with a pair closer than Ds "
                    f"({block['collision_steps']} steps)"
                )
        for name, finished in summary["named"].items():
            print(f"  {name}: {'finished' if finished else 'NOT finished'}")
        if summary["unfinished"]:
            print("unfinished: " + ", ".join(summary["unfinished"]))
        print(f"{len(records)} cases in {document['wall_time_s']:.0f} s; {args.out / 'summary.md'}")
    if args.fail_below is not None and (rate is None or rate < args.fail_below):
        return 1
    return 0
