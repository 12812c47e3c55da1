"""Who is who in a secured profile: the roles, their user names, and argument checks.

Every identity is a role: the coordinator, the simulator, one agent per robot
(``agent-<robot>``, see :func:`agent_user`) and the router; a role's user name is also
its certificate's common name. The checks turn bad robot ids, host names and endpoints
into :class:`~cbfswarm.errors.ConfigError`.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Sequence

from cbfswarm import wire
from cbfswarm.errors import ConfigError, InvalidParameterError

__all__ = [
    "AGENT_PREFIX",
    "COORDINATOR",
    "ROUTER",
    "SIMULATOR",
    "agent_user",
    "check_host",
    "check_robots",
    "parse_endpoint",
]

COORDINATOR = "coordinator"
SIMULATOR = "simulator"
ROUTER = "router"
AGENT_PREFIX = "agent-"


def agent_user(robot: str) -> str:
    """User name (and certificate common name) of a robot's agent."""
    return f"{AGENT_PREFIX}{robot}"


def parse_endpoint(endpoint: str, name: str) -> str:
    """Host of a ``tls/HOST:PORT`` endpoint (brackets of an IPv6 host removed)."""
    if not isinstance(endpoint, str) or not endpoint.startswith("tls/"):
        raise ConfigError(f"{name} must be a TLS endpoint tls/HOST:PORT, got {endpoint!r}")
    address = endpoint[len("tls/") :].split("#", 1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"{name} must look like tls/HOST:PORT, got {endpoint!r}")
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def check_robots(robots: Sequence[str]) -> tuple[str, ...]:
    """The robot ids, checked: valid, not reserved, not twice, at least one."""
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


def check_host(host: str) -> str:
    """An IP address (normalized) or a host name (lower case); ConfigError otherwise."""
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
