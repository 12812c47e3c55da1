"""Goal issuer, coordinator and their CLI wiring against a fake agent on real Zenoh sessions.

Two peer sessions on loopback (multicast off, ``module_sessions`` of tests/conftest.py):
the one under test and the fake agent's. Every test uses its own swarm id (the
``swarm`` fixture), so the module can share one pair of sessions.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from cbfswarm.cli import coordinator as coordinator_cli
from cbfswarm.cli import goto as goto_cli
from cbfswarm.cli.coordinator import plan_from_scenario
from cbfswarm.coordinator.goals import GoalIssuer
from cbfswarm.coordinator.process import Coordinator, Progress
from cbfswarm.coordinator.waypoints import load_waypoints
from cbfswarm.errors import ConfigError, InvalidParameterError
from cbfswarm.sim.scenarios import head_on
from cbfswarm.wire import Goal, GoalAck, Pose, goal_ack_key, goal_key, pose_key

RETRY_S = 0.15


# --------------------------------------------------------------------------------------
# Sessions and the fake agent
# --------------------------------------------------------------------------------------


@pytest.fixture
def session(module_sessions: tuple[zenoh.Session, zenoh.Session]) -> zenoh.Session:
    """The session under test."""
    return module_sessions[0]


@pytest.fixture
def agent_session(module_sessions: tuple[zenoh.Session, zenoh.Session]) -> zenoh.Session:
    """The fake agent's session (another peer)."""
    return module_sessions[1]


class FakeAgent:
    """Acks goals like an agent and, for robots given a start, moves and publishes poses.

    Accepts every goal inside ``box`` (xmin, ymin, xmax, ymax), rejects the others with
    "outside the arena". With ``drop_first`` the first goal of each robot is ignored, as
    if it were lost. Robots in ``frozen`` publish poses but never move.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        *,
        starts: dict[str, tuple[float, float]] | None = None,
        box: tuple[float, float, float, float] | None = None,
        drop_first: bool = False,
        frozen: frozenset[str] = frozenset(),
        speed_mps: float = 3.0,
        period_s: float = 0.02,
    ) -> None:
        self.session = session
        self.swarm = swarm
        self.box = box
        self.drop_first = drop_first
        self.frozen = frozen
        self.speed_mps = speed_mps
        self.period_s = period_s
        self.lock = threading.Lock()
        self.received: list[Goal] = []
        self.dropped: set[str] = set()
        self.positions = {robot: list(xy) for robot, xy in (starts or {}).items()}
        self.targets: dict[str, tuple[float, float]] = {}
        self.stop = threading.Event()
        self.subscriber = session.declare_subscriber(goal_key(swarm, "*"), self.on_goal)
        self.thread = threading.Thread(target=self.publish_poses, daemon=True)
        self.thread.start()

    def on_goal(self, sample: zenoh.Sample) -> None:
        goal = Goal.decode(sample.payload.to_bytes())
        with self.lock:
            self.received.append(goal)
            if self.drop_first and goal.robot not in self.dropped:
                self.dropped.add(goal.robot)
                return
        accepted = self.box is None or (
            self.box[0] <= goal.x_m <= self.box[2] and self.box[1] <= goal.y_m <= self.box[3]
        )
        if accepted:
            with self.lock:
                self.targets[goal.robot] = (goal.x_m, goal.y_m)
        ack = GoalAck(
            goal.robot,
            accepted,
            "" if accepted else "outside the arena",
            time.time(),
            goal.issuer,
            goal.stamp_s,
        )
        self.session.put(goal_ack_key(self.swarm, goal.robot), ack.encode())

    def publish_poses(self) -> None:
        step_m = self.speed_mps * self.period_s
        while not self.stop.wait(self.period_s):
            with self.lock:
                for robot, position in self.positions.items():
                    target = self.targets.get(robot)
                    if target is not None and robot not in self.frozen:
                        dx, dy = target[0] - position[0], target[1] - position[1]
                        distance = math.hypot(dx, dy)
                        scale = 1.0 if distance <= step_m else step_m / distance
                        position[0] += scale * dx
                        position[1] += scale * dy
                poses = [
                    Pose(robot, time.time(), "world", x, y, 0.0, "sim")
                    for robot, (x, y) in self.positions.items()
                ]
            for pose in poses:
                self.session.put(pose_key(self.swarm, pose.robot), pose.encode())

    def goals_for(self, robot: str) -> list[Goal]:
        with self.lock:
            return [goal for goal in self.received if goal.robot == robot]

    def distinct_targets(self, robot: str) -> list[tuple[float, float]]:
        """Goals received for ``robot`` in order, retries collapsed."""
        seen: list[tuple[float, float]] = []
        stamps: set[float] = set()
        for goal in self.goals_for(robot):
            if goal.stamp_s not in stamps:
                stamps.add(goal.stamp_s)
                seen.append((goal.x_m, goal.y_m))
        return seen

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.subscriber.undeclare()


@pytest.fixture
def make_agent(agent_session: zenoh.Session, swarm: str) -> Iterator[type[FakeAgent]]:
    agents: list[FakeAgent] = []

    def factory(**kwargs: object) -> FakeAgent:
        agent = FakeAgent(agent_session, swarm, **kwargs)  # type: ignore[arg-type]
        agents.append(agent)
        return agent

    yield factory  # type: ignore[misc]
    for agent in agents:
        agent.close()


# --------------------------------------------------------------------------------------
# GoalIssuer
# --------------------------------------------------------------------------------------


def test_goal_is_republished_until_acked(session, swarm, make_agent) -> None:
    agent = make_agent(drop_first=True)
    with GoalIssuer(session, swarm, retry_s=RETRY_S) as issuer:
        goal = issuer.send("r1", 1.0, 0.5, heading_rad=0.25)
        assert goal == Goal("r1", 1.0, 0.5, 0.25, goal.stamp_s, "coordinator")
        ack = issuer.wait("r1", timeout_s=5.0)
        assert ack is not None and ack.accepted
        assert ack.goal_stamp_s == goal.stamp_s and ack.issuer == "coordinator"
        assert issuer.attempts("r1") >= 2
        received = agent.goals_for("r1")
        assert len(received) >= 2 and {g.stamp_s for g in received} == {goal.stamp_s}
        attempts = issuer.attempts("r1")
        # Nothing to wait for: a re-send would come within one retry period, so watch
        # for three (a loaded machine can only delay a re-send, never hide it for good).
        time.sleep(3 * RETRY_S)
        assert issuer.attempts("r1") == attempts, "an acked goal must not be re-sent"
        assert issuer.ack("r1") == ack and issuer.goal("r1") == goal


def test_rejection_is_reported_not_retried(session, swarm, make_agent) -> None:
    make_agent(box=(-1.0, -1.0, 1.0, 1.0))
    with GoalIssuer(session, swarm, retry_s=RETRY_S) as issuer:
        issuer.send("r2", 5.0, 0.0)
        ack = issuer.wait("r2", timeout_s=5.0)
        assert ack is not None and not ack.accepted and ack.reason == "outside the arena"
        attempts = issuer.attempts("r2")
        time.sleep(3 * RETRY_S)  # a window for a re-send that must not come (see above)
        assert issuer.attempts("r2") == attempts


def test_new_goal_supersedes_the_old_one(session, swarm, make_agent) -> None:
    make_agent()
    with GoalIssuer(session, swarm, retry_s=RETRY_S) as issuer:
        first = issuer.send("r1", 0.1, 0.1)
        second = issuer.send("r1", 0.2, 0.2)
        assert second.stamp_s > first.stamp_s
        ack = issuer.wait("r1", timeout_s=5.0)
        assert ack is not None and ack.goal_stamp_s == second.stamp_s


def test_foreign_and_garbage_acks_are_dropped(session, agent_session, swarm) -> None:
    with GoalIssuer(session, swarm, retry_s=RETRY_S) as issuer:
        goal = issuer.send("r1", 0.0, 0.0)
        key = goal_ack_key(swarm, "r1")
        foreign = GoalAck("r1", True, "", time.time(), "someone_else", goal.stamp_s)
        stale = GoalAck("r1", True, "", time.time(), "coordinator", goal.stamp_s + 1.0)
        deadline = time.monotonic() + 5.0
        while (issuer.decode_errors < 1 or issuer.ignored_acks < 2) and (
            time.monotonic() < deadline
        ):
            agent_session.put(key, b"\xc1 not msgpack")
            agent_session.put(key, foreign.encode())
            agent_session.put(key, stale.encode())
            time.sleep(0.05)
        assert issuer.decode_errors >= 1 and issuer.ignored_acks >= 2
        assert issuer.ack("r1") is None
        assert issuer.wait("r1", timeout_s=0.05) is None


def test_issuer_validates_and_leaves_the_session_open(session, swarm) -> None:
    with pytest.raises(InvalidParameterError):
        GoalIssuer(session, "bad/swarm")
    with pytest.raises(InvalidParameterError):
        GoalIssuer(session, swarm, retry_s=0.0)
    issuer = GoalIssuer(session, swarm, retry_s=RETRY_S)
    try:
        for robot in ("*", "sim", "a/b"):
            with pytest.raises(InvalidParameterError):
                issuer.send(robot, 0.0, 0.0)
        with pytest.raises(InvalidParameterError):
            issuer.send("r1", math.nan, 0.0)
        with pytest.raises(InvalidParameterError):
            issuer.wait("never_sent", 0.01)
    finally:
        issuer.close()
    issuer.close()  # idempotent
    assert not session.is_closed()
    with pytest.raises(RuntimeError):
        issuer.send("r1", 0.0, 0.0)


# --------------------------------------------------------------------------------------
# Coordinator
# --------------------------------------------------------------------------------------


def test_coordinator_walks_robots_through_waypoints(session, swarm, make_agent) -> None:
    plan = {
        "r1": [(0.5, 0.0), (0.5, 0.5), (0.0, 0.5)],
        "r2": [(-0.5, 0.0)],
    }
    agent = make_agent(starts={"r1": (0.0, 0.0), "r2": (0.0, -0.3)}, drop_first=True)
    progress: list[Progress] = []
    with Coordinator(session, swarm, plan, tolerance_m=0.02, retry_s=RETRY_S) as coordinator:
        report = coordinator.run(timeout_s=10.0, on_progress=progress.append)
    assert report.outcome == "completed" and report.completed
    assert report.at_goal == ("r1", "r2") and report.all_at_goal
    assert dict(report.waypoint_index) == {"r1": 2, "r2": 0}
    assert dict(report.waypoint_count) == {"r1": 3, "r2": 1}
    assert report.rejected == () and report.decode_errors == 0
    assert agent.distinct_targets("r1") == plan["r1"]
    assert agent.distinct_targets("r2") == plan["r2"]
    indexes = [p.waypoint_index["r1"] for p in progress]
    assert indexes == sorted(indexes) and indexes[-1] == 2
    assert progress[-1].n_at_goal == 2
    assert report.describe().startswith("robots at goal 2/2, t=")
    assert not session.is_closed()


def test_robot_already_at_its_waypoints_skips_them(session, swarm, make_agent) -> None:
    agent = make_agent(starts={"r1": (0.0, 0.0)})
    plan = {"r1": [(0.0, 0.0), (0.01, 0.0), (0.3, 0.0)]}
    with Coordinator(session, swarm, plan, tolerance_m=0.05, retry_s=RETRY_S) as coordinator:
        report = coordinator.run(timeout_s=10.0)
    assert report.completed
    assert agent.distinct_targets("r1")[-1] == (0.3, 0.0)


def test_coordinator_reports_rejected_goals(session, swarm, make_agent) -> None:
    make_agent(starts={"r1": (0.0, 0.0), "r2": (0.0, 0.0)}, box=(-1.0, -1.0, 1.0, 1.0))
    plan = {"r1": [(0.5, 0.0), (3.0, 0.0)], "r2": [(0.0, 0.5)]}
    with Coordinator(session, swarm, plan, retry_s=RETRY_S) as coordinator:
        report = coordinator.run(timeout_s=10.0)
    assert report.outcome == "rejected" and not report.completed
    assert report.at_goal == ("r2",)
    (rejected,) = report.rejected
    assert (rejected.robot, rejected.waypoint_index) == ("r1", 1)
    assert (rejected.x_m, rejected.y_m, rejected.reason) == (3.0, 0.0, "outside the arena")


def test_coordinator_timeout_and_stop(session, agent_session, swarm, make_agent) -> None:
    make_agent(starts={"r1": (0.0, 0.0)}, frozen=frozenset({"r1"}))
    plan = {"r1": [(1.0, 1.0)]}
    with Coordinator(session, swarm, plan, retry_s=RETRY_S) as coordinator:
        started = time.monotonic()
        report = coordinator.run(timeout_s=0.6)
        # It ends at its timeout. The robot is frozen, so a run that ignored the timeout
        # would never end: the upper bound only needs to be finite, and leaves a loaded
        # machine 10 s of slack (it was 1.4 s).
        assert 0.5 <= time.monotonic() - started < 0.6 + 10.0
        assert report.outcome == "timeout" and report.at_goal == ()
        assert report.elapsed_s >= 0.6
        with pytest.raises(RuntimeError):
            coordinator.run()
    # Garbage and mismatched poses are counted and dropped; `stop` ends the run.
    key = pose_key(swarm, "r1")
    stop = threading.Event()
    with Coordinator(session, swarm, plan, retry_s=RETRY_S) as coordinator:
        threading.Timer(0.3, stop.set).start()
        deadline = time.monotonic() + 5.0
        while coordinator.decode_errors + coordinator.dropped_poses < 2:
            agent_session.put(key, b"garbage")
            agent_session.put(key, Pose("r9", time.time(), "world", 1, 1, 0, "sim").encode())
            time.sleep(0.05)
            assert time.monotonic() < deadline
        report = coordinator.run(stop=stop, timeout_s=10.0)
    assert report.outcome == "stopped"
    assert report.decode_errors >= 1


def test_coordinator_validates_its_plan(session, swarm) -> None:
    plans: list[dict[str, list[tuple[float, float]]]] = [
        {},
        {"r1": []},
        {"*": [(0.0, 0.0)]},
        {"sim": [(0.0, 0.0)]},
        {"r1": [(math.inf, 0.0)]},
    ]
    for plan in plans:
        with pytest.raises(InvalidParameterError):
            Coordinator(session, swarm, plan)
    with pytest.raises(InvalidParameterError):
        Coordinator(session, swarm, {"r1": [(0.0, 0.0)]}, tolerance_m=0.0)


# --------------------------------------------------------------------------------------
# Plans
# --------------------------------------------------------------------------------------


def test_plan_from_scenario() -> None:
    scenario = head_on(distance_m=2.0)
    assert plan_from_scenario(scenario) == {"r0": [(1.0, 0.0)], "r1": [(-1.0, 0.0)]}


def test_load_waypoints(tmp_path: Path) -> None:
    path = tmp_path / "plan.toml"
    path.write_text(
        "tolerance = 0.1\n"
        '[[robot]]\nid = "db1"\nwaypoints = [[0, 0.5], [1.0, -2]]\n'
        '[[robot]]\nid = "db2"\nwaypoints = [[3, 4]]\n'
    )
    waypoints = load_waypoints(path)
    assert waypoints.plan == {"db1": [(0.0, 0.5), (1.0, -2.0)], "db2": [(3.0, 4.0)]}
    assert waypoints.tolerance_m == 0.1
    path.write_text('[[robot]]\nid = "a"\nwaypoints = [[1, 1]]\n')
    assert load_waypoints(path).tolerance_m is None


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("robot = [", "not valid TOML"),
        ("tolerance = 0.1\n", "at least one [[robot]]"),
        ('speed = 1\n[[robot]]\nid = "a"\nwaypoints = [[1, 1]]\n', "unknown keys ['speed']"),
        ('tolerance = -1\n[[robot]]\nid = "a"\nwaypoints = [[1, 1]]\n', "tolerance"),
        ('tolerance = true\n[[robot]]\nid = "a"\nwaypoints = [[1, 1]]\n', "tolerance"),
        ("[[robot]]\nwaypoints = [[1, 1]]\n", "id must be"),
        ('[[robot]]\nid = "a/b"\nwaypoints = [[1, 1]]\n', "id must be"),
        ('[[robot]]\nid = "sim"\nwaypoints = [[1, 1]]\n', "id must be"),
        ('[[robot]]\nid = "a"\n', "waypoints must be"),
        ('[[robot]]\nid = "a"\nwaypoints = []\n', "waypoints must be"),
        ('[[robot]]\nid = "a"\nwaypoints = [[1, 1], [2]]\n', "waypoint #1 must be [x, y]"),
        ('[[robot]]\nid = "a"\nwaypoints = [[1, "x"]]\n', "waypoint #0"),
        ('[[robot]]\nid = "a"\nwaypoints = [[1, nan]]\n', "waypoint #0"),
        ('[[robot]]\nid = "a"\nwaypoints = [[true, 1]]\n', "waypoint #0"),
        ('[[robot]]\nid = "a"\nwaypoints = [[1, 1]]\nspeed = 2\n', "unknown keys ['speed']"),
        (
            '[[robot]]\nid = "a"\nwaypoints = [[1, 1]]\n'
            '[[robot]]\nid = "a"\nwaypoints = [[0, 0]]\n',
            "duplicate id 'a'",
        ),
    ],
)
def test_load_waypoints_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as error:
        load_waypoints(path)
    assert message in str(error.value) and str(path) in str(error.value)


def test_load_waypoints_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_waypoints(tmp_path / "nope.toml")


# --------------------------------------------------------------------------------------
# CLI wiring
# --------------------------------------------------------------------------------------


def coordinator_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    coordinator_cli.add_arguments(parser)
    return parser.parse_args(argv)


def goto_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    goto_cli.add_arguments(parser)
    return parser.parse_args(argv)


def test_coordinator_arguments_defaults() -> None:
    args = coordinator_args()
    assert (args.swarm, args.waypoints, args.tolerance, args.timeout, args.quiet) == (
        "swarm",
        None,
        None,
        None,
        False,
    )
    with pytest.raises(SystemExit):
        coordinator_args("--tolerance", "-1")


def test_run_coordinator_with_waypoint_file(
    session, swarm, make_agent, tmp_path: Path, capsys
) -> None:
    make_agent(starts={"a": (0.0, 0.0), "b": (1.0, 0.0)})
    path = tmp_path / "plan.toml"
    path.write_text(
        "tolerance = 0.03\n"
        '[[robot]]\nid = "a"\nwaypoints = [[0.3, 0.0], [0.3, 0.3]]\n'
        '[[robot]]\nid = "b"\nwaypoints = [[1.0, 0.4]]\n'
    )
    args = coordinator_args("--swarm", swarm, "--waypoints", str(path), "--timeout", "10")
    assert coordinator_cli.coordinate(args, head_on(), session) == 0
    out = capsys.readouterr().out
    assert "robots at goal 0/2, t=0.0 s" in out
    assert "all 2 robots reached their last waypoint" in out


def test_run_coordinator_with_scenario_quiet(session, swarm, make_agent, capsys) -> None:
    scenario = head_on(distance_m=1.0)
    make_agent(starts={"r0": (-0.5, 0.0), "r1": (0.5, 0.0)})
    args = coordinator_args("--swarm", swarm, "--timeout", "10", "--quiet")
    assert coordinator_cli.coordinate(args, scenario, session) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


def test_run_coordinator_failures(session, swarm, make_agent, capsys) -> None:
    make_agent(starts={"r0": (-0.5, 0.0), "r1": (0.5, 0.0)}, box=(-0.6, -1.0, 0.0, 1.0))
    args = coordinator_args("--swarm", swarm, "--timeout", "10")
    assert coordinator_cli.coordinate(args, head_on(distance_m=1.0), session) == 1
    err = capsys.readouterr().err
    assert "r0 rejected waypoint 1/1 (0.50, 0.00): outside the arena" in err

    args = coordinator_args("--swarm", f"{swarm}x", "--timeout", "0.3", "--quiet")
    assert coordinator_cli.coordinate(args, head_on(), session) == 1
    err = capsys.readouterr().err
    assert "timeout after" in err and "robots at goal 0/2" in err

    with pytest.raises(ConfigError):
        coordinator_cli.coordinate(coordinator_args(), None, session)


def test_goto_exit_codes(session, swarm, make_agent, capsys) -> None:
    make_agent(box=(-1.0, -1.0, 1.0, 1.0))
    assert goto_cli.send_goal(goto_args("r3", "1", "0.5", "--swarm", swarm), session) == 0
    assert capsys.readouterr().out.strip() == "r3 accepted goal (1.00, 0.50)"

    assert (
        goto_cli.send_goal(goto_args("r3", "2", "0", "--swarm", swarm, "--heading", "1.5"), session)
        == 1
    )
    assert capsys.readouterr().err.strip() == "r3 rejected goal (2.00, 0.00): outside the arena"

    args = goto_args("r3", "0", "0", "--swarm", f"{swarm}x", "--timeout", "0.3")
    assert args.heading is None
    assert goto_cli.send_goal(args, session) == 2
    err = capsys.readouterr().err
    # No agent of that swarm at all: it says so, and what to check.
    assert f"no agent of swarm '{swarm}x' is reachable within 0.3 s" in err
    assert "--swarm and --connect" in err
    assert not session.is_closed()


def test_goto_arguments() -> None:
    args = goto_args("db1", "-1.5", "2")
    assert (args.robot, args.x, args.y, args.heading, args.swarm, args.timeout) == (
        "db1",
        -1.5,
        2.0,
        None,
        "swarm",
        5.0,
    )
    with pytest.raises(SystemExit):
        goto_args("db1", "nan", "0")


def test_tolerance_precedence(session, swarm, tmp_path: Path) -> None:
    tolerance_of = coordinator_cli.tolerance_of
    args = coordinator_args()
    assert tolerance_of(args, None) == 0.05
    assert tolerance_of(args, 0.2) == 0.2
    args.goal_tolerance_m = 0.1
    assert tolerance_of(args, 0.2) == 0.1
    args = coordinator_args("--tolerance", "0.3")
    args.goal_tolerance_m = 0.1
    assert tolerance_of(args, 0.2) == 0.3
