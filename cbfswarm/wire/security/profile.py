"""Secured Zenoh profile: TLS, user/password authentication and access control.

``cbfswarm security init --out DIR --robots r0,r1`` writes one Zenoh JSON5 config per
role, which every cbfswarm process takes with ``--zenoh-config``:

- ``router.json5``: the enforcement point, run with ``cbfswarm security router``. It
  listens on TLS only, requires mutual TLS (a client certificate signed by the
  profile's CA) *and* a user name and password from ``credentials.txt``, and applies the
  access-control rules below to every message it receives from a client.
- ``coordinator.json5``, ``simulator.json5``, ``agent-<robot>.json5``: Zenoh *clients*
  of the router, each with its own certificate, private key and password embedded
  (base64), verifying the router's certificate against the CA and its name.

Design (why a router): Zenoh applies access control in the node that receives or
forwards a message, against the identity of the link it came on; a user name is only
known to the side that *accepted* the connection. With clients that only ever connect
to one router, every message between two processes crosses the router, which knows who
sent it (user name and certificate common name, both required to match), and drops what
that role may not publish. Clients do not listen, so nobody can bypass the router by
connecting to a robot directly. Measured with eclipse-zenoh 1.10.2: the Python package
runs a router (``mode: "router"``) with TLS, mTLS, ``usrpwd`` and ACL.

Rules (default deny, swarm ``S``):

==================  =========================================================
who                 may put (router ingress)
==================  =========================================================
coordinator         ``cbfswarm/S/*/goal``, ``cbfswarm/S/*/safe_velocity``
simulator           ``cbfswarm/S/*/pose``, ``cbfswarm/S/sim/tick``, ``cbfswarm/S/sim/cell/**``
agent of robot R    ``cbfswarm/S/R/{wheels,goal_ack,status,desired}`` and the
                    liveliness token ``cbfswarm/S/R/alive``
every role          subscribe (and liveliness-subscribe/query) to ``cbfswarm/S/**``
==================  =========================================================

Everything else (deletes, queries, queryables, keys outside the swarm, wildcard puts
that are not inside an allowed key expression) is denied. The CA private key is never
written to disk: to add a robot or rotate keys, run ``init`` again (``--force``) and
redistribute every config.
"""

from __future__ import annotations

import base64
import datetime
import ipaddress
import json
import os
import secrets
import signal
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cbfswarm import wire
from cbfswarm.errors import ConfigError, InvalidParameterError, MissingExtraError

__all__ = [
    "COORDINATOR",
    "DEFAULT_ENDPOINT",
    "SIMULATOR",
    "SecurityProfile",
    "access_control",
    "agent_user",
    "init_profile",
    "load_profile",
    "run_router",
]

COORDINATOR = "coordinator"
SIMULATOR = "simulator"
ROUTER = "router"
AGENT_PREFIX = "agent-"
DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"
DEFAULT_HOSTS = ("127.0.0.1", "localhost")
CA_FILE = "ca.pem"
CREDENTIALS_FILE = "credentials.txt"
MANIFEST_FILE = "profile.json"
SECRET_MODE = 0o600
PUBLIC_MODE = 0o644


def agent_user(robot: str) -> str:
    """User name (and certificate common name) of a robot's agent."""
    return f"{AGENT_PREFIX}{robot}"


@dataclass(frozen=True)
class SecurityProfile:
    """A generated profile (what ``profile.json`` in its directory says).

    Attributes:
        directory: Where the files are.
        swarm: Swarm namespace the rules are written for.
        robots: Robot ids that have an agent identity.
        endpoint: What clients connect to (``tls/HOST:PORT``).
        router_listen: What the router listens on.
    """

    directory: Path
    swarm: str
    robots: tuple[str, ...]
    endpoint: str
    router_listen: str

    @property
    def router_config(self) -> Path:
        return self.directory / f"{ROUTER}.json5"

    @property
    def coordinator_config(self) -> Path:
        return self.directory / f"{COORDINATOR}.json5"

    @property
    def simulator_config(self) -> Path:
        return self.directory / f"{SIMULATOR}.json5"

    def agent_config(self, robot: str) -> Path:
        if robot not in self.robots:
            raise ConfigError(f"robot {robot!r} is not in this profile {list(self.robots)}")
        return self.directory / f"{agent_user(robot)}.json5"

    @property
    def credentials(self) -> Path:
        return self.directory / CREDENTIALS_FILE

    @property
    def ca_certificate(self) -> Path:
        return self.directory / CA_FILE

    def files(self) -> list[Path]:
        """Every file ``init`` writes for this profile."""
        return [
            self.directory / MANIFEST_FILE,
            self.ca_certificate,
            self.credentials,
            self.router_config,
            self.coordinator_config,
            self.simulator_config,
            *(self.agent_config(robot) for robot in self.robots),
        ]


# ------------------------------------------------------------------ validation
def _parse_endpoint(endpoint: str, name: str) -> str:
    """Host of a ``tls/HOST:PORT`` endpoint (brackets of an IPv6 host removed)."""
    if not isinstance(endpoint, str) or not endpoint.startswith("tls/"):
        raise ConfigError(f"{name} must be a TLS endpoint tls/HOST:PORT, got {endpoint!r}")
    address = endpoint[len("tls/") :].split("#", 1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"{name} must look like tls/HOST:PORT, got {endpoint!r}")
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def _check_robots(robots: Sequence[str]) -> tuple[str, ...]:
    if isinstance(robots, str):
        raise ConfigError("robots must be a list of ids, not one string")
    checked: list[str] = []
    for robot in robots:
        try:
            robot = wire.validate_id("robot", robot)
        except InvalidParameterError as error:
            raise ConfigError(str(error)) from None
        if robot in wire.RESERVED_ROBOT_IDS:
            raise ConfigError(f"robot id {robot!r} is reserved")
        if robot in checked:
            raise ConfigError(f"robot id {robot!r} is given twice")
        checked.append(robot)
    if not checked:
        raise ConfigError("at least one robot id is needed (--robots r0,r1,...)")
    return tuple(checked)


def _check_host(host: str) -> str:
    host = host.strip()
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        pass
    labels = host.split(".")
    if (
        not host
        or len(host) > 253
        or not all(
            label and len(label) <= 63 and label.replace("-", "").isalnum() and label.isascii()
            for label in labels
        )
    ):
        raise ConfigError(f"not a host name or IP address: {host!r}")
    return host.lower()


# ------------------------------------------------------------------ access control
def access_control(swarm: str, robots: Sequence[str]) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one identity per role.

    A subject matches a client only if its user name *and* its certificate's common name
    are the role's, over TLS.
    """
    swarm = wire.validate_id("swarm", swarm)
    robots = _check_robots(robots)
    prefix = f"{wire.KEY_PREFIX}/{swarm}"
    users = [COORDINATOR, SIMULATOR, *(agent_user(r) for r in robots)]
    rules: list[dict[str, Any]] = [
        {
            "id": "subscribe",
            "messages": [
                "declare_subscriber",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        },
        {
            # What the router forwards to a client (it only forwards what passed ingress).
            "id": "deliver",
            "messages": ["put", "liveliness_token"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        },
        {
            "id": "publish-coordinator",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [
                wire.goal_key(swarm, "*"),
                wire.safe_velocity_key(swarm, "*"),
            ],
        },
        {
            "id": "publish-simulator",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [
                wire.pose_key(swarm, "*"),
                wire.sim_tick_key(swarm),
                # Grid-cell frames (--cell-frames): cbfswarm/S/sim/cell/<L_mm>/<i>/<j>.
                f"{wire.KEY_PREFIX}/{swarm}/{wire.SIM_NAMESPACE}/cell/**",
            ],
        },
    ]
    policies: list[dict[str, Any]] = [
        {"id": "everyone-reads", "rules": ["subscribe", "deliver"], "subjects": users},
        {"id": "coordinator", "rules": ["publish-coordinator"], "subjects": [COORDINATOR]},
        {"id": "simulator", "rules": ["publish-simulator"], "subjects": [SIMULATOR]},
    ]
    for robot in robots:
        rules.append(
            {
                "id": f"publish-{robot}",
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [
                    wire.wheels_key(swarm, robot),
                    wire.goal_ack_key(swarm, robot),
                    wire.status_key(swarm, robot),
                    wire.desired_key(swarm, robot),
                ],
            }
        )
        rules.append(
            {
                "id": f"alive-{robot}",
                "messages": ["liveliness_token"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [wire.alive_key(swarm, robot)],
            }
        )
        policies.append(
            {
                "id": agent_user(robot),
                "rules": [f"publish-{robot}", f"alive-{robot}"],
                "subjects": [agent_user(robot)],
            }
        )
    subjects = [
        {
            "id": user,
            "usernames": [user],
            "cert_common_names": [user],
            "link_protocols": ["tls"],
        }
        for user in users
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ------------------------------------------------------------------ certificates
def _crypto() -> Any:
    try:
        from cryptography import x509
    except ModuleNotFoundError:
        raise MissingExtraError(
            "secure",
            "the secured profile needs the 'cryptography' package: pip install 'cbfswarm[secure]'",
        ) from None
    return x509


class _Authority:
    """An in-memory CA (its private key never touches the disk)."""

    def __init__(self, name: str, days: int) -> None:
        x509 = _crypto()
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self._now = datetime.datetime.now(datetime.UTC)
        self._not_after = self._now + datetime.timedelta(days=days)
        self._key = ec.generate_private_key(ec.SECP256R1())
        self.name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        public = self._key.public_key()
        self.certificate = (
            x509.CertificateBuilder()
            .subject_name(self.name)
            .issuer_name(self.name)
            .public_key(public)
            .serial_number(x509.random_serial_number())
            .not_valid_before(self._now - datetime.timedelta(minutes=5))
            .not_valid_after(self._not_after)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_key_usage(ca=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
            .sign(self._key, hashes.SHA256())
        )

    @property
    def not_after(self) -> datetime.datetime:
        return self._not_after

    def issue(self, common_name: str, hosts: Sequence[str]) -> tuple[bytes, bytes]:
        """(certificate PEM, PKCS#8 private key PEM) for ``common_name``; ``hosts`` go
        into the subject alternative names (what a client checks the router against)."""
        x509 = _crypto()
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        names: list[Any] = []
        for host in dict.fromkeys([common_name, *hosts]):
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        certificate = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(self.name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(self._now - datetime.timedelta(minutes=5))
            .not_valid_after(self._not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_key_usage(ca=False), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(self._key.public_key()),
                critical=False,
            )
            .sign(self._key, hashes.SHA256())
        )
        key_pem = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        return certificate.public_bytes(serialization.Encoding.PEM), key_pem

    def certificate_pem(self) -> bytes:
        from cryptography.hazmat.primitives import serialization

        return bytes(self.certificate.public_bytes(serialization.Encoding.PEM))


def _key_usage(*, ca: bool) -> Any:
    x509 = _crypto()
    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )


def _b64(pem: bytes) -> str:
    return base64.b64encode(pem).decode("ascii")


# ------------------------------------------------------------------ configs
def _base(mode: str) -> dict[str, Any]:
    return {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def _router_config(
    profile: SecurityProfile, ca_pem: bytes, cert: bytes, key: bytes
) -> dict[str, Any]:
    config = _base("router")
    config["listen"] = {"endpoints": [profile.router_listen]}
    config["connect"] = {"endpoints": []}
    config["transport"] = {
        "link": {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate_base64": _b64(ca_pem),
                "listen_certificate_base64": _b64(cert),
                "listen_private_key_base64": _b64(key),
                "enable_mtls": True,
                "verify_name_on_connect": True,
            },
        },
        # Zenoh reads the dictionary from a path: absolute, so the router may run from
        # any directory (move both files together and edit this path if you move them).
        "auth": {"usrpwd": {"dictionary_file": str(profile.credentials.resolve())}},
    }
    config["access_control"] = access_control(profile.swarm, profile.robots)
    return config


def _client_config(
    profile: SecurityProfile, user: str, password: str, ca_pem: bytes, cert: bytes, key: bytes
) -> dict[str, Any]:
    config = _base("client")
    config["connect"] = {"endpoints": [profile.endpoint]}
    config["listen"] = {"endpoints": []}
    config["transport"] = {
        "link": {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate_base64": _b64(ca_pem),
                "connect_certificate_base64": _b64(cert),
                "connect_private_key_base64": _b64(key),
                "enable_mtls": True,
                "verify_name_on_connect": True,
            },
        },
        "auth": {"usrpwd": {"user": user, "password": password}},
    }
    return config


def _header(role: str, profile: SecurityProfile) -> str:
    return (
        f"// cbfswarm secured Zenoh profile: {role} (swarm {profile.swarm!r}).\n"
        "// Generated by `cbfswarm security init`. SECRET: holds a private key"
        + (" and the path of the password dictionary" if role == ROUTER else " and a password")
        + ".\n// Keep it mode 0600 on the one machine that runs this role.\n"
    )


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` created with ``mode`` (never briefly world-readable)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(path, flags, mode)
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
    finally:
        os.close(fd)


def _hosts_for(profile: SecurityProfile, hosts: Sequence[str]) -> list[str]:
    names = [_check_host(h) for h in hosts]
    for endpoint in (profile.endpoint, profile.router_listen):
        host = _parse_endpoint(endpoint, "endpoint")
        if host not in ("0.0.0.0", "::"):
            names.append(_check_host(host))
    return list(dict.fromkeys(names))


def init_profile(
    out: str | Path,
    robots: Sequence[str],
    *,
    swarm: str = "swarm",
    endpoint: str = DEFAULT_ENDPOINT,
    router_listen: str | None = None,
    hosts: Sequence[str] = DEFAULT_HOSTS,
    days: int = 365,
    force: bool = False,
) -> SecurityProfile:
    """Generate a CA, one certificate, key and password per role, the router's password
    dictionary and one Zenoh config per role into ``out``.

    Args:
        out: Output directory (created with mode 0700).
        robots: Robot ids that get an agent identity.
        swarm: Swarm namespace the access rules are written for.
        endpoint: Router endpoint clients connect to, ``tls/HOST:PORT``.
        router_listen: Router listen endpoint [default: ``endpoint``]; e.g.
            ``tls/0.0.0.0:7447`` to accept on every interface.
        hosts: Names and addresses put in the router certificate (clients check the
            host of ``endpoint`` against it; that host is always added).
        days: Validity of every certificate.
        force: Overwrite an existing profile (a non-empty ``out`` is refused otherwise).

    Raises:
        ConfigError: bad arguments, existing output without ``force``, or the
            ``cryptography`` package is missing.
    """
    try:
        swarm = wire.validate_id("swarm", swarm)
    except InvalidParameterError as error:
        raise ConfigError(str(error)) from None
    robots = _check_robots(robots)
    _parse_endpoint(endpoint, "endpoint")
    router_listen = endpoint if router_listen is None else router_listen
    _parse_endpoint(router_listen, "router listen endpoint")
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= 3650:
        raise ConfigError(f"days must be an integer in [1, 3650], got {days!r}")
    directory = Path(out)
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"{directory} exists and is not a directory")
    if directory.is_dir() and any(directory.iterdir()) and not force:
        raise ConfigError(f"{directory} is not empty; pass --force to overwrite the profile")
    _crypto()
    profile = SecurityProfile(directory, swarm, robots, endpoint, router_listen)
    router_hosts = _hosts_for(profile, hosts)

    try:
        _write_profile(profile, router_hosts, days, force)
    except OSError as error:
        raise ConfigError(f"cannot write the profile to {directory}: {error}") from None
    return profile


def _write_profile(
    profile: SecurityProfile, router_hosts: list[str], days: int, force: bool
) -> None:
    directory, swarm, robots = profile.directory, profile.swarm, profile.robots
    endpoint, router_listen = profile.endpoint, profile.router_listen
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    if force:
        _remove_old_profile(directory)

    authority = _Authority(f"cbfswarm {swarm} CA", days)
    ca_pem = authority.certificate_pem()
    users = [COORDINATOR, SIMULATOR, *(agent_user(r) for r in robots)]
    passwords = {user: secrets.token_urlsafe(24) for user in users}

    router_cert, router_key = authority.issue(ROUTER, router_hosts)
    _write(profile.ca_certificate, ca_pem, PUBLIC_MODE)
    dictionary = "".join(f"{user}:{passwords[user]}\n" for user in users)
    _write(profile.credentials, dictionary.encode(), SECRET_MODE)
    configs = {ROUTER: _router_config(profile, ca_pem, router_cert, router_key)}
    for user in users:
        cert, key = authority.issue(user, ())
        configs[user] = _client_config(profile, user, passwords[user], ca_pem, cert, key)
    for role, config in configs.items():
        text = _header(role, profile) + json.dumps(config, indent=2) + "\n"
        _write(directory / f"{role}.json5", text.encode(), SECRET_MODE)
    manifest = {
        "generator": "cbfswarm security init",
        "swarm": swarm,
        "robots": list(robots),
        "endpoint": endpoint,
        "router_listen": router_listen,
        "router_hosts": router_hosts,
        "not_after": authority.not_after.isoformat(timespec="seconds"),
        "users": {
            COORDINATOR: COORDINATOR,
            SIMULATOR: SIMULATOR,
            **{robot: agent_user(robot) for robot in robots},
        },
        "files": [p.name for p in profile.files()],
    }
    _write(
        directory / MANIFEST_FILE,
        (json.dumps(manifest, indent=2) + "\n").encode(),
        PUBLIC_MODE,
    )


def _remove_old_profile(directory: Path) -> None:
    """With --force: delete the files a previous profile listed (stale agents' keys)."""
    manifest = directory / MANIFEST_FILE
    try:
        names = json.loads(manifest.read_text(encoding="utf-8")).get("files", [])
    except (OSError, ValueError, AttributeError):
        return
    for name in names:
        if isinstance(name, str) and name == Path(name).name:
            (directory / name).unlink(missing_ok=True)


def load_profile(directory: str | Path) -> SecurityProfile:
    """The profile described by ``directory/profile.json``."""
    directory = Path(directory)
    path = directory / MANIFEST_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return SecurityProfile(
            directory,
            str(data["swarm"]),
            tuple(str(r) for r in data["robots"]),
            str(data["endpoint"]),
            str(data["router_listen"]),
        )
    except FileNotFoundError:
        raise ConfigError(f"no security profile in {directory} ({MANIFEST_FILE} missing)") from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ConfigError(f"{path}: not a cbfswarm security profile: {error}") from None


# ------------------------------------------------------------------ router
def run_router(session: Any, stop: threading.Event | None = None) -> int:
    """Keep a router session open until SIGINT/SIGTERM (or ``stop``) arrives."""
    stop = stop or threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        print(f"cbfswarm security router: running as {session.zid()} (Ctrl-C stops)", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
