"""Scenario builders and TOML scenario files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbfswarm import ConfigError, InvalidParameterError
from cbfswarm.sim.scenarios import (
    SCENARIOS,
    build_scenario,
    circle_swap,
    crossing_groups,
    head_on,
    load_scenario_file,
    random_swaps,
)


def test_circle_swap_sends_robots_to_antipodes() -> None:
    scenario = circle_swap(8, radius_m=1.0, noise_m=0.0)
    np.testing.assert_allclose(scenario.goals, -scenario.start_positions, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(scenario.start_positions, axis=1), 1.0)
    noisy = circle_swap(8, noise_m=0.01, seed=3)
    assert not np.allclose(noisy.start_positions, scenario.start_positions)
    np.testing.assert_array_equal(
        noisy.start_positions, circle_swap(8, noise_m=0.01, seed=3).start_positions
    )


def test_random_swaps_are_pairwise_and_spaced() -> None:
    scenario = random_swaps(9, seed=4)
    assert scenario.min_start_distance_m() >= 0.4
    starts = {tuple(p) for p in scenario.start_positions}
    swapped = sum(tuple(g) in starts for g in scenario.goals)
    assert swapped == 8  # the odd robot out goes to a free spot


def test_crossing_and_head_on() -> None:
    crossing = crossing_groups(6)
    assert crossing.count == 6 and crossing.min_start_distance_m() > 0.3
    pair = head_on(2.0)
    np.testing.assert_array_equal(pair.goals, pair.start_positions[::-1])
    assert set(SCENARIOS) == {"circle", "swaps", "crossing", "head_on"}


def test_build_scenario_rejects_unknown_names_and_bad_counts() -> None:
    with pytest.raises(InvalidParameterError, match="scenario"):
        build_scenario("spiral", 4)
    with pytest.raises(InvalidParameterError, match="agents"):
        circle_swap(0)
    with pytest.raises(InvalidParameterError, match="noise_m"):
        circle_swap(4, noise_m=-1.0)


def test_toml_scenario_file(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text(
        'name = "pair"\n[options]\ngamma_per_s = 2.0\nfilter = "central"\n'
        '[[robot]]\nid = "db1"\nstart = [0.0, 0.0]\ngoal = [1, 0]\n'
        "[[robot]]\nstart = [1.0, 0.0]\nheading = 3.14\ngoal = [0.0, 0.0]\n"
    )
    scenario = load_scenario_file(path)
    assert scenario.name == "pair" and scenario.robot_ids == ("db1", "r1")
    assert scenario.options == {"gamma_per_s": 2.0, "filter": "central"}
    np.testing.assert_allclose(scenario.start_headings, [0.0, 3.14])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[[robot]]\nstart = [0, 0]\n", "goal"),
        ("[[robot]]\nstart = [0, 'a']\ngoal = [1, 1]\n", "start"),
        ("[[robot]]\nstart = [0, 0]\ngoal = [1, 1]\nspeed = 3\n", "unknown keys"),
        ("name = 'x'\n", "at least one"),
        ("[[robot]\n", "not valid TOML"),
        (
            "[[robot]]\nid='a'\nstart=[0,0]\ngoal=[1,1]\n[[robot]]\nid='a'\nstart=[1,0]\ngoal=[0,1]\n",
            "unique",
        ),
    ],
)
def test_bad_scenario_files_are_clear(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_scenario_file(path)


def test_missing_scenario_file() -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_scenario_file("/nonexistent/scenario.toml")
