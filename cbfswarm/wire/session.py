"""Zenoh sessions for cbfswarm processes: loopback defaults and user config files.

Measured with eclipse-zenoh 1.10.2: peers form a mesh only if every peer also listens
(``tcp/127.0.0.1:0`` picks a free port) and gossip scouting is on; multicast scouting is
off so nothing leaves loopback. A callback subscriber runs on its own non-daemon thread,
so a session must be closed or the process never exits; and sessions must be opened
after any fork (processes here are started with ``subprocess``).
"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from cbfswarm.errors import ConfigError, SessionError

__all__ = ["LOOPBACK_LISTEN", "free_tcp_port", "make_config", "open_session", "zenoh_reason"]

LOOPBACK_LISTEN = "tcp/127.0.0.1:0"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def make_config(
    listen: Sequence[str] = (LOOPBACK_LISTEN,),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    lease_ms: int | None = None,
    mode: str = "peer",
) -> zenoh.Config:
    """A Zenoh configuration (a peer of a loopback mesh by default).

    Args:
        listen: Endpoints to listen on (``tcp/127.0.0.1:0`` = any free loopback port).
        connect: Endpoints of peers or a router to connect to.
        config_file: A Zenoh JSON5 config file (e.g. for multi-machine or TLS setups);
            when given, it is the base and ``listen`` / ``connect`` are applied only if
            non-empty.
        lease_ms: Transport lease (ms): how long a silent peer stays "alive". Zenoh's
            default is 10 s; a short lease detects frozen processes sooner.
        mode: ``peer`` (a full mesh: every process links to every other), ``client``
            (links only to the router it connects to) or ``router`` (routes for its
            clients). A mesh of N processes opens N^2/2 links; clients of one router
            open N. Ignored with ``config_file`` (the file says).

    Raises:
        ConfigError: the file is missing or not valid Zenoh JSON5.
        SessionError: a malformed endpoint.
    """
    if config_file is not None:
        path = Path(config_file)
        try:
            config = zenoh.Config.from_file(str(path))
        except FileNotFoundError:
            raise ConfigError(f"Zenoh config file not found: {path}") from None
        except Exception as error:  # zenoh raises its own ZError for bad files
            raise ConfigError(f"{path}: not a valid Zenoh config: {zenoh_reason(error)}") from None
        try:
            if listen:
                config.insert_json5("listen/endpoints", json.dumps(list(listen)))
            if connect:
                config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        except zenoh.ZError as error:
            raise SessionError(list(listen), list(connect), zenoh_reason(error)) from None
    else:
        if mode not in ("peer", "client", "router"):
            raise ConfigError(f"mode must be peer, client or router, got {mode!r}")
        data: dict[str, Any] = {
            "mode": mode,
            "scouting": {
                "multicast": {"enabled": False},
                "gossip": {"enabled": mode == "peer"},
            },
            "listen": {"endpoints": list(listen)},
            "connect": {"endpoints": list(connect)},
        }
        try:
            config = zenoh.Config.from_json5(json.dumps(data))
        except zenoh.ZError as error:
            raise SessionError(list(listen), list(connect), zenoh_reason(error)) from None
    if lease_ms is not None:
        if lease_ms <= 0:
            raise ConfigError(f"lease_ms must be > 0, got {lease_ms}")
        config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
        config.insert_json5("transport/link/tx/keep_alive", "4")
    return config


def open_session(
    listen: Sequence[str] = (LOOPBACK_LISTEN,),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    lease_ms: int | None = None,
    mode: str = "peer",
) -> zenoh.Session:
    """Open a Zenoh session (see :func:`make_config`). Close it when done.

    Raises:
        ConfigError: a bad config file or mode.
        SessionError: Zenoh refused the endpoints (malformed, port taken, address not
            on this machine), with Zenoh's reason in one line.
    """
    config = make_config(listen, connect, config_file, lease_ms, mode)
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        raise SessionError(list(listen), list(connect), zenoh_reason(error)) from None


_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")


def zenoh_reason(error: BaseException) -> str:
    """Zenoh's message without the Rust source locations it appends."""
    text = _RUST_LOCATION.sub("", str(error)).strip()
    return text.rstrip(".") or type(error).__name__
