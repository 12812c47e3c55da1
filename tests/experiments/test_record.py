"""Recording real swarms into MCAP files, and reading them back.

Every test here records over real Zenoh sessions on loopback (127.0.0.1, multicast off,
free ports); the multi-process ones record a real ``cbfswarm launch``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import jsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from cbfswarm import wire
from cbfswarm.errors import ConfigError
from cbfswarm.experiments.record import SwarmRecorder
from cbfswarm.experiments.recording import (
    RECORDER_METADATA,
    RUN_METADATA,
    RecordingError,
    RecordingWriter,
    open_recording,
)
from cbfswarm.experiments.report import load_run
from cbfswarm.sim.runner import RunMetrics, SimConfig, simulate
from cbfswarm.sim.scenarios import circle_swap
from cbfswarm.sim.trajectory import Trajectory
from tests.support.launching import CLI, DS, assert_all_stopped, endpoint_of_running, running_swarm
from tests.support.messages import pose
from tests.support.recording import AGENTS
from tests.support.waiting import wait_until
from tests.support.zenoh import session_pair

RUN_METRIC_FIELDS = [name for name in RunMetrics.__dataclass_fields__]


def _mcap_messages(path: Path) -> list[tuple[Any, Any, Any]]:
    """(schema, channel, message) of every message, in file order (the mcap reader)."""
    with path.open("rb") as stream:
        return list(make_reader(stream).iter_messages(log_time_order=False))


def _report(recording: Path, out: Path, *flags: str) -> subprocess.CompletedProcess[str]:
    argv = [*CLI, "report", str(recording), "--out", str(out), "--quiet", "--no-gif", *flags]
    return subprocess.run(argv, capture_output=True, text=True, timeout=300)


def test_a_recorded_launch_is_a_valid_mcap_file_other_tools_can_decode(
    recorded_lockstep: tuple[Path, Path],
) -> None:
    out, recording = recorded_lockstep
    steps = json.loads((out / "metrics.json").read_text())["steps"]
    with recording.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
    assert summary is not None and summary.statistics is not None
    topics = {channel.topic: channel for channel in summary.channels.values()}
    counts = {
        summary.channels[cid].topic: n
        for cid, n in summary.statistics.channel_message_counts.items()
    }
    # One channel per key: every robot's pose, wheels, status, goal, ack and liveliness.
    robots = [f"r{i}" for i in range(AGENTS)]
    for robot in robots:
        for topic in ("pose", "wheels", "status", "goal", "goal_ack", "alive"):
            assert f"cbfswarm/swarm/{robot}/{topic}" in topics, (robot, topic)
    assert "cbfswarm/swarm/sim/tick" in topics
    # Counts: one SimTick per step; a wheel command per robot per step (at least).
    assert counts["cbfswarm/swarm/sim/tick"] == steps
    for robot in robots:
        assert counts[f"cbfswarm/swarm/{robot}/wheels"] >= steps
        assert counts[f"cbfswarm/swarm/{robot}/status"] >= steps
        assert counts[f"cbfswarm/swarm/{robot}/alive"] >= 1
    # Encodings and schemas named for other tools; every payload matches its schema.
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    previous_ns = 0
    seen: dict[str, int] = {}
    for schema, channel, message in _mcap_messages(recording):
        assert message.log_time >= previous_ns, "messages out of time order in the file"
        previous_ns = message.log_time
        seen[channel.topic] = seen.get(channel.topic, 0) + 1
        if channel.topic.endswith("/alive"):
            assert channel.message_encoding == "json" and schema is None
            assert json.loads(message.data) in ({"alive": True}, {"alive": False})
            continue
        assert channel.message_encoding == "msgpack"
        assert schema.encoding == "jsonschema" and schema.name.startswith("cbfswarm.")
        if schema.id not in validators:
            validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
        validators[schema.id].validate(msgpack.unpackb(message.data))
    assert seen == counts
    assert set(validators) and len(validators) == len({s for s in summary.schemas})
    # What the run was, and what the recorder dropped (nothing).
    run = metadata[RUN_METADATA]
    assert run["source"] == "cbfswarm launch" and run["clock"] == "lockstep"
    assert json.loads(run["robot_ids"]) == robots
    assert metadata[RECORDER_METADATA]["dropped"] == "0"
    assert int(metadata[RECORDER_METADATA]["messages"]) == sum(counts.values())


def test_a_report_from_a_recorded_lockstep_run_equals_the_simulators_metrics(
    recorded_lockstep: tuple[Path, Path], tmp_path: Path
) -> None:
    out, recording = recorded_lockstep
    report = tmp_path / "report"
    done = _report(recording, report)
    assert done.returncode == 0, done.stderr
    launched = json.loads((out / "metrics.json").read_text())
    reported = json.loads((report / "metrics.json").read_text())
    # Every metric of the run, exactly: the same trajectory through the same code.
    assert {k: reported[k] for k in RUN_METRIC_FIELDS} == {
        k: launched[k] for k in RUN_METRIC_FIELDS
    }
    ours = Trajectory.load(report / "trajectory.npz")
    theirs = Trajectory.load(out / "trajectory.npz")
    np.testing.assert_array_equal(ours.positions, theirs.positions)
    np.testing.assert_array_equal(ours.headings_rad, theirs.headings_rad)
    np.testing.assert_array_equal(ours.desired, theirs.desired)
    np.testing.assert_array_equal(ours.safe, theirs.safe)
    np.testing.assert_array_equal(ours.goals, theirs.goals)
    # ... which is the in-process run's (lockstep reproduces it).
    single = simulate(
        circle_swap(AGENTS, noise_m=0.001, seed=0), SimConfig(gamma_per_s=1.0)
    ).metrics
    assert reported["steps"] == single.steps
    assert reported["reach_time_s"] == pytest.approx(single.reach_time_s, abs=1e-12)
    assert reported["lone_reach_time_s"] == pytest.approx(single.lone_reach_time_s, abs=1e-12)
    assert reported["min_pair_distance_m"] == pytest.approx(single.min_pair_distance_m, abs=1e-9)
    assert reported["collision_steps"] == 0 and reported["min_pair_distance_m"] >= DS - 1e-9
    figures = reported["recording"]
    assert figures["mode"] == "lockstep" and figures["decode_errors"] == 0
    # A recording that does not say its clock (cbfswarm record): found from the ticks.
    opened = open_recording(recording)
    del opened.metadata[RUN_METADATA]["clock"]
    assert load_run(opened, lone_baseline=False).mode == "lockstep"
    assert figures["recorder_dropped"] == 0 and figures["latency_median_s"] > 0
    assert figures["messages"]["SimTick"] == reported["steps"]


def test_the_report_writes_the_simulators_files_and_the_filters(
    recorded_lockstep: tuple[Path, Path], tmp_path: Path
) -> None:
    pytest.importorskip("matplotlib")
    _, recording = recorded_lockstep
    report = tmp_path / "report"
    argv = [*CLI, "report", str(recording), "--out", str(report), "--no-lone-baseline"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    for name in ("metrics.json", "trajectory.npz", "trajectories.png", "min_distance.png"):
        assert (report / name).stat().st_size > 0, name
    for name in ("run.gif", "status_timeline.png", "latency.png"):
        assert (report / name).stat().st_size > 0, name
    for robot in range(AGENTS):
        assert (report / "filter" / f"r{robot}.png").stat().st_size > 0
    # The summary a simulated run prints, plus what the recording measured.
    assert "min pair distance" in done.stdout and "pose->command median" in done.stdout


def _record_argv(endpoint: str, path: Path, *flags: str) -> list[str]:
    return [*CLI, "record", "--connect", endpoint, "--listen", "tcp/127.0.0.1:0",
            "--out", str(path), *flags]  # fmt: skip


def _wait_for_data(path: Path, minimum_bytes: int = 4096) -> None:
    wait_until(
        lambda: path.exists() and path.stat().st_size >= minimum_bytes,
        timeout_s=30,
        what=f"{path} growing",
    )


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_stopping_the_recorder_leaves_a_readable_file(
    tmp_path: Path, signum: signal.Signals
) -> None:
    out, recording = tmp_path / "swarm", tmp_path / "live.mcap"
    with running_swarm(out, agents=2) as (launcher, _):
        endpoint = endpoint_of_running(out)
        recorder = subprocess.Popen(
            _record_argv(endpoint, recording),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            _wait_for_data(recording)
            recorder.send_signal(signum)
            stdout, stderr = recorder.communicate(timeout=30)
        finally:
            if recorder.poll() is None:
                recorder.kill()
                recorder.wait()
        launcher.send_signal(signal.SIGINT)
        launcher.communicate(timeout=60)
    assert_all_stopped(out)
    assert recorder.returncode == 0, stderr
    assert "recorded" in stdout and "dropped 0" in stdout
    opened = open_recording(recording)
    assert not opened.truncated and opened.message_counts
    assert opened.message_counts["cbfswarm/swarm/r0/status"] > 0
    assert opened.metadata[RECORDER_METADATA]["dropped"] == "0"
    run = load_run(opened, SimConfig(), lone_baseline=False)
    assert run.mode == "realtime" and run.trajectory.steps > 0


def test_a_killed_recorder_leaves_a_truncated_file_that_says_so(tmp_path: Path) -> None:
    recording = tmp_path / "killed.mcap"
    with session_pair() as (publisher, _, endpoint):
        recorder = subprocess.Popen(
            _record_argv(endpoint, recording), stdout=subprocess.PIPE, text=True
        )
        try:
            assert recorder.stdout is not None
            assert "recording swarm" in recorder.stdout.readline()
            key = wire.pose_key("swarm", "r0")
            deadline = time.monotonic() + 30
            # Publish until a flush has put them on disk (the recorder flushes every s).
            while time.monotonic() < deadline and recording.stat().st_size < 2048:
                for i in range(50):
                    publisher.put(key, pose("r0", 0.001 * i, 0.0).encode())
                time.sleep(0.05)
            recorder.kill()
            recorder.wait(timeout=30)
        finally:
            if recorder.poll() is None:
                recorder.kill()
                recorder.wait()
    report = _report(recording, tmp_path / "report")
    assert report.returncode == 2
    line = report.stderr.strip()
    assert "\n" not in line and "truncated MCAP file" in line and "--allow-truncated" in line
    salvaged = open_recording(recording, allow_truncated=True)
    assert salvaged.truncated
    poses = [m for m in salvaged.messages() if m.key == "cbfswarm/swarm/r0/pose"]
    assert poses and all(wire.Pose.decode(m.payload).robot == "r0" for m in poses)


def test_a_flush_puts_everything_written_so_far_on_disk(tmp_path: Path) -> None:
    """What a recorder killed right after a flush leaves: every message before it."""
    path = tmp_path / "flushed.mcap"
    writer = RecordingWriter(path, {"swarm": "swarm"})
    payloads = [pose("r0", 0.01 * i, 0.0).encode() for i in range(20)]
    for i, payload in enumerate(payloads):
        writer.write("cbfswarm/swarm/r0/pose", payload, 1_000 + i)
    writer.flush()
    # No close: the file ends after the flushed chunk, like a SIGKILLed recorder's.
    salvaged = open_recording(path, allow_truncated=True)
    assert [m.payload for m in salvaged.messages()] == payloads
    assert [m.log_time_ns for m in salvaged.messages()] == list(range(1_000, 1_020))
    writer.close({})
    assert open_recording(path).message_counts == {"cbfswarm/swarm/r0/pose": 20}


def test_foreign_and_broken_files_give_one_line_errors(tmp_path: Path) -> None:
    foreign = tmp_path / "ros.mcap"
    with foreign.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema("tf2_msgs/msg/TFMessage", "ros2msg", b"")
        channel = writer.register_channel("/tf", "cdr", schema)
        writer.add_message(channel, 1, b"\x00\x01", 1)
        writer.finish()
    not_mcap = tmp_path / "picture.mcap"
    not_mcap.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    cases = {
        foreign: "not a cbfswarm recording",
        not_mcap: "not an MCAP file",
        empty: "not an MCAP file",
        tmp_path / "missing.mcap": "no such file",
    }
    for path, expected in cases.items():
        with pytest.raises(RecordingError, match=expected):
            open_recording(path)
        done = _report(path, tmp_path / "out")
        assert done.returncode == 2, done.stderr
        line = done.stderr.strip()
        assert line.startswith("cbfswarm report: error: ") and "\n" not in line, line
        assert expected in line and str(path) in line
    with pytest.raises(RecordingError, match=r"/tf \(cdr\)"):
        open_recording(foreign)


def test_a_full_buffer_drops_and_counts_instead_of_growing(tmp_path: Path) -> None:
    path = tmp_path / "tiny.mcap"
    with session_pair() as (publisher, subscriber, _):
        recorder = SwarmRecorder(subscriber, path, "swarm", max_buffer_bytes=16).start()
        try:
            key = wire.status_key("swarm", "r0")
            status = wire.AgentStatus(robot="r0", stamp_s=1.0, tick=0, filter_status="idle")
            wait_until(
                lambda: (publisher.put(key, status.encode()), recorder.drops.total >= 5)[1],
                timeout_s=10,
                what="drops counted",
            )
        finally:
            report = recorder.stop()
    assert report.dropped >= 5 and report.dropped_by_topic["status"] == report.dropped
    assert "dropped" in report.summary()
    opened = open_recording(path)  # still a valid file, and it says what it lost
    assert int(opened.metadata[RECORDER_METADATA]["dropped"]) == report.dropped


def test_only_the_topics_asked_for_are_recorded(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "topics.mcap"
    with session_pair() as (publisher, subscriber, _):
        recorder = SwarmRecorder(subscriber, path, "swarm", topics={"status", "tick"}).start()
        try:
            status = wire.AgentStatus(robot="r0", stamp_s=1.0, tick=0, filter_status="idle")
            tick = wire.SimTick(0, 0.0, 1.0, (pose("r0", 0.0, 0.0, tick=0),))

            def sent_and_recorded() -> bool:
                publisher.put(wire.pose_key("swarm", "r0"), pose("r0", 0.0, 0.0).encode())
                publisher.put(wire.status_key("swarm", "r0"), status.encode())
                publisher.put(wire.sim_tick_key("swarm"), tick.encode())
                return recorder._writer.messages >= 4

            wait_until(sent_and_recorded, timeout_s=10, what="statuses and ticks recorded")
        finally:
            recorder.stop()
    counts = open_recording(path).message_counts
    assert counts is not None
    assert set(counts) == {"cbfswarm/swarm/r0/status", "cbfswarm/swarm/sim/tick"}
    from cbfswarm.cli import main

    argv = ["record", "--out", str(tmp_path / "x.mcap"), "--topics", "status,posture"]
    assert main(argv) == 2
    assert "unknown topic(s) ['posture']" in capsys.readouterr().err


def test_a_motion_capture_recording_is_resampled_and_keeps_goal_changes(
    tmp_path: Path,
) -> None:
    """No simulator: poses as a mocap relay sends them, statuses as agents do, a goal
    changed half-way; the report samples the poses every dt."""
    path = tmp_path / "mocap.mcap"
    dt = 0.05
    with session_pair() as (relay, subscriber, _):
        recorder = SwarmRecorder(subscriber, path, "lab").start()
        # Each robot's pose and status publishers, used once the recorder's subscriptions
        # have reached them (the first step's four messages went to nobody before that
        # on a loaded machine).
        senders = {
            robot: (
                relay.declare_publisher(wire.pose_key("lab", robot)),
                relay.declare_publisher(wire.status_key("lab", robot)),
            )
            for robot in ("db1", "db2")
        }
        try:
            wait_until(
                lambda: all(p.matching_status.matching for ps in senders.values() for p in ps),
                timeout_s=30,
                what="the recorder's subscriptions known to the relay",
            )
            for step in range(40):
                goal_x = 1.0 if step < 20 else -1.0
                for index, robot in enumerate(("db1", "db2")):
                    x, y = 0.01 * step, 0.5 * index
                    mocap = wire.Pose(robot, time.time(), "world", x, y, 0.0, "mocap")
                    senders[robot][0].put(mocap.encode())
                    status = wire.AgentStatus(
                        robot=robot,
                        stamp_s=time.time(),
                        tick=step,
                        filter_status="optimal",
                        desired_vx_mps=0.2,
                        safe_vx_mps=0.2,
                        x_m=x,
                        y_m=y,
                        goal_x_m=goal_x,
                        goal_y_m=y,
                    )
                    senders[robot][1].put(status.encode())
                time.sleep(dt)
            wait_until(lambda: recorder.drops.total == 0, what="nothing dropped")
            # The last samples in flight: until the recorder has written all 2 x 40 poses
            # and statuses (the file's counts are checked below).
            wait_until(
                lambda: recorder._writer.messages >= 160, timeout_s=30, what="160 messages written"
            )
        finally:
            for pair in senders.values():
                for sender in pair:
                    sender.undeclare()
            recorder.stop()
    run = load_run(open_recording(path), SimConfig(dt_s=dt), lone_baseline=False)
    assert run.mode == "poses"
    trajectory = run.trajectory
    assert trajectory.robot_ids == ("db1", "db2")
    assert 25 <= trajectory.steps <= 45  # about 40 dt of data, sampled every dt
    assert np.all(np.diff(trajectory.positions[:, 0, 0]) >= 0)  # db1 drives along +x
    np.testing.assert_allclose(trajectory.positions[:, 1, 1], 0.5)
    np.testing.assert_allclose(trajectory.goals, [[-1.0, 0.0], [-1.0, 0.5]])  # the last goals
    changes = run.metrics["goal_changes"]
    assert [g[1] for g in changes["db1"]] == [1.0, -1.0]
    assert run.metrics["min_pair_distance_m"] == pytest.approx(0.5)
    assert run.metrics["recording"]["messages"] == {"AgentStatus": 80, "Pose": 80}


def test_a_recording_without_any_state_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "quiet.mcap"
    with session_pair() as (_, subscriber, _):
        SwarmRecorder(subscriber, path, "nobody").start().stop()
    with pytest.raises(ConfigError, match="no pose and no tick"):
        load_run(open_recording(path), SimConfig(), lone_baseline=False)
