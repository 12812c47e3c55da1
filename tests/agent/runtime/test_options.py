"""The agent's report of its own CPU (issue 23): per step, robust to other load."""

from __future__ import annotations

import time

import pytest

from cbfswarm.agent.runtime.options import AgentReport, thread_count


def _burn(cpu_s: float) -> None:
    """Use ``cpu_s`` of this process's CPU time."""
    until = time.process_time() + cpu_s
    while time.process_time() < until:
        pass


def test_each_step_samples_the_process_cpu_since_the_last_step() -> None:
    report = AgentReport()
    report.note_step_cpu()  # the first step only sets the mark
    assert report.step_cpu_s == []
    _burn(0.02)
    report.note_step_cpu()
    report.note_step_cpu()
    first, second = report.step_cpu_s
    assert 0.02 <= first < 1.0  # what was burnt between, whatever the wall clock did
    assert 0.0 <= second < 0.02


def test_the_figures_are_the_quantiles_of_the_samples_in_ms() -> None:
    report = AgentReport()
    report.step_cpu_s = [i * 1e-4 for i in range(1, 101)]  # 0.1 .. 10 ms
    figures = report.to_dict()
    assert figures["cpu_samples"] == 100
    assert figures["cpu_ms_per_step_median"] == pytest.approx(5.1)  # the 51st of 100
    assert figures["cpu_ms_per_step_p99"] == pytest.approx(10.0)
    assert figures["threads"] >= thread_count() >= 1
    assert figures["cpu_s"] > 0


def test_without_steps_there_is_no_cpu_figure() -> None:
    figures = AgentReport().cpu_figures()
    assert figures["cpu_ms_per_step_median"] is None
    assert figures["cpu_ms_per_step_p99"] is None
    assert figures["cpu_samples"] == 0
