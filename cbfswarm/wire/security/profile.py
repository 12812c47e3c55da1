"""The files of a secured profile: one Zenoh config per role, passwords, the manifest.

:func:`init_profile` generates a profile into a directory (keys and certificates from
:mod:`.authority`, the router's rules from :mod:`.access`); :func:`load_profile` reads
one back from its ``profile.json``; :class:`SecurityProfile` says where its files are.
"""

from __future__ import annotations

import base64
import json
import os
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cbfswarm import wire
from cbfswarm.errors import ConfigError, InvalidParameterError
from cbfswarm.wire.security.access import access_control
from cbfswarm.wire.security.authority import CertificateAuthority, x509_module
from cbfswarm.wire.security.roles import (
    COORDINATOR,
    ROUTER,
    SIMULATOR,
    agent_user,
    check_host,
    check_robots,
    parse_endpoint,
)

__all__ = [
    "CA_FILE",
    "CREDENTIALS_FILE",
    "DEFAULT_ENDPOINT",
    "DEFAULT_HOSTS",
    "MANIFEST_FILE",
    "SecurityProfile",
    "init_profile",
    "load_profile",
]

DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"
DEFAULT_HOSTS = ("127.0.0.1", "localhost")
CA_FILE = "ca.pem"
CREDENTIALS_FILE = "credentials.txt"
MANIFEST_FILE = "profile.json"
SECRET_MODE = 0o600
PUBLIC_MODE = 0o644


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


def _b64(pem: bytes) -> str:
    return base64.b64encode(pem).decode("ascii")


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
    names = [check_host(h) for h in hosts]
    for endpoint in (profile.endpoint, profile.router_listen):
        host = parse_endpoint(endpoint, "endpoint")
        if host not in ("0.0.0.0", "::"):
            names.append(check_host(host))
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
    robots = check_robots(robots)
    parse_endpoint(endpoint, "endpoint")
    router_listen = endpoint if router_listen is None else router_listen
    parse_endpoint(router_listen, "router listen endpoint")
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= 3650:
        raise ConfigError(f"days must be an integer in [1, 3650], got {days!r}")
    directory = Path(out)
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"{directory} exists and is not a directory")
    if directory.is_dir() and any(directory.iterdir()) and not force:
        raise ConfigError(f"{directory} is not empty; pass --force to overwrite the profile")
    x509_module()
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

    authority = CertificateAuthority(f"cbfswarm {swarm} CA", days)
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
