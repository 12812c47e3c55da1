"""``cbfswarm suite``: a seeded randomized suite measuring how often every robot arrives.

Issue 5's deadlock target: at least 99 % of a randomized suite of 200 scenarios finish
(every robot within the goal tolerance before the step limit). The cases, each drawn
from its own generator (so the first 20 cases of a 200-case suite are exactly a 20-case
suite): :mod:`~cbfswarm.experiments.suite_cases` (the default mix of random, circle,
head-on, antipodal and crossing cases, half of them unicycles, and the named extra
cases) and :mod:`~cbfswarm.experiments.suite_families` (``--mix hard``: issue 13's
families, and the verdicts). Filter: local by default. Every record carries a verdict:
``finished``, ``stuck`` (no robot moved 1 mm in the last 5 s) or ``out_of_time``.

Per case the suite records whether it finished, the makespan, the smallest pair
distance, collisions (steps with a pair closer than Ds), deadlock detections, episodes,
resolutions, unresolved episodes and the time robots spent blocked; the summary
(:mod:`~cbfswarm.experiments.suite_summary`) gives the smallest distance and the
collisions per robot model and, for unicycles, per mapper. Outputs in ``--out``:
``suite.json`` and ``summary.md``.

This module runs the cases (:func:`run_case`, :func:`run_suite`) and re-exports the
public names of the other two.
"""

from __future__ import annotations

import multiprocessing
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from cbfswarm.config import CERTIFICATES
from cbfswarm.errors import InvalidParameterError
from cbfswarm.experiments import suite_families as hard
from cbfswarm.experiments.suite_cases import (
    ALL_KINDS,
    KINDS,
    MIXES,
    SPEED_MPS,
    UNICYCLE_GAMMAS,
    UNICYCLE_STEPS_S,
    SuiteCase,
    draw_case,
    draw_suite,
    named_cases,
    random_start_goal,
)
from cbfswarm.experiments.suite_summary import summarize
from cbfswarm.sim.runner import SimConfig, simulate

__all__ = [
    "ALL_KINDS",
    "KINDS",
    "MIXES",
    "UNICYCLE_GAMMAS",
    "UNICYCLE_STEPS_S",
    "SuiteCase",
    "draw_case",
    "draw_suite",
    "named_cases",
    "random_start_goal",
    "run_case",
    "run_suite",
    "summarize",
]


def run_case(
    case: SuiteCase,
    filter_name: str = "local",
    deadlock: str = "right_hand",
    responsibility: str = "adaptive",
    speed_limit: str = "box",
    certificate: str = "turn",
) -> dict[str, Any]:
    """Simulate one case and return its record (JSON-ready)."""
    scenario = case.build()
    config = case.config(filter_name, deadlock, responsibility, speed_limit, certificate)
    started = time.perf_counter()
    result = simulate(scenario, config, lone_baseline=False, stop=hard.stuck_stopper(config.dt_s))
    metrics = result.metrics
    speeds = np.linalg.norm(result.trajectory.safe, axis=2) if metrics.steps else np.zeros(0)
    return {
        **asdict(case),
        "filter": filter_name,
        "responsibility": (
            ("adaptive" if config.shares_adaptively else "half") if filter_name == "local" else None
        ),
        "speed_limit": speed_limit,
        "verdict": hard.verdict(metrics.reached_all, result.trajectory.positions, config.dt_s),
        "finished": metrics.reached_all,
        "makespan_s": metrics.reach_time_s,
        "steps": metrics.steps,
        "agents_at_goal": metrics.agents_at_goal,
        "min_distance_m": metrics.min_pair_distance_m if scenario.count > 1 else None,
        "min_start_distance_m": scenario.min_start_distance_m() if scenario.count > 1 else None,
        "collision_steps": metrics.collision_steps,
        "collision_pairs": metrics.collision_pairs,
        "turned_fraction": metrics.turned_fraction,
        "clipped_fraction": metrics.clipped_fraction,
        "infeasible_count": metrics.infeasible_count,
        "deadlock_events": metrics.deadlock_events,
        "deadlock_episodes": metrics.deadlock_episodes,
        "deadlock_resolved": metrics.deadlock_resolved,
        "deadlock_unresolved": metrics.deadlock_unresolved,
        "deadlock_blocked_s": metrics.deadlock_blocked_s,
        "perturbed_fraction": metrics.perturbed_fraction,
        "robot_steps_above_speed": int(np.count_nonzero(speeds > SPEED_MPS * (1.0 + 1e-9))),
        "share_fallbacks": metrics.share_fallbacks,
        "max_pair_excess": metrics.max_pair_excess,
        "wall_time_s": time.perf_counter() - started,
    }


def _run_one(job: tuple[SuiteCase, str, str, str, str, str]) -> dict[str, Any]:
    return run_case(*job)


def run_suite(
    cases: Sequence[SuiteCase],
    filter_name: str = "local",
    deadlock: str = "right_hand",
    jobs: int = 1,
    progress: Callable[[int], None] | None = None,
    responsibility: str = "adaptive",
    speed_limit: str = "box",
    certificate: str = "turn",
) -> list[dict[str, Any]]:
    """Run every case (``jobs`` worker processes) and return the records in order
    (``certificate``: the unicycles' executed-motion certificate, ``none`` for the
    behaviour before it)."""
    if not isinstance(jobs, int) or jobs < 1:
        raise InvalidParameterError("jobs", jobs, "must be an integer >= 1")
    if certificate not in CERTIFICATES:
        raise InvalidParameterError("certificate", certificate, f"must be one of {CERTIFICATES}")
    SimConfig(
        filter=filter_name,  # type: ignore[arg-type]
        deadlock=deadlock,  # type: ignore[arg-type]
        responsibility=responsibility,  # type: ignore[arg-type]
        speed_limit=speed_limit,  # type: ignore[arg-type]
    )  # validates
    work = [
        (case, filter_name, deadlock, responsibility, speed_limit, certificate) for case in cases
    ]
    records: list[dict[str, Any]] = []
    results: Iterator[dict[str, Any]]
    if jobs == 1:
        results = map(_run_one, work)
        for record in results:
            records.append(record)
            if progress is not None:
                progress(len(records))
        return records
    # Workers ignore SIGINT: Ctrl-C reaches the whole process group, and only this
    # process should react (stop the workers, no tracebacks from each of them).
    pool = multiprocessing.Pool(jobs, initializer=signal.signal, initargs=_IGNORE_SIGINT)
    try:
        for record in pool.imap(_run_one, work, chunksize=1):
            records.append(record)
            if progress is not None:
                progress(len(records))
    except BaseException:
        pool.terminate()
        raise
    else:
        pool.close()
    finally:
        pool.join()
    return records


_IGNORE_SIGINT = (signal.SIGINT, signal.SIG_IGN)
