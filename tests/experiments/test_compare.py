"""`cbfswarm compare`: a tiny real suite, the feasibility checker, the suite definitions."""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbfswarm.agent.adaptive_batch import AdaptiveLocalFilter
from cbfswarm.agent.local_cbf import LocalFilter
from cbfswarm.cbf import FilterParams, no_bind_radius_m
from cbfswarm.cli import compare as compare_cli
from cbfswarm.errors import InvalidParameterError
from cbfswarm.experiments import compare
from cbfswarm.experiments.compare import (
    LocalFeasibilityError,
    RunSpec,
    check_central_rows,
    run_suite,
)
from tests.support.builders import random_swarm

PARAMS = FilterParams(0.17, 1.0, 0.2)

TINY = [
    RunSpec("circle", 4, "none"),
    RunSpec("circle", 4, "central"),
    RunSpec("circle", 4, "local"),
    RunSpec("circle", 4, "local", sensing_radius_m=0.5),
    RunSpec("circle", 4, "local-mp"),
    RunSpec("circle", 8, "central"),
    RunSpec("circle", 8, "local"),
]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]]]:
    out = tmp_path_factory.mktemp("compare")
    done: list[int] = []
    records = run_suite(TINY, out, progress=done.append)
    assert done == list(range(1, len(TINY) + 1))
    return out, records


def test_tiny_suite_json_has_every_metric_for_every_run(
    tiny: tuple[Path, list[dict[str, Any]]],
) -> None:
    out, records = tiny
    document = json.loads((out / "compare.json").read_text())
    assert [r["run_id"] for r in document["runs"]] == [s.run_id for s in TINY]
    assert [s["run_id"] for s in document["suite"]] == [s.run_id for s in TINY]
    for key in ("platform", "cpu_count", "python", "numpy", "proxsuite"):
        assert document["machine"][key], key
    required = {
        "collision_steps",
        "collision_pairs",
        "min_pair_distance_m",
        "reach_time_ratio",
        "mean_deviation_mps",
        "max_deviation_mps",
        "gap_mean_m2ps2",
        "gap_max_m2ps2",
        "gap_relative",
        "intervention_fraction",
        "solve_time_median_s",
        "solve_time_p99_s",
        "infeasible_count",
        "fallback_count",
        "robots_not_at_goal",
        "stalled_robots",
        "feas_rows_checked",
        "feas_violations",
        "far_rows_exceeded",
        "far_max_excess_m2ps",
        "makespan_ratio_vs_central",
    }
    keys = set(document["runs"][0])
    assert required <= keys
    for run in document["runs"]:
        assert set(run) >= keys - {k for k in keys if k.startswith("mp_")}
        assert run["collision_steps"] == 0 or run["filter"] == "none"
    with (out / "compare.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [r["run_id"] for r in rows] == [s.run_id for s in TINY]
    assert records == document["runs"]


def test_local_runs_are_checked_feasible_for_the_central_problem(
    tiny: tuple[Path, list[dict[str, Any]]],
) -> None:
    _, records = tiny
    local = [r for r in records if r["filter"] in ("local", "local-mp")]
    assert len(local) == 4
    for run in local:
        assert run["feas_steps"] == run["steps"]
        assert run["feas_rows_checked"] > 0
        assert run["feas_violations"] == 0 and run["feas_box_violations"] == 0
        # Optimality gap at every step (N <= 16).
        assert run["gap_every"] == 1 and run["gap_steps"] == run["steps"]
        if run["sensing_radius_m"] >= run["no_bind_radius_m"]:
            # Feasible for the central problem, so never cheaper than its optimum (a
            # local filter that ignores far rows can be).
            assert run["gap_min_m2ps2"] > -1e-7
            assert run["gap_relative"] > 0.0
        assert run["makespan_ratio_vs_central"] >= 1.0
    full = next(r for r in local if r["run_id"] == "circle4-r1-g1-single-s0/local")
    assert full["far_rows"] == 0
    small = next(r for r in local if r["variant"] == "local-R0.5")
    assert small["sensing_radius_m"] == 0.5 < small["no_bind_radius_m"]
    assert small["far_rows"] > 0
    mp = next(r for r in local if r["filter"] == "local-mp")
    assert mp["solve_time_scope"] == "robot"
    # Lockstep multi-process run = in-process run.
    assert mp["mp_vs_inprocess_max_position_diff_m"] < 1e-6


def test_report_and_figures_exist(tiny: tuple[Path, list[dict[str, Any]]]) -> None:
    out, _ = tiny
    report = (out / "report.md").read_text()
    assert "feasible for the central problem" in report
    assert "Violations: **0**" in report
    assert report.count("N^**") == 2  # fitted exponents (circle 4 and 8)
    for name in (
        "min_distance",
        "makespan_vs_n",
        "solve_time_vs_n",
        "trajectories_central",
        "trajectories_local",
        "optimality_gap",
    ):
        path = out / "figures" / f"{name}.png"
        assert path.stat().st_size > 10_000, name
        assert f"figures/{name}.png" in report


def test_checker_flags_a_hand_made_infeasible_velocity_set() -> None:
    positions = np.array([[0.0, 0.0], [0.3, 0.0], [5.0, 5.0]])
    # Head-on at full speed: hdot = -4 * 0.3 * 0.2 = -0.24 < -gamma h = -0.0611.
    velocities = np.array([[0.2, 0.0], [-0.2, 0.0], [0.0, 0.0]])
    check = check_central_rows(PARAMS, positions, velocities)
    assert check.violations == 1
    assert check.first_violation is not None
    i, j, excess = check.first_violation
    assert (i, j) == (0, 1)
    assert excess == pytest.approx(0.24 - (0.09 - 0.17**2))
    assert check.box_violations == 0
    # Over the box counts too.
    assert check_central_rows(PARAMS, positions, np.full((3, 2), 0.25)).box_violations == 3
    # Standing still is always feasible.
    assert check_central_rows(PARAMS, positions, np.zeros((3, 2))).violations == 0


def test_checker_reports_far_rows_below_the_no_bind_radius() -> None:
    positions = np.array([[0.0, 0.0], [0.6, 0.0]])  # beyond 0.5 m, within no-bind 1.16 m
    velocities = np.array([[0.2, 0.0], [-0.2, 0.0]])
    near = check_central_rows(PARAMS, positions, velocities, sensing_radius_m=1.0)
    far = check_central_rows(PARAMS, positions, velocities, sensing_radius_m=0.5)
    bound = 0.36 - 0.17**2
    assert far.violations == 0 and far.far_rows == 1 and far.far_exceeded == 1
    assert far.far_max_excess == pytest.approx(0.48 - bound)
    assert far.far_max_relative == pytest.approx((0.48 - bound) / bound)
    # Below the no-bind radius but within the sensing radius, the row must hold.
    assert near.violations == 1 and near.far_rows == 0


def test_pairs_closer_than_ds_are_exempt() -> None:
    positions = np.array([[0.0, 0.0], [0.1, 0.0]])
    check = check_central_rows(PARAMS, positions, np.zeros((2, 2)))
    assert check.violations == 0 and check.exempt_rows == 1 and check.rows == 0


@pytest.mark.parametrize("seed", range(5))
def test_local_batch_solutions_pass_the_checker(seed: int) -> None:
    rng = np.random.default_rng(seed)
    positions = random_swarm(rng, 24, density=0.6)
    desired = rng.uniform(-0.2, 0.2, size=positions.shape)
    radius = no_bind_radius_m(PARAMS)
    local = LocalFilter(FilterParams(0.17, 1.0, 0.2), radius).filter_batch(positions, desired)
    check = check_central_rows(PARAMS, positions, local.velocities, radius)
    assert check.rows > 0
    assert check.violations == 0, check


@pytest.mark.parametrize("responsibility", ["half", "adaptive"])
def test_a_local_filter_that_breaks_the_rows_makes_the_suite_fail(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, responsibility: str
) -> None:
    kind: Any = LocalFilter if responsibility == "half" else AdaptiveLocalFilter
    original = kind.filter_batch

    def reckless(self: Any, positions: Any, desired: Any, *args: Any) -> Any:
        result = original(self, positions, desired, *args)
        return type(result)(**{**result.__dict__, "velocities": np.asarray(desired).copy()})

    monkeypatch.setattr(kind, "filter_batch", reckless)
    with pytest.raises(LocalFeasibilityError, match=r"violates \d+ centralized pair row"):
        spec = RunSpec("circle", 4, "local", max_steps=200, responsibility=responsibility)  # type: ignore[arg-type]
        run_suite([spec], tmp_path)


def test_suites() -> None:
    default = compare.default_suite()
    ids = [s.run_id for s in default]
    assert len(ids) == len(set(ids))
    circles = {s.agents: s for s in default if s.scenario == "circle" and s.filter == "central"}
    assert set(circles) == {4, 8, 16, 32, 64}
    assert circles[64].radius_m == 2.0 and circles[32].radius_m == 1.0
    for spec in default:
        spec.build()  # every start is farther apart than Ds
    assert {s.gamma_per_s for s in default} >= {0.45, 1.0, 3.0}
    assert {s.dynamics for s in default} == {"single", "unicycle"}
    assert {s.scenario for s in default} == {"circle", "swaps", "crossing"}
    assert len({s.seed for s in default}) == 2
    assert any(
        s.sensing_radius_m is not None
        and s.sensing_radius_m < no_bind_radius_m(s.config().filter_params())
        for s in default
    )
    mp = [s for s in default if s.filter == "local-mp"]
    assert mp and all(s.agents <= 8 for s in mp)
    assert not any(s.filter == "local-mp" for s in compare.default_suite(multiprocess=False))
    assert len({s.seed for s in compare.default_suite(seeds=3)}) == 3
    quick = compare.quick_suite()
    assert all(s.agents <= 8 and s.filter != "local-mp" for s in quick)
    assert {s.gamma_per_s for s in quick} == {1.0} and {s.dynamics for s in quick} == {"single"}


def test_run_spec_validation() -> None:
    with pytest.raises(InvalidParameterError, match="only local filters sense"):
        RunSpec("circle", 4, "central", sensing_radius_m=0.5)
    with pytest.raises(InvalidParameterError, match="closer than Ds"):
        RunSpec("circle", 64, "local", radius_m=1.0).build()
    with pytest.raises(InvalidParameterError):
        RunSpec("circle", 4, "psychic")  # type: ignore[arg-type]
    spec = RunSpec("circle", 64, "local", radius_m=2.0)
    assert spec.effective_gap_every() == math.ceil(64 * 63 / 2 / compare.GAP_TARGET_PAIRS)
    assert RunSpec("circle", 16, "local").effective_gap_every() == 1


def test_power_law_fit_recovers_the_exponent() -> None:
    records = [
        {
            "scenario": "circle",
            "filter": kind,
            "dynamics": "single",
            "gamma_per_s": 1.0,
            "variant": kind,
            "agents": n,
            "solve_time_median_s": scale * n**b,
        }
        for kind, scale, b in (("central", 2e-6, 2.5), ("local", 1e-4, 0.5))
        for n in (4, 8, 16, 32)
    ]
    fits = compare.fit_power_laws(records)
    assert fits["central"]["b"] == pytest.approx(2.5)
    assert fits["central"]["a_s"] == pytest.approx(2e-6)
    assert fits["local"]["b"] == pytest.approx(0.5)


def test_command_line_quick(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    compare_cli.add_arguments(parser)
    args = parser.parse_args(["--quick", "--out", str(tmp_path / "q")])
    assert args.seeds is None and not args.no_multiprocess
    assert compare_cli.run(args) == 0
    shown = capsys.readouterr().out
    assert "circle8-r1-g1-single-s0" in shown and "solve time fit, central" in shown
    assert (tmp_path / "q" / "report.md").exists()
