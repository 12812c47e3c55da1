"""``cbfswarm report``: metrics, plots and the filter's decisions of a recorded run."""

from __future__ import annotations

import argparse
from pathlib import Path

from cbfswarm.cli import options

HELP = "metrics, plots and the filter's decisions of a recorded run (MCAP file)"
DESCRIPTION = (
    "Reads a recording of `cbfswarm record` or `cbfswarm launch --record` (simulated or "
    "real robots) and writes what a simulated run writes, computed the same way: "
    "metrics.json, trajectory.npz, trajectories.png, min_distance.png and run.gif, plus "
    "what the filter did: filter/<robot>.png (desired vs safe speed, binding rows, status "
    "over time), status_timeline.png and latency.png. The run's settings come from the "
    "recording when `launch --record` made it; flags given here win (e.g. --dt for a "
    "motion-capture recording, --safety-distance for its metrics)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.sim.runner import SimConfig

    parser.add_argument("recording", type=Path, help="the MCAP file (e.g. run.mcap)")
    parser.add_argument(
        "--allow-truncated",
        action="store_true",
        help="read a recording that was not closed (recorder killed): the messages before the cut",
    )
    parser.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default=None,
        help="the simulator's clock, for a recording of a simulated run that does not say "
        "[default: the recording's, else found from the ticks' timing]",
    )
    parser.add_argument(
        "--no-lone-baseline",
        action="store_true",
        help="do not simulate each robot alone for reach_time_ratio",
    )
    options.add_config_options(parser, SimConfig)
    options.add_output_options(parser, "results/report")


def run(args: argparse.Namespace) -> int:
    from cbfswarm.experiments.recording import open_recording
    from cbfswarm.experiments.report import load_run, run_config, write_report
    from cbfswarm.experiments.reporting import prepare_out_dir
    from cbfswarm.sim.runner import SimConfig

    recording = open_recording(args.recording, allow_truncated=args.allow_truncated)
    overrides = {name: getattr(args, name, None) for name in options.config_fields(SimConfig)}
    config = run_config(recording, overrides)
    out = prepare_out_dir(args.out)
    recorded = load_run(
        recording, config, lone_baseline=not args.no_lone_baseline, clock=args.clock
    )
    write_report(recorded, out, plots=not args.no_plots, gif=not args.no_gif, quiet=args.quiet)
    return 0
