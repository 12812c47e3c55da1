"""Exception hierarchy of cbfswarm.

Every error the package raises on purpose derives from :class:`CbfSwarmError`, so a
caller can catch the whole family at once; the subclasses say what went wrong and
carry the values needed to diagnose it.
"""

from __future__ import annotations

__all__ = [
    "CbfSwarmError",
    "ConfigError",
    "DecodeError",
    "DriverError",
    "InvalidParameterError",
    "InvalidStateError",
    "MissingExtraError",
    "ProtocolError",
    "RobotUnreachableError",
    "SessionError",
    "SolverError",
]


class CbfSwarmError(Exception):
    """Root of every exception raised by cbfswarm."""


class InvalidParameterError(CbfSwarmError, ValueError):
    """A parameter is out of range (negative distance, NaN gain, ...).

    Attributes:
        name: Name of the offending parameter.
        value: The value that was given.
    """

    def __init__(self, name: str, value: object, reason: str) -> None:
        super().__init__(f"invalid {name}={value!r}: {reason}")
        self.name = name
        self.value = value
        self.reason = reason


class InvalidStateError(CbfSwarmError, ValueError):
    """An input array has the wrong shape or holds non-finite numbers.

    Attributes:
        name: Name of the offending argument.
        shape: Shape that was given (``None`` when not an array).
    """

    def __init__(self, name: str, reason: str, shape: tuple[int, ...] | None = None) -> None:
        suffix = f" (shape {shape})" if shape is not None else ""
        super().__init__(f"invalid {name}{suffix}: {reason}")
        self.name = name
        self.reason = reason
        self.shape = shape


class ConfigError(CbfSwarmError, ValueError):
    """A scenario or configuration file is malformed."""


class SolverError(CbfSwarmError, RuntimeError):
    """A QP solver failed in a way that is not plain infeasibility.

    Attributes:
        solver: Name of the solver.
        status: Solver-specific status string.
    """

    def __init__(self, solver: str, status: str, message: str = "") -> None:
        super().__init__(
            f"{solver} failed with status {status}" + (f": {message}" if message else "")
        )
        self.solver = solver
        self.status = status


class ProtocolError(CbfSwarmError):
    """Root of wire-protocol errors (Zenoh key expressions, msgpack payloads)."""


class SessionError(ProtocolError):
    """A Zenoh session could not be opened (bad or unusable endpoint).

    Attributes:
        listen: The endpoints it was to listen on.
        connect: The endpoints it was to connect to.
        reason: Zenoh's reason, in one line.
    """

    def __init__(self, listen: list[str], connect: list[str], reason: str) -> None:
        where = ", ".join(
            part
            for part in (
                f"listen {' '.join(listen)}" if listen else "",
                f"connect {' '.join(connect)}" if connect else "",
            )
            if part
        )
        super().__init__(f"cannot open a Zenoh session ({where or 'no endpoints'}): {reason}")
        self.listen = listen
        self.connect = connect
        self.reason = reason


class DecodeError(ProtocolError, ValueError):
    """A network payload could not be decoded into a valid message.

    Attributes:
        kind: Message kind that was expected (``"pose"``, ``"goal"``, ...).
        reason: Why it was rejected.
    """

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(f"cannot decode {kind} message: {reason}")
        self.kind = kind
        self.reason = reason


class DriverError(CbfSwarmError, RuntimeError):
    """Root of wheel-driver errors (the robot's wheels cannot be commanded)."""


class MissingExtraError(CbfSwarmError, ImportError):
    """An optional dependency is not installed (a driver's, the mocap relay's, the
    secured profile's).

    Attributes:
        extra: The ``pip install 'cbfswarm[<extra>]'`` extra that provides it.
    """

    def __init__(self, extra: str, message: str) -> None:
        super().__init__(message)
        self.extra = extra


class RobotUnreachableError(DriverError):
    """A robot did not answer on its command endpoint.

    Attributes:
        host: Host name or address that was tried.
        port: TCP port that was tried.
        attempts: How many times it was tried.
        reason: The last failure.
    """

    def __init__(self, host: str, port: int, attempts: int, reason: str) -> None:
        super().__init__(
            f"robot at {host}:{port} unreachable after {attempts} attempt(s): {reason}"
        )
        self.host = host
        self.port = port
        self.attempts = attempts
        self.reason = reason
