"""The cbfswarm command line: real runs writing real files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cbfswarm.cli import main


def test_sim_writes_metrics_trajectory_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code = main(
        [
            "sim",
            "--scenario",
            "circle",
            "--agents",
            "4",
            "--gamma",
            "1.0",
            "--filter",
            "central",
            "--dynamics",
            "unicycle",
            "--seed",
            "1",
            "--noise",
            "0.001",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["agents"] == 4 and metrics["reached_all"] and metrics["collision_steps"] == 0
    for name in ("trajectory.npz", "trajectories.png", "min_distance.png", "run.gif"):
        assert (out / name).stat().st_size > 0
    assert "min pair distance" in capsys.readouterr().out


def test_sim_reads_a_toml_scenario_and_flags_override_it(tmp_path: Path) -> None:
    scenario = tmp_path / "pair.toml"
    scenario.write_text(
        '[options]\ngamma_per_s = 2.0\nfilter = "central"\nmax_steps = 40\n'
        "[[robot]]\nstart = [0.0, 0.0]\ngoal = [1.0, 0.0]\n"
        "[[robot]]\nstart = [1.0, 0.0]\ngoal = [0.0, 0.0]\n"
    )
    out = tmp_path / "out"
    assert (
        main(
            [
                "sim",
                "--scenario-file",
                str(scenario),
                "--max-steps",
                "30",
                "--no-plots",
                "--quiet",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["agents"] == 2 and metrics["steps"] == 30


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sim", "--safety-distance", "-1", "--agents", "2"], "invalid --safety-distance"),
        (["sim", "--filter", "magic"], "filter"),
        (["sim", "--scenario", "spiral"], "scenario"),
        (["sim", "--scenario-file", "/does/not/exist.toml"], "not found"),
    ],
)
def test_bad_input_gives_a_clear_error(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*argv, "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "error" in err and message in err


def test_help_explains_units() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "cbfswarm", "sim", "--help"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    for needle in ("1/s", "m/s", "--noise", "--scenario-file", "--dynamics"):
        assert needle in done.stdout
