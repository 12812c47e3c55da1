"""Connecting to a rig through libmotioncapture (the ``mocap`` extra), and its mock."""

from __future__ import annotations

import math
import re
import socket
from collections.abc import Mapping

from cbfswarm.coordinator.mocap.relay import Rig
from cbfswarm.errors import ConfigError, MissingExtraError

__all__ = [
    "INSTALL_HINT",
    "KNOWN_SYSTEMS",
    "RIG_TCP_PORTS",
    "MocapUnavailableError",
    "RigUnreachableError",
    "check_mock_options",
    "connect_rig",
    "probe_rig",
]

KNOWN_SYSTEMS = ("mock", "vicon", "optitrack", "qualisys", "vrpn")
"""Backends of the ``motioncapture`` PyPI wheel (other builds may have more: any name is
passed through, and the backend says if it does not know it)."""

INSTALL_HINT = "pip install 'cbfswarm[mocap]'"

_MOCK_MAX_RATE_HZ = 1000
"""The mock rig sleeps int(1000 / frequency) ms per frame: above 1000 Hz that is 0 ms."""

_MOCK_BODY = re.compile(r"([^(;]{1,99})\(([^()]*)\)")


class MocapUnavailableError(MissingExtraError):
    """The ``motioncapture`` package is not installed (it is the ``mocap`` extra)."""


class RigUnreachableError(ConfigError):
    """Nothing answers where the rig's server should be (checked before connecting: the
    vendors' SDKs retry forever inside C++ and hold the interpreter while they do)."""


RIG_TCP_PORTS: Mapping[str, tuple[str, int]] = {
    "vicon": ("port", 801),  # Vicon DataStream SDK server
    "qualisys": ("port", 22222),  # QTM real-time server (libmotioncapture's default)
    "vrpn": ("port", 3883),  # VRPN server
}
"""TCP port each system's server listens on (rig option that overrides it, default).
OptiTrack's NatNet speaks UDP and is not probed."""


def probe_rig(system: str, host: str | None, options: Mapping[str, str], timeout_s: float) -> None:
    """Raise :class:`RigUnreachableError` if the rig's server does not accept a TCP
    connection within ``timeout_s`` (systems without a TCP server are not probed)."""
    if host is None or system not in RIG_TCP_PORTS:
        return
    option, default = RIG_TCP_PORTS[system]
    address = host.rsplit(":", 1)
    port = int(address[1]) if len(address) == 2 and address[1].isdigit() else default
    port = int(options.get(option, port))
    try:
        with socket.create_connection((address[0], port), timeout=timeout_s):
            return
    except OSError as error:
        reason = "timed out" if isinstance(error, TimeoutError) else (error.strerror or str(error))
    raise RigUnreachableError(
        f"no {system} server at {address[0]}:{port} ({reason} within {timeout_s:g} s): is the "
        "rig's software running and streaming, and is --host right?"
    )


def check_mock_options(options: Mapping[str, str]) -> None:
    """The mock backend parses its options with sscanf and stops silently at the first
    malformed entry; catch that here with a clear message instead."""
    bodies = options.get("rigid_bodies", "")
    for entry in filter(None, bodies.split(";")):
        match = _MOCK_BODY.fullmatch(entry)
        numbers = match.group(2).split(",") if match else []
        ok = len(numbers) == 7
        if ok:
            try:
                ok = all(math.isfinite(float(n)) for n in numbers)
            except ValueError:
                ok = False
        if not ok:
            raise ConfigError(
                f"mock rigid_bodies entry {entry[:120]!r} must be "
                "NAME(x,y,z,qw,qx,qy,qz) with finite numbers; entries separated by ';'"
            )
    rate = options.get("frequency", "100")
    try:
        rate_hz = int(rate)
    except ValueError:
        rate_hz = 0
    if not 1 <= rate_hz <= _MOCK_MAX_RATE_HZ:
        raise ConfigError(
            f"mock frequency must be an integer in [1, {_MOCK_MAX_RATE_HZ}] (Hz), got {rate!r}"
        )


def connect_rig(system: str, host: str | None, options: Mapping[str, str] | None = None) -> Rig:
    """Connect to a motion-capture system with ``motioncapture.connect``.

    Args:
        system: Backend name (``mock``, ``vicon``, ``optitrack``, ``qualisys``, ``vrpn``).
        host: The rig's host name or address (the backend's ``hostname`` option).
        options: Further backend options, strings (e.g. ``port``, ``interface_ip``; for
            ``mock``: ``rigid_bodies`` = ``"name(x,y,z,qw,qx,qy,qz);..."`` and
            ``frequency`` in Hz).

    Blocks while the backend connects (some backends retry until the rig answers).

    Raises:
        MocapUnavailableError: ``motioncapture`` is not installed.
        ConfigError: unknown backend, or options the backend rejects.
    """
    try:
        import motioncapture
    except ImportError as error:
        raise MocapUnavailableError(
            "mocap",
            f"the motion-capture relay needs the motioncapture package: {INSTALL_HINT} ({error})",
        ) from None
    cfg = {str(k): str(v) for k, v in (options or {}).items()}
    if host is not None:
        cfg["hostname"] = host
    if system == "mock":
        check_mock_options(cfg)
    try:
        rig: Rig = motioncapture.connect(system, cfg)
    except RuntimeError as error:
        if "Unknown motion capture type" in str(error):
            raise ConfigError(
                f"unknown motion-capture system {system!r} (the PyPI build of "
                f"motioncapture knows {', '.join(KNOWN_SYSTEMS)})"
            ) from None
        raise ConfigError(f"cannot connect to the {system} rig at {host}: {error}") from None
    except ValueError as error:  # std::stoi on a non-numeric option
        raise ConfigError(f"{system}: an option is not a valid number ({error})") from None
    return rig
