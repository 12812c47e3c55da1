"""``cbfswarm sim``: the whole swarm in one process."""

from __future__ import annotations

import argparse

from cbfswarm.cli import options

HELP = "simulate a swarm in-process and write metrics, trajectory and plots"
DESCRIPTION = (
    "Simulate a swarm in one process: P commander -> CBF filter -> (unicycle: motion "
    "mapper) -> exact dynamics. Writes metrics.json, trajectory.npz and, with matplotlib "
    "installed, trajectories.png, min_distance.png and run.gif."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.sim.runner import SimConfig

    options.add_scenario_options(parser)
    options.add_config_options(parser, SimConfig)
    options.add_output_options(parser, "results/sim")


def run(args: argparse.Namespace) -> int:
    from cbfswarm.experiments.reporting import (
        prepare_out_dir,
        print_summary,
        progress_bar,
        write_run_outputs,
    )
    from cbfswarm.sim.runner import SimConfig, simulate

    scenario, config = options.scenario_and_config(args, SimConfig)
    out = prepare_out_dir(args.out)
    progress, close = progress_bar(config.max_steps, "sim", args.quiet)
    try:
        result = simulate(scenario, config, progress=progress)
    finally:
        close()
    metrics = result.metrics.to_dict()
    write_run_outputs(
        result.trajectory,
        metrics,
        out,
        plots=not args.no_plots,
        gif=not args.no_gif,
        quiet=args.quiet,
    )
    if not args.quiet:
        print_summary(metrics, out)
    return 0
