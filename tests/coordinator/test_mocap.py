"""The motion-capture relay: projection, bodies files, and libmotioncapture's mock rig
through the real relay to a real Zenoh subscriber on loopback (and the CLI process)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.cli import main
from cbfswarm.coordinator.mocap import (
    ArenaFrame,
    MocapRelay,
    MocapUnavailableError,
    connect_rig,
    heading_from_quaternion,
    load_mocap_config,
    project_to_arena,
    relay_frames,
    wrap_angle,
)
from cbfswarm.errors import ConfigError
from cbfswarm.wire import Pose, parse_robot_key, pose_key
from cbfswarm.wire.session import free_tcp_port, open_session

motioncapture = pytest.importorskip("motioncapture", reason="needs the mocap extra")

SEED = 20261213
DERANDOMIZED = settings(derandomize=True, max_examples=300, deadline=None)

# --------------------------------------------------------------------------------------
# Reference geometry: plain rotation matrices, built independently of the module.
# --------------------------------------------------------------------------------------


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Rodrigues' formula from the quaternion's axis and angle (not the w,x,y,z formula
    the module uses)."""
    q = q / np.linalg.norm(q)
    w, v = q[0], q[1:]
    s = np.linalg.norm(v)
    if s == 0.0:
        return np.eye(3)
    angle = 2.0 * math.atan2(s, w)
    k = v / s
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * kx @ kx


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle_quaternion(axis: int, angle: float) -> np.ndarray:
    q = np.zeros(4)
    q[0] = math.cos(angle / 2)
    q[1 + axis] = math.sin(angle / 2)
    return q


def quaternion_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def reference_pose(
    position: np.ndarray, q: np.ndarray, arena: ArenaFrame, offset: float
) -> tuple[float, float, float]:
    """Arena (x, y, heading) with a 4x4 homogeneous transform and rotation matrices."""
    axes = Y_UP_TO_Z_UP if arena.rig_up_axis == "y" else np.eye(3)
    rz_t = rot_z(arena.yaw_of_arena_in_rig_rad).T
    origin = np.array([*arena.origin_in_rig_m, 0.0])
    arena_from_rig = np.eye(4)
    arena_from_rig[:3, :3] = rz_t @ axes * arena.rig_unit_in_m
    arena_from_rig[:3, 3] = -rz_t @ origin
    p = arena_from_rig @ np.array([*position, 1.0])
    r = rz_t @ axes @ rotation_from_quaternion(q)
    return float(p[0]), float(p[1]), math.atan2(r[1, 0], r[0, 0]) + offset


def angle_diff(a: float, b: float) -> float:
    return abs(wrap_angle(a - b))


unit = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = st.tuples(unit, unit, unit, unit).filter(
    lambda q: math.sqrt(sum(v * v for v in q)) > 0.1
)
angles = st.floats(-math.pi, math.pi, allow_nan=False)
arenas = st.builds(
    ArenaFrame,
    rig_unit_in_m=st.sampled_from([1.0, 0.01, 0.001]),
    rig_up_axis=st.sampled_from(["z", "y"]),
    origin_in_rig_m=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    yaw_of_arena_in_rig_rad=st.floats(-7.0, 7.0),
)


# --------------------------------------------------------------------------------------
# Projection
# --------------------------------------------------------------------------------------


@DERANDOMIZED
@given(yaw=angles, pitch=st.floats(-1.5, 1.5), roll=angles, scale=st.floats(0.2, 5.0))
def test_heading_is_the_zyx_yaw_of_the_rotation(
    yaw: float, pitch: float, roll: float, scale: float
) -> None:
    q = quaternion_product(
        quaternion_product(axis_angle_quaternion(2, yaw), axis_angle_quaternion(1, pitch)),
        axis_angle_quaternion(0, roll),
    )
    rotation = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    assert np.allclose(rotation_from_quaternion(q), rotation, atol=1e-12)
    # Unnormalized and negated quaternions describe the same rotation.
    for candidate in (q, scale * q, -q):
        assert angle_diff(heading_from_quaternion(*candidate), yaw) < 1e-9


@DERANDOMIZED
@given(q=quaternions)
def test_heading_matches_the_rotation_matrix_for_any_quaternion(
    q: tuple[float, float, float, float],
) -> None:
    r = rotation_from_quaternion(np.array(q))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-6:
        return  # x axis (nearly) vertical: no heading
    heading = heading_from_quaternion(*q)
    assert -math.pi < heading <= math.pi
    assert angle_diff(heading, math.atan2(r[1, 0], r[0, 0])) < 1e-9


@DERANDOMIZED
@given(
    arena=arenas,
    position=st.tuples(st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-5000, 5000)),
    q=quaternions,
    offset=angles,
)
def test_projection_matches_homogeneous_transforms(
    arena: ArenaFrame,
    position: tuple[float, float, float],
    q: tuple[float, float, float, float],
    offset: float,
) -> None:
    pose = project_to_arena(position, q, arena, offset)
    axes = Y_UP_TO_Z_UP if arena.rig_up_axis == "y" else np.eye(3)
    forward = axes @ rotation_from_quaternion(np.array(q))[:, 0]
    if math.hypot(forward[0], forward[1]) < 1e-6:
        return
    assert pose is not None
    x, y, heading = reference_pose(np.array(position), np.array(q), arena, offset)
    assert pose.x_in_arena_m == pytest.approx(x, abs=1e-9, rel=1e-12)
    assert pose.y_in_arena_m == pytest.approx(y, abs=1e-9, rel=1e-12)
    assert -math.pi < pose.heading_in_arena_rad <= math.pi
    assert angle_diff(pose.heading_in_arena_rad, heading) < 1e-9


def test_projection_worked_examples() -> None:
    # Y-up rig, mm: a body 1 m along x, 2 m "into the room" (-z), 5 cm up, turned
    # +90 degrees about the rig's up (y) axis, faces the arena's +y.
    y_up = ArenaFrame(rig_unit_in_m=0.001, rig_up_axis="y")
    q = axis_angle_quaternion(1, math.pi / 2)
    pose = project_to_arena((1000.0, 50.0, -2000.0), q, y_up)
    assert pose is not None
    assert (pose.x_in_arena_m, pose.y_in_arena_m) == pytest.approx((1.0, 2.0))
    assert pose.heading_in_arena_rad == pytest.approx(math.pi / 2)
    # Arena origin at (1, 1) in the rig, arena x along the rig's y: rig (1, 2) is arena
    # (1, 0), and a body facing the rig's +y faces the arena's +x.
    turned = ArenaFrame(origin_in_rig_m=(1.0, 1.0), yaw_of_arena_in_rig_rad=math.pi / 2)
    pose = project_to_arena((1.0, 2.0, 0.0), axis_angle_quaternion(2, math.pi / 2), turned)
    assert pose is not None
    assert pose.x_in_arena_m == pytest.approx(1.0)
    assert pose.y_in_arena_m == pytest.approx(0.0, abs=1e-12)
    assert pose.heading_in_arena_rad == pytest.approx(0.0, abs=1e-12)


def test_a_vertical_x_axis_has_no_heading() -> None:
    assert math.isnan(heading_from_quaternion(*axis_angle_quaternion(1, -math.pi / 2)))
    assert math.isnan(heading_from_quaternion(0.0, 0.0, 0.0, 0.0))


@pytest.mark.parametrize(
    ("position", "q"),
    [
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)),  # zero quaternion
        ((0.0, 0.0, 0.0), tuple(axis_angle_quaternion(1, -math.pi / 2))),  # x axis up
        ((math.nan, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        ((0.0, math.inf, 0.0), (1.0, 0.0, 0.0, 0.0)),
        ((0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 0.0)),
    ],
)
def test_projection_refuses_what_has_no_planar_pose(
    position: tuple[float, float, float], q: tuple[float, ...]
) -> None:
    assert project_to_arena(position, q, ArenaFrame()) is None


# --------------------------------------------------------------------------------------
# Bodies files
# --------------------------------------------------------------------------------------


GOOD_FILE = """\
frame = "arena"
[arena]
units = "mm"
up_axis = "y"
origin_m = [0.5, -0.25]
yaw_rad = 0.3
[[body]]
name = "duckie 01"
robot = "db1"
heading_offset_rad = -0.1
[[body]]
name = "duckie02"
robot = "db2"
"""


def test_a_bodies_file_loads_into_typed_config(tmp_path: Path) -> None:
    path = tmp_path / "bodies.toml"
    path.write_text(GOOD_FILE)
    config = load_mocap_config(path)
    assert config.frame == "arena"
    assert config.arena == ArenaFrame(0.001, "y", (0.5, -0.25), 0.3)
    assert config.robot_ids == ("db1", "db2")
    assert config.by_body_name["duckie 01"].heading_offset_rad == -0.1
    assert config.by_body_name["duckie02"].heading_offset_rad == 0.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[[body]]\nname = 'a'\n", "robot must be an id"),
        ("[[body]]\nname = 'a'\nrobot = 'sim'\n", "robot must be an id"),
        ("[[body]]\nname = 'a'\nrobot = 'db/1'\n", "robot must be an id"),
        ("[[body]]\nrobot = 'db1'\n", "name must be a non-empty string"),
        ("[arena]\nunits = 'm'\n", "at least one [[body]]"),
        ("[[body]]\nname='a'\nrobot='r1'\n[[body]]\nname='a'\nrobot='r2'\n", "duplicate body"),
        ("[[body]]\nname='a'\nrobot='r1'\n[[body]]\nname='b'\nrobot='r1'\n", "already mapped"),
        ("[arena]\nunits = 'inch'\n[[body]]\nname='a'\nrobot='r1'\n", "units must be one of"),
        ("[arena]\nup_axis = 'x'\n[[body]]\nname='a'\nrobot='r1'\n", "up_axis"),
        ("[arena]\norigin_m = [1, 2, 3]\n[[body]]\nname='a'\nrobot='r1'\n", "origin_m"),
        ("[arena]\nyaw_rad = nan\n[[body]]\nname='a'\nrobot='r1'\n", "yaw_rad"),
        ("[arena]\nyaw_rad = true\n[[body]]\nname='a'\nrobot='r1'\n", "yaw_rad"),
        ("[arena]\nyaw = 1.0\n[[body]]\nname='a'\nrobot='r1'\n", "unknown keys ['yaw']"),
        ("[[body]]\nname='a'\nrobot='r1'\nid='x'\n", "unknown keys ['id']"),
        ("[[body]]\nname='a'\nrobot='r1'\nheading_offset_rad='0'\n", "heading_offset_rad"),
        ("frame = 'a b'\n[[body]]\nname='a'\nrobot='r1'\n", "frame must match"),
        ("robots = 1\n", "unknown keys ['robots']"),
        ("[[body]\n", "not valid TOML"),
    ],
)
def test_bad_bodies_files_give_clear_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bodies.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as caught:
        load_mocap_config(path)
    assert message in str(caught.value)
    assert str(path) in str(caught.value)


def test_a_missing_bodies_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_mocap_config(tmp_path / "nope.toml")


def test_bad_rig_options_are_caught_before_the_backend() -> None:
    with pytest.raises(ConfigError, match="NAME"):
        connect_rig("mock", None, {"rigid_bodies": "a(1,2,3,1,0,0)"})
    with pytest.raises(ConfigError, match="frequency"):
        connect_rig("mock", None, {"frequency": "0"})
    with pytest.raises(ConfigError, match="unknown motion-capture system 'nope'"):
        connect_rig("nope", "localhost")


def test_without_the_package_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "motioncapture", None)
    with pytest.raises(MocapUnavailableError, match=r"pip install 'cbfswarm\[mocap\]'"):
        connect_rig("mock", None)


# --------------------------------------------------------------------------------------
# The mock rig through the relay to a real subscriber
# --------------------------------------------------------------------------------------


@dataclass
class MockBody:
    name: str
    position: tuple[float, float, float]
    q: tuple[float, float, float, float]

    def spec(self) -> str:
        numbers = ",".join(f"{v:.6f}" for v in (*self.position, *self.q))
        return f"{self.name}({numbers})"


def random_bodies(rng: np.random.Generator, names: list[str]) -> list[MockBody]:
    bodies = []
    for name in names:
        # Rounded as the spec string writes them (mm; the quaternion is left a hair
        # off unit norm, which the projection must not mind).
        position = np.round(rng.uniform(-3000.0, 3000.0, size=3), 6)
        q = rng.normal(size=4)
        q = np.round(q / np.linalg.norm(q), 6)
        bodies.append(MockBody(name, tuple(position), tuple(q)))  # type: ignore[arg-type]
    return bodies


class PoseCollector:
    """Every pose sample with its key, in arrival order."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, Pose]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        pose = Pose.decode(sample.payload.to_bytes())
        with self._cond:
            self.samples.append((str(sample.key_expr), pose))
            self._cond.notify_all()

    def wait_for(self, robots: set[str], count: int, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                got = {r: sum(p.robot == r for _, p in self.samples) for r in robots}
                if all(n >= count for n in got.values()):
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"wanted {count} poses per robot, got {got}")
                self._cond.wait(left)

    def by_robot(self) -> dict[str, list[tuple[str, Pose]]]:
        with self._cond:
            out: dict[str, list[tuple[str, Pose]]] = {}
            for key, pose in self.samples:
                out.setdefault(pose.robot, []).append((key, pose))
            return out


def test_mock_rig_poses_arrive_on_the_robots_keys_projected(
    tmp_path: Path, sessions: tuple[zenoh.Session, zenoh.Session]
) -> None:
    rng = np.random.default_rng(SEED)
    relay_session, listener = sessions
    bodies = random_bodies(rng, ["duckie01", "duckie02", "duckie03", "wand"])
    (tmp_path / "bodies.toml").write_text(
        "[arena]\nunits = 'mm'\norigin_m = [0.4, -0.3]\nyaw_rad = 0.7\n"
        "[[body]]\nname = 'duckie01'\nrobot = 'db1'\nheading_offset_rad = 0.25\n"
        "[[body]]\nname = 'duckie02'\nrobot = 'db2'\n"
        "[[body]]\nname = 'duckie03'\nrobot = 'db3'\n"
        "[[body]]\nname = 'duckie04'\nrobot = 'db4'\n"  # configured, not tracked
    )
    config = load_mocap_config(tmp_path / "bodies.toml")
    rate_hz = 100
    rig = connect_rig(
        "mock",
        None,
        {"rigid_bodies": ";".join(b.spec() for b in bodies), "frequency": str(rate_hz)},
    )
    reported = {
        name: (np.array(b.position, dtype=np.float64), b.rotation)
        for name, b in rig.rigidBodies.items()
    }
    assert set(reported) == {b.name for b in bodies}

    collector = PoseCollector()
    subscriber = listener.declare_subscriber(pose_key("lab", "*"), collector)
    stop = threading.Event()
    with MocapRelay(relay_session, "lab", config) as relay:
        worker = threading.Thread(target=relay_frames, args=(rig, relay, stop), daemon=True)
        worker.start()
        try:
            collector.wait_for({"db1", "db2", "db3"}, 30)
        finally:
            stop.set()
            worker.join(5.0)
        assert not worker.is_alive()
        counters = relay.counters
    # No wait for samples still in flight: what is checked below holds for any prefix of
    # the stream (at least the 30 per robot awaited above, at most one per frame).
    subscriber.undeclare()

    # Counts: every frame had three mapped bodies, one missing and one unknown.
    frames = counters.frames
    assert frames >= 30
    assert counters.poses_published == 3 * frames
    assert counters.published_by_robot == {"db1": frames, "db2": frames, "db3": frames, "db4": 0}
    assert counters.bodies_missing == frames
    assert counters.unknown_bodies_ignored == frames
    assert counters.non_finite_dropped == counters.degenerate_dropped == 0
    rate = counters.measured_rate_hz
    print(f"mock rig at {rate_hz} Hz: relay measured {rate:.1f} Hz over {frames} frames")

    received = collector.by_robot()
    assert set(received) == {"db1", "db2", "db3"}  # nothing for db4, nothing for the wand
    offsets = {b.robot: b.heading_offset_rad for b in config.bodies}
    names = {b.robot: b.body_name for b in config.bodies}
    for robot, samples in received.items():
        assert 30 <= len(samples) <= frames
        stamps = [pose.stamp_s for _, pose in samples]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # in order
        position, rotation = reported[names[robot]]
        q = np.array([rotation.w, rotation.x, rotation.y, rotation.z], dtype=np.float64)
        x, y, heading = reference_pose(position, q, config.arena, offsets[robot])
        for key, pose in samples:
            assert parse_robot_key(key) == ("lab", robot, "pose")
            assert (pose.source, pose.frame, pose.tick) == ("mocap", "world", None)
            assert pose.x_m == pytest.approx(x, abs=1e-9)
            assert pose.y_m == pytest.approx(y, abs=1e-9)
            assert angle_diff(pose.theta_rad, heading) < 1e-9
    # One stamp per frame, shared by the robots of that frame.
    stamp_sets = [{p.stamp_s for _, p in received[r]} for r in received]
    assert len(set.union(*stamp_sets)) <= frames


def test_bad_samples_from_the_rig_are_dropped_and_counted(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    # The real mock backend, given bodies the CLI would refuse: NaN, a zero quaternion.
    rig = motioncapture.connect(
        "mock",
        {
            "rigid_bodies": "ok(1,2,0,1,0,0,0);bad(nan,0,0,1,0,0,0);flat(0,0,0,0,0,0,0)",
            "frequency": "200",
        },
    )
    (tmp_path / "bodies.toml").write_text(
        "[[body]]\nname='ok'\nrobot='r1'\n[[body]]\nname='bad'\nrobot='r2'\n"
        "[[body]]\nname='flat'\nrobot='r3'\n"
    )
    config = load_mocap_config(tmp_path / "bodies.toml")
    with MocapRelay(sessions[0], "lab", config) as relay:
        counters = relay_frames(rig, relay, threading.Event(), max_frames=5)
    assert counters.frames == 5
    assert counters.published_by_robot == {"r1": 5, "r2": 0, "r3": 0}
    assert counters.non_finite_dropped == 5
    assert counters.degenerate_dropped == 5


# --------------------------------------------------------------------------------------
# The CLI
# --------------------------------------------------------------------------------------


def test_cli_errors_are_clear(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[[body]]\nname = 'a'\nrobot = 'r 1'\n")
    assert main(["mocap", "--system", "mock", "--bodies", str(bad)]) == 2
    assert "robot must be an id" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text(GOOD_FILE)
    assert main(["mocap", "--system", "vicon", "--bodies", str(good)]) == 2
    assert "--host is required" in capsys.readouterr().err
    argv = ["mocap", "--system", "mock", "--bodies", str(good), "--rig-option", "frequency=0"]
    assert main(argv) == 2
    assert "frequency must be an integer" in capsys.readouterr().err


def test_cli_mocap_process_publishes_and_stops_on_sigterm(tmp_path: Path) -> None:
    rng = np.random.default_rng(SEED + 1)
    bodies = random_bodies(rng, ["duckie01", "duckie02"])
    (tmp_path / "bodies.toml").write_text(
        "[arena]\nunits = 'mm'\n"
        "[[body]]\nname = 'duckie01'\nrobot = 'db1'\n[[body]]\nname = 'duckie02'\nrobot = 'db2'\n"
    )
    report = tmp_path / "report.json"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    argv = [
        sys.executable,
        "-m",
        "cbfswarm",
        "mocap",
        "--system",
        "mock",
        "--bodies",
        str(tmp_path / "bodies.toml"),
        "--swarm",
        "lab",
        "--rig-option",
        "rigid_bodies=" + ";".join(b.spec() for b in bodies),
        "--rig-option",
        "frequency=50",
        "--listen",
        endpoint,
        "--report",
        str(report),
        "--stats-period",
        "0",
    ]
    log_path = tmp_path / "mocap.log"
    with log_path.open("w") as log_file:
        proc = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT)
    session: zenoh.Session | None = None
    try:
        session = open_session(connect=[endpoint])
        collector = PoseCollector()
        subscriber = session.declare_subscriber(pose_key("lab", "*"), collector)
        collector.wait_for({"db1", "db2"}, 10, timeout_s=60.0)
        subscriber.undeclare()
        os.kill(proc.pid, signal.SIGTERM)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        if session is not None:
            session.close()
    output = log_path.read_text()
    assert code == 0, output
    assert "stopped" in output
    data: dict[str, Any] = json.loads(report.read_text())
    assert data["frames"] >= 10
    assert data["published_by_robot"]["db1"] == data["published_by_robot"]["db2"] == data["frames"]
    print(f"cbfswarm mocap at 50 Hz measured {data['measured_rate_hz']:.1f} Hz")
    received = collector.by_robot()
    for body, robot in ((bodies[0], "db1"), (bodies[1], "db2")):
        q = np.array(body.q, dtype=np.float32).astype(np.float64)
        position = np.array(body.position, dtype=np.float32).astype(np.float64)
        x, y, heading = reference_pose(position, q, ArenaFrame(rig_unit_in_m=0.001), 0.0)
        pose = received[robot][-1][1]
        assert pose.x_m == pytest.approx(x, abs=1e-6)
        assert pose.y_m == pytest.approx(y, abs=1e-6)
        assert angle_diff(pose.theta_rad, heading) < 1e-6
