"""What a new user meets first: one-line errors, help that tells the truth, Ctrl-C that
stops cleanly, the version, and a mocap relay that does not hang without a rig."""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from cbfswarm import __version__
from cbfswarm.cli import COMMANDS, build_parser, main
from cbfswarm.cli.options import default_text
from cbfswarm.sim.runner import SimConfig
from cbfswarm.sim.trajectory import Trajectory
from tests.support.launching import (
    CLI,
    assert_all_stopped,
    kill_everything,
    one_line_error,
    processes_running,
)


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--agents", "2", "--max-steps", "5"],
        ["compare", "--quick"],
        ["suite", "--count", "1", "--no-named"],
        ["launch", "--agents", "2", "--max-steps", "5"],
    ],
    ids=lambda argv: argv[0],
)
def test_out_naming_a_file_is_a_one_line_error(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    existing = tmp_path / "results.txt"
    existing.write_text("keep me\n")
    for out in (existing, existing / "below"):
        assert main([*argv, "--out", str(out), "--quiet"]) == 2
        line = one_line_error(capsys.readouterr().err, argv[0])
        assert f"--out {out}" in line and "not a directory" in line
    assert existing.read_text() == "keep me\n"  # nothing lost


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--connect", "garbage"], "connect garbage): Endpoints must be of the form"),
        (["--listen", "tcp/192.0.2.1:7447"], "cannot open a Zenoh session (listen"),
        (["--listen", "tcp/127.0.0.1:99999"], "invalid port"),
    ],
)
def test_unusable_endpoints_are_one_line_errors(
    flags: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["goto", "r0", "0", "0", "--timeout", "0.5", *flags]) == 2
    line = one_line_error(capsys.readouterr().err, "goto")
    assert needle in line
    assert ".rs:" not in line  # no Rust source locations


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--gamma", "-1"], "invalid --gamma -1.0: must be > 0"),
        (["--safety-distance", "0"], "invalid --safety-distance 0.0: must be > 0"),
        (["--max-steps", "0"], "invalid --max-steps 0"),
        (["--theta-max", "4"], "invalid --theta-max 4.0"),
        (["--point-distance", "-0.1"], "invalid --point-distance -0.1: must be > 0"),
        (["--share-range", "anchor", "--dynamics", "unicycle"], "invalid --share-range 'anchor'"),
        (["--share-range", "anchor", "--class-k", "cubic"], "needs the linear class-K"),
        (["--share-range", "anchor", "--sensing-radius", "0.4"], "no-bind radius"),
    ],
)
def test_errors_name_the_flag_the_user_typed(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", *argv, "--out", str(tmp_path), "--quiet"]) == 2
    line = one_line_error(capsys.readouterr().err, "sim")
    assert needle in line
    assert "_per_s" not in line and "_m " not in line


def test_scenario_file_options_take_flag_names_too(tmp_path: Path) -> None:
    scenario = tmp_path / "pair.toml"
    scenario.write_text(
        '[options]\ngamma = 2.0\nfilter = "central"\n'
        "[[robot]]\nstart = [0.0, 0.0]\ngoal = [1.0, 0.0]\n"
        "[[robot]]\nstart = [1.0, 0.0]\ngoal = [0.0, 0.0]\n"
    )
    out = tmp_path / "out"
    argv = ["sim", "--scenario-file", str(scenario), "--quiet", "--no-plots", "--max-steps", "3"]
    assert main([*argv, "--out", str(out)]) == 0
    config = Trajectory.load(out / "trajectory.npz").config
    assert config["gamma_per_s"] == 2.0 and config["filter"] == "central"


def _help_of(command: str) -> str:
    parser = build_parser(only=command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command].format_help()


def test_help_defaults_come_from_the_configuration() -> None:
    text = " ".join(_help_of("sim").split())
    assert "(default: None)" not in text and "(default:" not in text
    for f in dataclasses.fields(SimConfig):
        flag = f.metadata.get("flag")
        if not flag:
            continue
        shown = f.metadata.get("shown_default") or default_text(f.default)
        assert flag in text, flag
        segment = text.split(flag, 2)[-1]
        assert f"[default: {' '.join(shown.split())}]" in segment, (flag, shown)


def test_every_output_flag_shows_its_default() -> None:
    for command in ("sim", "launch", "compare", "suite"):
        text = " ".join(_help_of(command).split())
        assert "--out DIR" in text or "--out OUT" in text, command
        assert "[default: results/" in text, command


def test_processes_agree_on_their_defaults() -> None:
    clocks = {}
    for command in ("agent", "simulator", "coordinator"):
        parser = build_parser(only=command)
        argv = [command, *(["--id", "r0"] if command == "agent" else [])]
        clocks[command] = parser.parse_args(argv).clock
    assert len(set(clocks.values())) == 1, clocks
    swarms = {
        c: build_parser(only=c).parse_args([c, *(["--id", "r0"] if c == "agent" else [])]).swarm
        for c in ("agent", "simulator", "coordinator", "launch")
    }
    assert set(swarms.values()) == {"swarm"}, swarms


def test_version_module_entry_and_bare_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"cbfswarm {__version__}"
    assert main([]) == 0
    bare = capsys.readouterr().out
    assert all(command in bare for command in COMMANDS) and "quick start" in bare
    done = subprocess.run([*CLI, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "COMMAND" in done.stdout


def _interrupt_after(argv: list[str], marker: str, *, timeout_s: float = 60.0) -> tuple[int, str]:
    """Start ``cbfswarm argv``, send SIGINT once ``marker`` is on its output, return
    (exit status, stderr)."""
    process = subprocess.Popen(
        [*CLI, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert process.stdout is not None
        deadline = time.monotonic() + timeout_s
        for line in process.stdout:
            if marker in line or time.monotonic() > deadline:
                break
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=60)
        return process.returncode, err
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_ctrl_c_during_the_suite_stops_the_workers_without_tracebacks(tmp_path: Path) -> None:
    code, err = _interrupt_after(
        ["suite", "--count", "40", "--jobs", "2", "--out", str(tmp_path / "suite")], "cases"
    )
    assert code == 130, err
    assert "Traceback" not in err and "interrupted" in err


def test_ctrl_c_while_the_swarm_starts_stops_everything(tmp_path: Path) -> None:
    out = tmp_path / "swarm"
    # A swarm id of its own: a child the launcher failed to record still carries it.
    swarm = f"ctrlc{os.getpid()}"
    try:
        code, err = _interrupt_after(
            ["launch", "--agents", "3", "--clock", "realtime", "--swarm", swarm, "--out", str(out)],
            "endpoint",
        )
        assert code == 130, err
        assert "Traceback" not in err and "interrupted" in err
        assert_all_stopped(out)
        assert processes_running("--swarm", swarm) == []
    finally:
        kill_everything(out)
        for pid in processes_running("--swarm", swarm):
            os.kill(pid, signal.SIGKILL)


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_mocap_without_a_rig_fails_fast_with_a_clear_error(tmp_path: Path) -> None:
    bodies = tmp_path / "bodies.toml"
    bodies.write_text("[[body]]\nname = 'duckie01'\nrobot = 'r0'\n")
    pytest.importorskip("motioncapture")
    started = time.monotonic()
    host = f"127.0.0.1:{_closed_port()}"
    argv = ["mocap", "--system", "vicon", "--host", host, "--connect-timeout", "2", "--bodies"]
    done = subprocess.run(
        [*CLI, *argv, str(bodies)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert time.monotonic() - started < 30
    assert done.returncode == 2, done.stderr
    line = one_line_error(done.stderr, "mocap")
    assert "no vicon server at 127.0.0.1" in line


def test_mocap_stops_on_sigterm_while_a_silent_rig_keeps_it_connecting(tmp_path: Path) -> None:
    """A server that accepts the connection and never speaks keeps the vendor SDK inside
    C++ (holding the interpreter); SIGTERM must still end the process."""
    pytest.importorskip("motioncapture")
    bodies = tmp_path / "bodies.toml"
    bodies.write_text("[[body]]\nname = 'duckie01'\nrobot = 'r0'\n")
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        port = silent.getsockname()[1]
        argv = ["mocap", "--system", "vicon", "--host", f"127.0.0.1:{port}", "--bodies"]
        process = subprocess.Popen(
            [*CLI, *argv, str(bodies)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert process.stderr is not None
            assert "connecting to vicon" in process.stderr.readline()
            # Wait until the SDK is connecting: its connection reaches the silent server
            # (this was a 1 s sleep).
            silent.settimeout(30.0)
            connection, _ = silent.accept()
            with connection:  # held open and silent while the signal comes
                process.send_signal(signal.SIGTERM)
                process.wait(timeout=15)
            assert process.returncode in (-signal.SIGTERM, 128 + signal.SIGTERM, 0)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
