"""A recorded multi-process run, shared by the recording, report and view tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.launching import assert_all_stopped, launch

AGENTS = 4
"""Agents of the recorded lockstep run."""


@pytest.fixture(scope="session")
def recorded_lockstep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A lockstep ``cbfswarm launch`` of 4 agents that recorded itself (``--record``):
    (its output folder, the MCAP file)."""
    base = tmp_path_factory.mktemp("recorded")
    out, recording = base / "run", base / "run.mcap"
    done = launch(
        out,
        "--agents",
        str(AGENTS),
        "--clock",
        "lockstep",
        "--gamma",
        "1.0",
        "--no-plots",
        "--record",
        str(recording),
    )
    assert done.returncode == 0, done.stderr
    assert_all_stopped(out)
    return out, recording
