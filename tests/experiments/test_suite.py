"""`cbfswarm suite`: valid seeded scenarios, a CI-sized subset that all finishes, the
records and outputs, and the CLI."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.cli import main
from cbfswarm.errors import InvalidParameterError
from cbfswarm.experiments import suite_cases, suite_summary
from cbfswarm.experiments.suite import run_case, run_suite
from cbfswarm.experiments.suite_cases import KINDS, SuiteCase, draw_case, draw_suite

DS = 0.17
CI_CASES = 24


def _min_pair_distance(points: np.ndarray) -> float:
    if len(points) < 2:
        return np.inf
    first, second = np.triu_indices(len(points), k=1)
    return float(np.linalg.norm(points[first] - points[second], axis=1).min())


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    suite_seed=st.integers(0, 2**31 - 1),
    index=st.integers(0, 10_000),
    goal_spacing=st.sampled_from([1.05, 1.5, suite_cases.GOAL_SPACING_FACTOR]),
)
def test_drawn_scenarios_are_valid(suite_seed: int, index: int, goal_spacing: float) -> None:
    case = draw_case(suite_seed, index, goal_spacing)
    scenario = case.build()
    assert case.kind in KINDS and case.name.startswith(f"{index:03d}-{case.kind}")
    assert scenario.count == case.agents
    assert 2 <= scenario.count <= suite_cases.MAX_AGENTS
    assert np.all(np.isfinite(scenario.start_positions)) and np.all(np.isfinite(scenario.goals))
    # Starts pairwise, and goals pairwise, at least Ds apart.
    assert _min_pair_distance(scenario.start_positions) >= DS
    assert _min_pair_distance(scenario.goals) >= DS
    if case.kind == "random":
        assert _min_pair_distance(scenario.goals) >= goal_spacing * DS - 1e-9
        half = case.arena_m / 2.0
        assert np.all(np.abs(scenario.start_positions) <= half)
        assert np.all(np.abs(scenario.goals) <= half)
    if case.kind in ("head_on", "antipodal") and case.noise_m == 0.0:
        # Exactly point-symmetric goals: the seed's trap, to the last bit.
        if case.kind == "head_on":
            assert np.array_equal(scenario.goals, scenario.start_positions[::-1])
        assert np.array_equal(scenario.goals, -scenario.start_positions)
    # The step budget covers the longest trip at full speed, many times over.
    longest = np.linalg.norm(scenario.goals - scenario.start_positions, axis=1).max()
    slowdown = max(1.0, 1.0 / case.gamma_per_s)
    assert case.max_steps * case.dt_s >= suite_cases.BUDGET_FACTOR * slowdown * longest / 0.2
    # Even cases are unicycles, with a drawn mapper, gain and step.
    if index % 2 == 0:
        assert case.dynamics == "unicycle" and case.mapper in ("algorithm1", "near_identity")
        assert case.gamma_per_s in suite_cases.UNICYCLE_GAMMAS
        assert case.dt_s in suite_cases.UNICYCLE_STEPS_S
        assert case.gamma_per_s * case.dt_s <= 1.0
    else:
        assert case.dynamics == "single" and (case.gamma_per_s, case.dt_s) == (1.0, 0.033)
    # Deterministic: the same draw rebuilds the same scenario.
    again = draw_case(suite_seed, index, goal_spacing).build()
    assert np.array_equal(again.start_positions, scenario.start_positions)
    assert np.array_equal(again.goals, scenario.goals)


def test_suites_are_prefixes_of_each_other_and_mix_every_kind() -> None:
    full = draw_suite(200, seed=0)
    assert draw_suite(20, seed=0) == full[:20]
    assert draw_suite(20, seed=1) != full[:20]
    kinds = Counter(case.kind for case in full)
    assert set(kinds) == set(KINDS)
    assert kinds["random"] > kinds["crossing"]
    assert any(c.kind == "circle" and c.noise_m == 0.0 for c in full)
    assert any(c.kind == "head_on" and c.noise_m == 0.0 for c in full)
    unicycles = [c for c in full if c.dynamics == "unicycle"]
    assert len(unicycles) >= len(full) - len(unicycles)
    assert {c.mapper for c in unicycles} == {"algorithm1", "near_identity"}
    assert max(c.gamma_per_s for c in unicycles) == 3.0
    assert max(c.dt_s for c in unicycles) == 0.05
    assert set(Counter(c.kind for c in unicycles)) == set(KINDS)
    assert len({c.name for c in full}) == len(full)


def test_ci_subset_all_finish_safely() -> None:
    cases = draw_suite(CI_CASES, seed=0)
    done: list[int] = []
    records = run_suite(cases, jobs=1, progress=done.append)
    assert done == list(range(1, CI_CASES + 1))
    assert [r["name"] for r in records] == [c.name for c in cases]
    for record in records:
        assert record["finished"], record["name"]
        assert record["agents_at_goal"] == record["agents"]
        assert record["makespan_s"] is not None and record["makespan_s"] > 0
        # Both robot models: unicycles through the executed-motion certificate.
        assert record["collision_steps"] == 0, record["name"]
        assert record["min_distance_m"] >= DS - 1e-9, record["name"]
        # Every episode the rule opened was resolved by the end of a finished run.
        assert record["deadlock_unresolved"] == 0
        assert record["deadlock_resolved"] == record["deadlock_episodes"]
        assert record["deadlock_episodes"] <= record["deadlock_events"]
    summary = suite_summary.summarize(records)
    assert summary["overall"]["completion_rate"] == 1.0
    assert summary["unfinished"] == []
    assert summary["overall"]["deadlock_events"] == sum(r["deadlock_events"] for r in records)


def test_exact_head_on_case_needs_the_rule() -> None:
    case = next(c for c in suite_cases.named_cases() if c.name == "head_on-exact")
    plain = run_case(case, deadlock="none")
    assert not plain["finished"] and plain["deadlock_events"] == 0
    ruled = run_case(case)
    assert ruled["finished"] and ruled["deadlock_resolved"] >= 2
    assert ruled["deadlock_unresolved"] == 0


def test_cli_writes_json_and_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "suite"
    code = main(
        ["suite", "--count", "3", "--no-named", "--jobs", "1", "--out", str(out), "--quiet"]
    )
    assert code == 0
    document = json.loads((out / "suite.json").read_text())
    overall = document["summary"]["overall"]
    assert overall["cases"] == 3 == len(document["cases"])
    assert overall["completion_rate"] == overall["finished"] / 3
    assert document["command"].startswith("cbfswarm suite --count 3 --seed 0")
    for key in (
        "finished",
        "makespan_s",
        "min_distance_m",
        "collision_steps",
        "deadlock_events",
        "deadlock_episodes",
        "deadlock_resolved",
        "deadlock_unresolved",
        "deadlock_blocked_s",
    ):
        assert all(key in record for record in document["cases"]), key
    summary = (out / "summary.md").read_text()
    assert "Completion:" in summary and "| all | 3 |" in summary
    # Re-running one case by name, and a CI gate that cannot be met.
    only = draw_suite(3)[1].name
    code = main(
        [
            "suite",
            "--count",
            "3",
            "--only",
            only,
            "--out",
            str(out),
            "--quiet",
            "--jobs",
            "1",
            "--fail-below",
            "1.01",
        ]
    )
    assert code == 2  # --fail-below outside [0, 1] is a bad argument
    code = main(
        [
            "suite",
            "--count",
            "3",
            "--only",
            only,
            "--out",
            str(out),
            "--quiet",
            "--jobs",
            "1",
            "--fail-below",
            "1.0",
        ]
    )
    rerun = json.loads((out / "suite.json").read_text())
    assert [r["name"] for r in rerun["cases"]] == [only]
    assert code == (0 if rerun["cases"][0]["finished"] else 1)


@pytest.mark.parametrize(
    "argv",
    [
        ["--count", "0"],
        ["--jobs", "0"],
        ["--only", "no-such-case"],
        ["--goal-spacing", "0.5"],
    ],
)
def test_cli_rejects_bad_arguments(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["suite", "--count", "2", "--no-named", "--out", str(tmp_path), "--quiet", *argv])
    assert code == 2
    assert "cbfswarm suite: error:" in capsys.readouterr().err


def test_bad_cases_are_rejected() -> None:
    with pytest.raises(InvalidParameterError):
        SuiteCase("x", "spiral", 2, 0)  # type: ignore[arg-type]
    with pytest.raises(InvalidParameterError):
        SuiteCase("x", "circle", 2, 0, max_steps=0)
    with pytest.raises(InvalidParameterError):
        draw_suite(0)
    with pytest.raises(InvalidParameterError):
        run_suite(draw_suite(1), jobs=0)


# ----------------------------------------------------------------------- the hard mix


@pytest.mark.parametrize("index", range(0, 40, 3))
def test_hard_cases_are_valid_and_reproducible(index: int) -> None:
    from cbfswarm.experiments.suite_cases import ALL_KINDS, draw_hard_case
    from cbfswarm.experiments.suite_families import HARD_KINDS

    case = draw_hard_case(0, index)
    assert case.kind in HARD_KINDS and case.kind in ALL_KINDS
    assert 2 <= case.agents <= 48
    assert case.gamma_per_s is not None and 0.1 <= case.gamma_per_s <= 3.0
    assert case.dt_s is not None and 0.01 <= case.dt_s <= 0.05
    scenario = case.build()
    assert scenario.count == case.agents
    if case.agents > 1:
        assert scenario.min_start_distance_m() >= 0.17
    if case.kind in ("grid_perm", "grid_circle", "parked_perm"):
        assert 1.3 * 0.17 - 1e-9 <= case.pitch_m <= 2.5 * 0.17 + 1e-9
    again = draw_hard_case(0, index).build()
    np.testing.assert_array_equal(again.start_positions, scenario.start_positions)
    np.testing.assert_array_equal(again.goals, scenario.goals)
    config = case.config()
    assert config.gamma_per_s == case.gamma_per_s and config.dt_s == case.dt_s


def test_hard_mix_covers_every_family() -> None:
    from cbfswarm.experiments.suite_families import HARD_KINDS

    kinds = {case.kind for case in draw_suite(40, 0, mix="hard")}
    assert kinds == set(HARD_KINDS)


def test_verdicts_separate_stuck_from_out_of_time() -> None:
    from cbfswarm.experiments.suite_families import STUCK_WINDOW_S, verdict

    dt = 0.05
    steps = int(STUCK_WINDOW_S / dt) + 10
    still = np.zeros((steps, 3, 2))
    moving = np.zeros((steps, 3, 2))
    moving[:, 0, 0] = np.linspace(0.0, 0.1, steps)
    creeping = np.zeros((steps, 3, 2))
    creeping[:, 1, 1] = np.linspace(0.0, 0.0005, steps)  # under 1 mm in 5 s
    assert verdict(True, still, dt) == "finished"
    assert verdict(False, still, dt) == "stuck"
    assert verdict(False, creeping, dt) == "stuck"
    assert verdict(False, moving, dt) == "out_of_time"


def test_a_stuck_run_stops_early_with_the_stuck_verdict() -> None:
    # The plain formulation (no deadlock rule) jams the exactly symmetric head-on pair
    # (half-shared): it is stopped 20 s after the last motion, not at its budget.
    case = SuiteCase("pair", "head_on", 2, 0, radius_m=1.0, max_steps=20000)
    record = run_case(case, deadlock="none", responsibility="half")
    assert record["verdict"] == "stuck"
    assert record["steps"] < 20000


# ------------------------------------------------------- unicycles on the hard mix


def test_parked_permutations_park_a_third_at_a_low_gain() -> None:
    from cbfswarm.experiments.suite_families import LOW_GAMMA_RANGE_PER_S

    cases = [case for case in draw_suite(40, 0, mix="hard") if case.kind == "parked_perm"]
    assert len(cases) >= 4
    low, high = LOW_GAMMA_RANGE_PER_S
    for case in cases:
        scenario = case.build()
        assert case.gamma_per_s is not None and low <= case.gamma_per_s <= high
        assert case.agents >= 3
        parked = np.all(scenario.goals == scenario.start_positions, axis=1)
        assert parked.sum() == max(1, round(case.agents / 3)), case.name
        # The others go to one another's points: the same set of points, none its own.
        moving = ~parked
        assert sorted(map(tuple, scenario.goals[moving])) == sorted(
            map(tuple, scenario.start_positions[moving])
        )


def test_unicycle_twins_keep_the_case_and_alternate_the_mappers() -> None:
    from cbfswarm.experiments.suite_cases import with_dynamics

    cases = draw_suite(6, 0, mix="hard")
    both = with_dynamics(cases, "both")
    assert len(both) == 12
    singles, twins = both[0::2], both[1::2]
    assert singles == cases
    assert [t.mapper for t in twins] == ["algorithm1", "near_identity"] * 3
    for case, twin in zip(cases, twins, strict=True):
        assert twin.dynamics == "unicycle" and twin.name.startswith(case.name + "-")
        assert (twin.gamma_per_s, twin.dt_s, twin.max_steps) == (
            case.gamma_per_s,
            case.dt_s,
            case.max_steps,
        )
        np.testing.assert_array_equal(twin.build().goals, case.build().goals)
    assert with_dynamics(cases, "unicycle") == twins
    with pytest.raises(InvalidParameterError):
        with_dynamics(cases, "hovercraft")  # type: ignore[arg-type]


def test_the_summary_pairs_unicycles_with_their_single_integrators() -> None:
    def record(name: str, dynamics: str, mapper: str, finished: bool, makespan: float) -> dict:
        return {
            "name": name,
            "kind": "grid_perm",
            "dynamics": dynamics,
            "mapper": mapper,
            "filter": "local",
            "named": False,
            "finished": finished,
            "makespan_s": makespan if finished else None,
            "min_distance_m": 0.2,
            "verdict": "finished" if finished else "out_of_time",
            "collision_steps": 0,
            "deadlock_events": 0,
            "deadlock_episodes": 0,
            "deadlock_resolved": 0,
            "deadlock_unresolved": 0,
            "deadlock_blocked_s": 0.0,
        }

    records = [
        record("h000-grid_perm4", "single", "algorithm1", True, 10.0),
        record("h000-grid_perm4-a1", "unicycle", "algorithm1", True, 12.0),
        record("h001-grid_perm5", "single", "algorithm1", True, 20.0),
        record("h001-grid_perm5-ni", "unicycle", "near_identity", True, 30.0),
        record("h002-grid_perm6", "single", "algorithm1", True, 5.0),
        record("h002-grid_perm6-a1", "unicycle", "algorithm1", False, 0.0),
    ]
    summary = suite_summary.summarize(records)
    paired = summary["paired"]
    assert paired["pairs"] == 3 and paired["both_finished"] == 2
    assert paired["single_only"] == 1 and paired["unicycle_only"] == 0
    assert paired["median_ratio"] == pytest.approx(1.35)  # median of 1.2 and 1.5
    detail = summary["by_filter_mapper_kind"]
    assert detail["local/unicycle/algorithm1/grid_perm"]["finished"] == 1
    assert detail["local/single/grid_perm"]["cases"] == 3
    assert suite_summary.summarize(records[:1])["paired"] is None


def test_cli_runs_unicycle_twins_and_refuses_dynamics_on_the_default_mix(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "suite"
    argv = ["suite", "--count", "1", "--jobs", "1", "--out", str(out), "--quiet"]
    assert main([*argv, "--dynamics", "unicycle"]) == 2
    assert "--mix hard" in capsys.readouterr().err
    code = main(
        [
            *argv[:2],
            "7",
            *argv[3:],
            "--mix",
            "hard",
            "--dynamics",
            "both",
            "--only",
            "h006-random4",
            "--only",
            "h006-random4-a1",
        ]
    )
    assert code == 0
    document = json.loads((out / "suite.json").read_text())
    assert [r["dynamics"] for r in document["cases"]] == ["single", "unicycle"]
    assert document["dynamics"] == "both" and "--dynamics both" in document["command"]
    assert document["summary"]["paired"]["pairs"] == 1
    assert "Unicycles against single integrators" in (out / "summary.md").read_text()
