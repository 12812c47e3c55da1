"""The secured Zenoh profile over real TLS sessions on loopback.

Every "not delivered" check is made against a barrier: after the forbidden messages,
the *same* session publishes something it is allowed to, and the test waits for that.
The router handles one link's messages in order and forwards over one link per client
in order, so once the barrier has arrived, a forbidden message that the router let
through would have arrived before it. Before the forbidden messages, each session also
gets one allowed message through, so its subscriptions are known and the check is not
vacuous.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh

from cbfswarm import wire
from cbfswarm.agent.runtime import Agent, AgentOptions
from cbfswarm.cli import main
from cbfswarm.errors import ConfigError, SessionError
from cbfswarm.sim.runner import SimConfig
from cbfswarm.wire.security import (
    SecurityProfile,
    access_control,
    agent_user,
    init_profile,
    load_profile,
)
from cbfswarm.wire.session import free_tcp_port, open_session

SWARM = "sec"
ROBOTS = ("r0", "r1")
PREFIX = f"cbfswarm/{SWARM}"
WAIT_S = 10.0


# ------------------------------------------------------------------ helpers
class Recorder:
    """Every sample a subscriber got: (key, payload, kind), with waiting."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes, zenoh.SampleKind]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), sample.kind))
            self._cond.notify_all()

    def has(self, key: str, payload: bytes | None = None, kind: Any = None) -> bool:
        with self._cond:
            return any(
                k == key and (payload is None or p == payload) and (kind is None or s == kind)
                for k, p, s in self.samples
            )

    def wait(self, key: str, payload: bytes | None = None, kind: Any = None) -> None:
        deadline = time.monotonic() + WAIT_S
        with self._cond:
            while not self.has(key, payload, kind):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"{key} {payload!r} not received in {WAIT_S} s; got {self.samples}"
                    )
                self._cond.wait(min(left, 0.1))

    def payloads(self) -> list[bytes]:
        with self._cond:
            return [p for _, p, _ in self.samples]

    def received_keys(self) -> list[str]:
        with self._cond:
            return [k for k, _, _ in self.samples]


def put_until_received(session: zenoh.Session, key: str, payload: bytes, rec: Recorder) -> None:
    """Put until ``rec`` has it (a route is ready once its subscription propagated)."""
    deadline = time.monotonic() + WAIT_S
    while not rec.has(key, payload):
        if time.monotonic() > deadline:
            raise AssertionError(f"{key} {payload!r} never delivered; got {rec.samples}")
        session.put(key, payload)
        time.sleep(0.05)


def config_of(profile: SecurityProfile, role: str) -> Path:
    if role == "coordinator":
        return profile.coordinator_config
    if role == "simulator":
        return profile.simulator_config
    if role == "router":
        return profile.router_config
    return profile.agent_config(role)


def read_json5(path: Path) -> dict[str, Any]:
    """Generated configs are JSON after their // comment header."""
    text = "\n".join(line for line in path.read_text().splitlines() if not line.startswith("//"))
    return dict(json.loads(text))


@pytest.fixture
def profile(tmp_path: Path) -> SecurityProfile:
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    return init_profile(tmp_path / "profile", ROBOTS, swarm=SWARM, endpoint=endpoint)


@pytest.fixture
def router(profile: SecurityProfile) -> Iterator[zenoh.Session]:
    # The generated files as they are: the endpoint is already in them.
    session = open_session((), (), profile.router_config)
    try:
        yield session
    finally:
        session.close()


@contextmanager
def clients(profile: SecurityProfile, *roles: str) -> Iterator[dict[str, zenoh.Session]]:
    with ExitStack() as stack:
        sessions: dict[str, zenoh.Session] = {}
        for role in roles:
            session = open_session((), (), config_of(profile, role))
            stack.callback(session.close)
            sessions[role] = session
        yield sessions


# ------------------------------------------------------------------ generation
def test_init_writes_every_role_with_private_modes(profile: SecurityProfile) -> None:
    from cryptography import x509

    directory = profile.directory
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700
    names = sorted(p.name for p in directory.iterdir())
    assert names == sorted(
        [
            "agent-r0.json5",
            "agent-r1.json5",
            "ca.pem",
            "coordinator.json5",
            "credentials.txt",
            "profile.json",
            "router.json5",
            "simulator.json5",
        ]
    )
    for path in directory.iterdir():
        mode = stat.S_IMODE(path.stat().st_mode)
        if path.name in ("ca.pem", "profile.json"):
            assert mode == 0o644, path
        else:
            assert mode == 0o600, path
    # No CA private key anywhere, and the public files hold no secret.
    for path in directory.iterdir():
        text = path.read_text()
        if path.name != "router.json5" and "PRIVATE KEY" in text:
            pytest.fail(f"{path} holds a PEM private key")
    users = ["coordinator", "simulator", "agent-r0", "agent-r1"]
    dictionary = dict(
        line.split(":", 1) for line in profile.credentials.read_text().splitlines() if line
    )
    assert sorted(dictionary) == sorted(users)
    assert len(set(dictionary.values())) == len(users)
    assert all(len(password) >= 32 for password in dictionary.values())
    public = (directory / "profile.json").read_text() + profile.ca_certificate.read_text()
    assert not any(password in public for password in dictionary.values())

    ca = x509.load_pem_x509_certificate(profile.ca_certificate.read_bytes())
    import base64

    for user in users:
        config = read_json5(config_of(profile, user.removeprefix("agent-")))
        assert config["mode"] == "client"
        assert config["connect"]["endpoints"] == [profile.endpoint]
        assert config["transport"]["auth"]["usrpwd"] == {
            "user": user,
            "password": dictionary[user],
        }
        tls = config["transport"]["link"]["tls"]
        assert tls["enable_mtls"] and tls["verify_name_on_connect"]
        cert = x509.load_pem_x509_certificate(base64.b64decode(tls["connect_certificate_base64"]))
        cert.verify_directly_issued_by(ca)
        assert cert.subject.rfc4514_string() == f"CN={user}"
    router_config = read_json5(profile.router_config)
    assert router_config["mode"] == "router"
    assert router_config["access_control"]["default_permission"] == "deny"
    assert router_config["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(
        profile.credentials.resolve()
    )
    router_cert = x509.load_pem_x509_certificate(
        base64.b64decode(router_config["transport"]["link"]["tls"]["listen_certificate_base64"])
    )
    router_cert.verify_directly_issued_by(ca)
    names_ext = router_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    assert "localhost" in names_ext.value.get_values_for_type(x509.DNSName)
    assert load_profile(directory) == profile


def test_init_refuses_bad_arguments_and_existing_output(tmp_path: Path) -> None:
    out = tmp_path / "p"
    for robots in ([], ["r0", "r0"], ["sim"], ["a/b"], ["*"]):
        with pytest.raises(ConfigError):
            init_profile(out, robots)
    with pytest.raises(ConfigError, match="TLS endpoint"):
        init_profile(out, ["r0"], endpoint="tcp/127.0.0.1:7447")
    with pytest.raises(ConfigError, match="tls/HOST:PORT"):
        init_profile(out, ["r0"], endpoint="tls/127.0.0.1")
    with pytest.raises(ConfigError, match="host"):
        init_profile(out, ["r0"], hosts=["bad host!"])
    with pytest.raises(ConfigError, match="days"):
        init_profile(out, ["r0"], days=0)
    with pytest.raises(ConfigError):
        init_profile(out, ["r0"], swarm="a/b")
    assert not out.exists()

    first = init_profile(out, ["r0", "r1", "r2"])
    old_password = first.credentials.read_text()
    with pytest.raises(ConfigError, match="--force"):
        init_profile(out, ["r0"])
    assert first.credentials.read_text() == old_password
    second = init_profile(out, ["r0"], force=True)
    assert second.credentials.read_text() != old_password
    # The dropped robots' keys are gone with --force.
    assert not (out / "agent-r2.json5").exists()
    assert second.agent_config("r0").exists()
    with pytest.raises(ConfigError):
        second.agent_config("r2")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="not a directory"):
        init_profile(tmp_path / "file", ["r0"])


AGENT_TOPICS = ("wheels", "goal_ack", "status", "desired", "shares")


def test_access_rules_give_each_role_only_its_keys() -> None:
    acl = access_control(SWARM, ROBOTS)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    allowed: dict[str, set[str]] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            for rule_id in policy["rules"]:
                rule = rules[rule_id]
                if "put" in rule["messages"] and "ingress" in rule["flows"]:
                    allowed.setdefault(subject, set()).update(rule["key_exprs"])
    assert allowed == {
        "coordinator": {f"{PREFIX}/*/goal", f"{PREFIX}/*/safe_velocity"},
        "simulator": {f"{PREFIX}/*/pose", f"{PREFIX}/sim/tick", f"{PREFIX}/sim/cell/**"},
        "agent-r0": {f"{PREFIX}/r0/{t}" for t in AGENT_TOPICS},
        "agent-r1": {f"{PREFIX}/r1/{t}" for t in AGENT_TOPICS},
    }
    assert all(rule["permission"] == "allow" for rule in acl["rules"])
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["agent-r0"]["usernames"] == subjects["agent-r0"]["cert_common_names"]


def test_cli_init_and_router_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    args = ["security", "init", "--out", str(out), "--robots", "r0, r1", "--swarm", SWARM]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "agent r1" in printed and str(out / "agent-r1.json5") in printed
    assert main(args) == 2
    assert "--force" in capsys.readouterr().err
    assert main([*args, "--force", "--endpoint", "tls/192.0.2.10:7447"]) == 0
    assert load_profile(out).endpoint == "tls/192.0.2.10:7447"
    assert main(["security", "init", "--out", str(tmp_path / "x"), "--robots", ","]) == 2
    assert "at least one robot" in capsys.readouterr().err
    # The router refuses a client's config and a missing one before opening anything.
    assert main(["security", "router", "--zenoh-config", str(out / "agent-r0.json5")]) == 2
    assert "mode is 'client'" in capsys.readouterr().err
    assert main(["security", "router"]) == 2
    assert main(["security", "router", "--zenoh-config", str(tmp_path / "none.json5")]) == 2


# ------------------------------------------------------------------ over the network
def test_only_the_coordinator_goal_reaches_the_agent(
    profile: SecurityProfile, router: zenoh.Session
) -> None:
    with clients(profile, "r0", "r1", "simulator", "coordinator") as s:
        inbox = Recorder()
        sub = s["r0"].declare_subscriber(f"{PREFIX}/**", inbox)
        for attacker, own_key in (
            ("r1", wire.status_key(SWARM, "r1")),
            ("simulator", wire.pose_key(SWARM, "r1")),
        ):
            put_until_received(s[attacker], own_key, f"ready-{attacker}".encode(), inbox)
            s[attacker].put(wire.goal_key(SWARM, "r0"), f"forged-{attacker}".encode())
            s[attacker].put(f"{PREFIX}/*/goal", f"forged-wild-{attacker}".encode())
            s[attacker].put(wire.safe_velocity_key(SWARM, "r0"), b"forged-safe")
            put_until_received(s[attacker], own_key, f"barrier-{attacker}".encode(), inbox)
        # Positive control: the coordinator's goal is delivered, through the same router.
        put_until_received(
            s["coordinator"], wire.goal_key(SWARM, "r0"), b"goal-from-coordinator", inbox
        )
        put_until_received(s["coordinator"], wire.safe_velocity_key(SWARM, "r0"), b"safe-ok", inbox)
        forged = [p for p in inbox.payloads() if p.startswith(b"forged")]
        assert forged == []
        sub.undeclare()


def test_only_the_agent_itself_publishes_its_wheels(
    profile: SecurityProfile, router: zenoh.Session
) -> None:
    with clients(profile, "simulator", "r0", "r1", "coordinator") as s:
        inbox = Recorder()
        sub = s["simulator"].declare_subscriber(f"{PREFIX}/**", inbox)
        r0_wheels = wire.wheels_key(SWARM, "r0")
        for attacker, own_key in (
            ("r1", wire.wheels_key(SWARM, "r1")),
            ("coordinator", wire.goal_key(SWARM, "r1")),
        ):
            put_until_received(s[attacker], own_key, f"ready-{attacker}".encode(), inbox)
            s[attacker].put(r0_wheels, f"forged-{attacker}".encode())
            s[attacker].put(f"{PREFIX}/*/wheels", b"forged-wildcard")
            s[attacker].put(f"{PREFIX}/**", b"forged-everything")
            s[attacker].put(wire.pose_key(SWARM, "r0"), b"forged-pose")
            s[attacker].put(wire.status_key(SWARM, "r0"), b"forged-status")
            s[attacker].put("cbfswarm/other/r0/wheels", b"forged-other-swarm")
            s[attacker].delete(r0_wheels)
            put_until_received(s[attacker], own_key, f"barrier-{attacker}".encode(), inbox)
        put_until_received(s["r0"], r0_wheels, b"r0-own-wheels", inbox)
        assert [p for p in inbox.payloads() if p.startswith(b"forged")] == []
        assert not inbox.has(r0_wheels, kind=zenoh.SampleKind.DELETE)
        sub.undeclare()


def test_liveliness_token_of_another_robot_is_not_propagated(
    profile: SecurityProfile, router: zenoh.Session
) -> None:
    with clients(profile, "simulator", "r0", "r1") as s:
        alive = Recorder()
        # history: a token that reaches the router before this subscription does is
        # still reported (without it, that race loses the token).
        sub = (
            s["simulator"]
            .liveliness()
            .declare_subscriber(wire.alive_key(SWARM, "*"), alive, history=True)
        )
        r0_alive, r1_alive = wire.alive_key(SWARM, "r0"), wire.alive_key(SWARM, "r1")
        own = s["r1"].liveliness().declare_token(r1_alive)
        alive.wait(r1_alive, kind=zenoh.SampleKind.PUT)
        forged = s["r1"].liveliness().declare_token(r0_alive)
        own.undeclare()  # the barrier: r1's own withdrawal comes after the forged token
        alive.wait(r1_alive, kind=zenoh.SampleKind.DELETE)
        assert r0_alive not in alive.received_keys()
        genuine = s["r0"].liveliness().declare_token(r0_alive)
        alive.wait(r0_alive, kind=zenoh.SampleKind.PUT)
        # A late subscriber with history sees the genuine token only (r1's is withdrawn).
        late = Recorder()
        late_sub = (
            s["simulator"]
            .liveliness()
            .declare_subscriber(wire.alive_key(SWARM, "*"), late, history=True)
        )
        late.wait(r0_alive, kind=zenoh.SampleKind.PUT)
        genuine.undeclare()
        alive.wait(r0_alive, kind=zenoh.SampleKind.DELETE)
        forged.undeclare()
        late_sub.undeclare()
        sub.undeclare()


def _edited(profile: SecurityProfile, role: str, edit: Callable[[dict[str, Any]], None]) -> Path:
    config = read_json5(config_of(profile, role))
    edit(config)
    path = profile.directory / f"edited-{role}-{time.monotonic_ns()}.json5"
    path.write_text(json.dumps(config))
    return path


def test_sessions_without_valid_credentials_cannot_connect(
    profile: SecurityProfile, router: zenoh.Session, tmp_path: Path
) -> None:
    def no_password(c: dict[str, Any]) -> None:
        del c["transport"]["auth"]

    def wrong_password(c: dict[str, Any]) -> None:
        c["transport"]["auth"]["usrpwd"]["password"] = "guessed"

    def no_client_certificate(c: dict[str, Any]) -> None:
        # (enable_mtls off too: a client with mTLS on and no certificate fails on its
        # own side, and this checks that the router refuses it)
        tls = c["transport"]["link"]["tls"]
        del tls["connect_certificate_base64"], tls["connect_private_key_base64"]
        tls["enable_mtls"] = False

    foreign = init_profile(tmp_path / "foreign", ROBOTS, swarm=SWARM, endpoint=profile.endpoint)
    foreign_tls = read_json5(foreign.agent_config("r0"))["transport"]["link"]["tls"]

    def foreign_certificate(c: dict[str, Any]) -> None:
        # A certificate from another CA, with the right password.
        tls = c["transport"]["link"]["tls"]
        for key in ("connect_certificate_base64", "connect_private_key_base64"):
            tls[key] = foreign_tls[key]

    def plain_tcp(c: dict[str, Any]) -> None:
        del c["transport"]["link"]["protocols"]
        c["connect"]["endpoints"] = [profile.endpoint.replace("tls/", "tcp/")]

    bad = {
        "no password": no_password,
        "wrong password": wrong_password,
        "no client certificate": no_client_certificate,
        "certificate of another CA": foreign_certificate,
        "plain TCP to the TLS port": plain_tcp,
    }
    for label, edit in bad.items():
        path = _edited(profile, "r0", edit)
        with pytest.raises(SessionError):
            session = open_session((), (), path)
            session.close()
            pytest.fail(f"{label}: the session connected")
    # A session that trusts another CA does not accept the router either.
    with pytest.raises(SessionError):
        open_session((), (), foreign.agent_config("r0")).close()
    # Positive control: the unedited config connects and its wheels get through.
    with clients(profile, "simulator", "r0") as s:
        inbox = Recorder()
        sub = s["simulator"].declare_subscriber(wire.wheels_key(SWARM, "r0"), inbox)
        put_until_received(s["r0"], wire.wheels_key(SWARM, "r0"), b"ok", inbox)
        sub.undeclare()


def test_certificate_and_user_name_must_belong_to_the_same_role(
    profile: SecurityProfile, router: zenoh.Session
) -> None:
    """r0's certificate with r1's user name and password connects (both are valid) but
    matches no subject, so the default deny drops everything it sends."""

    def r1_user_with_r0_certificate(c: dict[str, Any]) -> None:
        c["transport"]["auth"] = read_json5(profile.agent_config("r1"))["transport"]["auth"]

    mixed_path = _edited(profile, "r0", r1_user_with_r0_certificate)
    with clients(profile, "simulator", "r0", "r1") as s:
        mixed = open_session((), (), mixed_path)
        try:
            inbox = Recorder()
            sub = s["simulator"].declare_subscriber(f"{PREFIX}/**", inbox)
            for robot in ROBOTS:
                put_until_received(s[robot], wire.wheels_key(SWARM, robot), b"ready", inbox)
            # No barrier exists for a session that may publish nothing: interleave its
            # puts with genuine ones for a while instead.
            for i in range(20):
                for robot in ROBOTS:
                    mixed.put(wire.wheels_key(SWARM, robot), b"forged-mixed")
                    s[robot].put(wire.wheels_key(SWARM, robot), f"genuine-{i}".encode())
                time.sleep(0.02)
            for robot in ROBOTS:
                put_until_received(s[robot], wire.wheels_key(SWARM, robot), b"end", inbox)
            assert b"forged-mixed" not in inbox.payloads()
            assert sum(p.startswith(b"genuine") for p in inbox.payloads()) > 0
            sub.undeclare()
        finally:
            mixed.close()


@pytest.mark.asyncio
async def test_real_agent_acts_only_on_the_coordinator_goal(
    profile: SecurityProfile, router: zenoh.Session
) -> None:
    with clients(profile, "r0", "r1", "coordinator", "simulator") as s:
        acks = Recorder()
        observer = Recorder()
        subs = [
            s["coordinator"].declare_subscriber(wire.goal_ack_key(SWARM, "r0"), acks),
            s["simulator"].declare_subscriber(wire.status_key(SWARM, "*"), observer),
        ]
        agent = Agent(
            AgentOptions("r0", SWARM, clock="realtime", arena_half_size_m=5.0),
            SimConfig(),
            s["r0"],
        )
        stop = asyncio.Event()
        task = asyncio.create_task(agent.run(stop))
        try:
            # The agent declares its token after its subscriptions: once r1 sees it, the
            # router knows the agent's goal subscription and a forged goal has a route.
            alive = Recorder()
            alive_sub = (
                s["r1"]
                .liveliness()
                .declare_subscriber(wire.alive_key(SWARM, "r0"), alive, history=True)
            )
            subs.append(alive_sub)
            await asyncio.to_thread(alive.wait, wire.alive_key(SWARM, "r0"))
            r1_status = wire.status_key(SWARM, "r1")
            await asyncio.to_thread(put_until_received, s["r1"], r1_status, b"ready", observer)
            forged = wire.Goal(
                robot="r0", x_m=1.0, y_m=1.0, heading_rad=None, stamp_s=1.0, issuer="forger"
            )
            for _ in range(5):
                s["r1"].put(wire.goal_key(SWARM, "r0"), forged.encode())
            await asyncio.to_thread(put_until_received, s["r1"], r1_status, b"barrier", observer)
            goal = wire.Goal(
                robot="r0", x_m=0.5, y_m=0.0, heading_rad=None, stamp_s=2.0, issuer="coordinator"
            )
            deadline = time.monotonic() + WAIT_S
            while not acks.samples:
                assert time.monotonic() < deadline, "the agent never acknowledged the goal"
                s["coordinator"].put(wire.goal_key(SWARM, "r0"), goal.encode())
                await asyncio.sleep(0.1)
        finally:
            stop.set()
            report = await asyncio.wait_for(task, 10.0)
        issuers = {wire.GoalAck.decode(p).issuer for _, p, _ in acks.samples}
        assert issuers == {"coordinator"}
        assert report.goals_accepted >= 1 and report.goals_rejected == 0
        goal = agent.goals.goal
        assert goal is not None and list(goal) == [0.5, 0.0]
        for sub in subs:
            sub.undeclare()


def test_router_command_enforces_the_profile(profile: SecurityProfile) -> None:
    """`cbfswarm security router` as its own process, stopped with SIGTERM."""
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cbfswarm",
            "security",
            "router",
            "--zenoh-config",
            str(profile.router_config),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert process.stdout is not None
        line = process.stdout.readline()
        if "running" not in line:
            process.kill()
            _, err = process.communicate(timeout=WAIT_S)
            pytest.fail(f"the router did not start: {line!r} {err[-2000:]}")
        with clients(profile, "simulator", "r0", "r1") as s:
            inbox = Recorder()
            sub = s["simulator"].declare_subscriber(f"{PREFIX}/*/wheels", inbox)
            r1_wheels = wire.wheels_key(SWARM, "r1")
            put_until_received(s["r1"], r1_wheels, b"ready", inbox)
            s["r1"].put(wire.wheels_key(SWARM, "r0"), b"forged")
            put_until_received(s["r1"], r1_wheels, b"barrier", inbox)
            put_until_received(s["r0"], wire.wheels_key(SWARM, "r0"), b"own", inbox)
            assert b"forged" not in inbox.payloads()
            sub.undeclare()
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=WAIT_S) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        if process.stdout is not None:
            process.stdout.close()
        if process.stderr is not None:
            process.stderr.close()
    assert agent_user("r0") == "agent-r0"


def test_clients_refuse_a_router_the_ca_did_not_sign(
    profile: SecurityProfile, tmp_path: Path
) -> None:
    """A fake router that lets anyone in (no mTLS, no passwords), with a certificate of
    another CA: the profile's clients do not connect to it; its own CA's clients do."""
    foreign = init_profile(tmp_path / "foreign", ROBOTS, swarm=SWARM)
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"

    def open_everything(c: dict[str, Any]) -> None:
        c["transport"]["link"]["tls"]["enable_mtls"] = False
        del c["transport"]["auth"]
        c["listen"]["endpoints"] = [endpoint]

    def to_fake(c: dict[str, Any]) -> None:
        # Without its password too (a client with usrpwd fails on a router without it),
        # so only the CA decides.
        c["connect"]["endpoints"] = [endpoint]
        del c["transport"]["auth"]

    fake = open_session((), (), _edited(foreign, "router", open_everything))
    try:
        with pytest.raises(SessionError):
            open_session((), (), _edited(profile, "r0", to_fake)).close()
        # Positive control: a client that trusts the fake router's CA gets in.
        open_session((), (), _edited(foreign, "r0", to_fake)).close()
    finally:
        fake.close()
