"""The field checks of the wire protocol, and the value limits they hold fields to.

Each check returns the normalized value or raises :class:`FieldError`; a message runs the
same check on construction and on decoding (:mod:`cbfswarm.wire.schema`), so both
accept the same values. Floats must be finite; msgpack integers are accepted for float
fields (some encoders write ``1.0`` as ``1``) but booleans are never accepted as
numbers, and floats never as integers. :func:`describe` says what a check accepts, as
``docs/protocol.md`` states it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
from collections.abc import Callable
from typing import Any, TypeAlias

from cbfswarm.wire.keys import ID_PATTERN, RESERVED_ROBOT_IDS, ShortRepr, id_match

__all__ = [
    "ANGLE",
    "BARRIER",
    "DEADLINE",
    "DEFAULT_ARENA_HALF_SIZE_M",
    "DISTANCE",
    "DURATION",
    "DUTY",
    "FINITE",
    "GOAL_POSITION",
    "ISSUER",
    "MAX_ABS_ANGLE_RAD",
    "MAX_ABS_POSITION_M",
    "MAX_ABS_SPEED_MPS",
    "MAX_ABS_TURN_RATE_RADPS",
    "MAX_FUTURE_STAMP_S",
    "MAX_HOLD_S",
    "MAX_INT",
    "MAX_STAMP_S",
    "MAX_TEXT_LEN",
    "MAX_TOKEN_LEN",
    "NON_NEGATIVE",
    "POSITION",
    "ROBOT",
    "SPEED",
    "STAMP",
    "TOKEN_PATTERN",
    "TURN_RATE",
    "Check",
    "CheckInfo",
    "FieldError",
    "bool_check",
    "choice",
    "describe",
    "float_check",
    "format_number",
    "identifier",
    "int_check",
    "optional",
    "register_check",
    "text",
    "token",
    "type_name",
]

MAX_TOKEN_LEN = 64
"""Longest token string (frame name, filter status), in characters."""

MAX_TEXT_LEN = 1024
"""Longest free-text string (goal rejection reason, last error), in characters."""

MAX_INT = (1 << 63) - 1
"""Largest integer field value (fits a signed 64-bit integer in every language)."""

MAX_ABS_POSITION_M = 1e6
"""Largest accepted ``|x|`` / ``|y|`` of a position (``Pose``, ``Goal``), metres.

1000 km is far beyond any arena; larger values are absurd and overflow squared
distances (``(1e200) ** 2`` is ``inf``), so decoders reject them."""

MAX_STAMP_S = 1e10
"""Largest accepted stamp or duration (s): wall-clock time until the year 2286."""

MAX_ABS_ANGLE_RAD = 1e6
"""Largest accepted ``|angle|`` (rad): headings need not be wrapped, but not absurd."""

MAX_ABS_SPEED_MPS = 10.0
"""Largest accepted ``|speed|`` of any velocity field (m/s): far beyond any robot of the
project; a receiver also holds speeds to its own configured limit."""

MAX_ABS_TURN_RATE_RADPS = 100.0
"""Largest accepted ``|yaw rate|`` (rad/s)."""

MAX_HOLD_S = 10.0
"""The longest a command may be valid after its pose (s): a deadline farther ahead of a
receiver's clock than this plus the clock-skew bound is dropped (``far_deadline``)."""
MAX_FUTURE_STAMP_S = 0.25
"""Receiver rule (the clock-skew bound): a message stamped more than this many seconds
ahead of the receiver's wall clock is dropped (clocks of one swarm must agree to better
than that, e.g. NTP). A pose from the future shadows every genuine later pose of its
robot for as long as it is ahead (receivers keep the newest stamp), so the bound is
kept below an agent's own-pose timeout (0.5 s): a stamp within it cannot make an agent
brake. Sim-time stamps are always in the past."""

DEFAULT_ARENA_HALF_SIZE_M = 100.0
"""Default arena of an agent: it rejects goals with ``|x|`` or ``|y|`` beyond this (m)."""

TOKEN_PATTERN = r"[A-Za-z0-9_./-]{1,64}"
"""Regular expression a token (frame name, filter status) must match in full."""

_token_match = re.compile(TOKEN_PATTERN).fullmatch

# --------------------------------------------------------------------------------------
# Field checks: each returns the normalized value or raises FieldError(reason). They are
# shared by construction (__post_init__) and decoding, so both accept the same values.
# --------------------------------------------------------------------------------------


class FieldError(Exception):
    """A field value is not acceptable (``reason`` says why)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


Check: TypeAlias = Callable[[Any], Any]


@dataclasses.dataclass(frozen=True, slots=True)
class CheckInfo:
    """What a field check accepts, as ``docs/protocol.md`` states it (a test compares).

    Attributes:
        type_name: msgpack type: ``float``, ``int``, ``str``, ``bool``, ``array of maps``
            (``?`` appended when nil is accepted too).
        constraint: The rule: an interval such as ``[0, 1e10]``, a string kind (``id``,
            ``token``, ``text``), ``one of `a`, `b```, or empty.
        role: Which receiver limit applies on top (:class:`cbfswarm.wire.receive.Limits`):
            ``stamp`` (clock-skew bound), ``deadline`` (the hold bound plus the clock
            skew), ``position`` (pose within the arena and the
            sensing margin), ``goal`` (goal within the arena), ``speed`` (the configured
            speed limit), or ``None``.
    """

    type_name: str
    constraint: str
    role: str | None = None


_INFO: dict[Any, CheckInfo] = {}


def register_check(check: Check, info: CheckInfo) -> Check:
    """Record what ``check`` accepts (:func:`describe`), for the protocol document's
    tables and the JSON schemas; returns ``check``."""
    _INFO[check] = info
    return check


def describe(check: Check) -> CheckInfo:
    """The :class:`CheckInfo` of a field check (``?`` type and no constraint if unknown)."""
    return _INFO.get(check, CheckInfo("?", ""))


def format_number(value: float) -> str:
    """A bound as the protocol document writes it: ``0``, ``-1``, ``1e6``, ``0.5``."""
    if value == 0:
        return "0"
    if float(value).is_integer() and abs(value) < 1000:
        return str(int(value))
    exponent = math.log10(abs(value))
    if exponent.is_integer():
        return f"{'-' if value < 0 else ''}1e{int(exponent)}"
    return repr(float(value))


def type_name(value: object) -> str:
    return type(value).__name__


def _as_float(value: object) -> float:
    """Coerce a number (not bool) to a finite float, else raise FieldError."""
    if type(value) is float:
        if math.isfinite(value):
            return value
        raise FieldError(f"must be finite, got {value!r}")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise FieldError(f"must be a number, got {type_name(value)}")
    try:
        value_f = float(value)
    except (OverflowError, TypeError, ValueError):
        raise FieldError(f"must be a finite number, got {ShortRepr(value)!r}") from None
    if not math.isfinite(value_f):
        raise FieldError(f"must be finite, got {ShortRepr(value)!r}")
    return value_f


def float_check(
    lo: float | None = None, hi: float | None = None, *, role: str | None = None
) -> Check:
    """A finite float, optionally within ``[lo, hi]``; ``role`` names the receiver limit
    that applies on top (see :class:`CheckInfo`)."""
    if lo is None and hi is None and role is None:
        return _as_float

    lo_v = -math.inf if lo is None else lo
    hi_v = math.inf if hi is None else hi
    if hi is None:
        bounds = f">= {lo_v}"
    elif lo is None:
        bounds = f"<= {hi_v}"
    else:
        bounds = f"in [{lo_v}, {hi_v}]"

    if lo is not None and hi is not None:
        constraint = f"[{format_number(lo)}, {format_number(hi)}]"
    elif lo is not None:
        constraint = f">= {format_number(lo)}"
    elif hi is not None:
        constraint = f"<= {format_number(hi)}"
    else:
        constraint = "finite"

    def check(value: object) -> float:
        value_f = _as_float(value)
        if not lo_v <= value_f <= hi_v:
            raise FieldError(f"must be {bounds}, got {value_f!r}")
        return value_f

    return register_check(check, CheckInfo("float", constraint, role))


def int_check(value: object) -> int:
    """A non-negative integer (not bool, not float) <= MAX_INT."""
    if type(value) is not int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise FieldError(f"must be an int, got {type_name(value)}")
        value = int(value)
    if not 0 <= value <= MAX_INT:
        raise FieldError(f"must be in [0, 2**63 - 1], got {ShortRepr(value)!r}")
    return value


def bool_check(value: object) -> bool:
    if type(value) is not bool:
        raise FieldError(f"must be a bool, got {type_name(value)}")
    return value


def optional(check: Check) -> Check:
    """``check``, or nil."""

    def optional_check(value: object) -> object:
        return None if value is None else check(value)

    inner = describe(check)
    return register_check(
        optional_check, CheckInfo(f"{inner.type_name}?", inner.constraint, inner.role)
    )


def identifier(*, robot: bool) -> Check:
    """A swarm / robot / issuer id (a robot id may not be reserved)."""

    def check(value: object) -> str:
        if not isinstance(value, str):
            raise FieldError(f"must be a str, got {type_name(value)}")
        if id_match(value) is None:
            raise FieldError(f"{value[:80]!r} does not match {ID_PATTERN}")
        if robot and value in RESERVED_ROBOT_IDS:
            raise FieldError(f"{value!r} is reserved")
        return str(value)

    return register_check(check, CheckInfo("str", "id"))


def token(value: object) -> str:
    if not isinstance(value, str):
        raise FieldError(f"must be a str, got {type_name(value)}")
    if _token_match(value) is None:
        raise FieldError(f"{value[:80]!r} does not match {TOKEN_PATTERN}")
    return str(value)


def text(value: object) -> str:
    if not isinstance(value, str):
        raise FieldError(f"must be a str, got {type_name(value)}")
    if len(value) > MAX_TEXT_LEN:
        raise FieldError(f"must be at most {MAX_TEXT_LEN} characters, got {len(value)}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise FieldError("must be encodable as UTF-8") from None
    return str(value)


def choice(options: frozenset[str]) -> Check:
    def check(value: object) -> str:
        if not isinstance(value, str) or value not in options:
            raise FieldError(f"must be one of {sorted(options)}, got {value!r}"[:200])
        return str(value)

    listed = ", ".join(f"`{option}`" for option in sorted(options))
    return register_check(check, CheckInfo("str", f"one of {listed}"))


register_check(int_check, CheckInfo("int", "[0, 2^63-1]"))
register_check(bool_check, CheckInfo("bool", ""))
register_check(token, CheckInfo("str", "token"))
register_check(text, CheckInfo("str", "text"))

ROBOT = identifier(robot=True)
ISSUER = identifier(robot=False)
FINITE = float_check()
"""Any finite float (no field of the protocol uses it: each has a range)."""
NON_NEGATIVE = float_check(0.0)
"""Any finite float >= 0 (no field of the protocol uses it: each has a range)."""
DUTY = float_check(-1.0, 1.0)
POSITION = float_check(-MAX_ABS_POSITION_M, MAX_ABS_POSITION_M, role="position")
"""A robot's position (m); receivers hold it to their arena (+ sensing margin)."""
GOAL_POSITION = float_check(-MAX_ABS_POSITION_M, MAX_ABS_POSITION_M, role="goal")
"""A goal's position (m); agents hold it to their arena."""
STAMP = float_check(0.0, MAX_STAMP_S, role="stamp")
"""A time stamp (s); receivers drop stamps beyond their clock-skew bound."""
DEADLINE = float_check(0.0, MAX_STAMP_S, role="deadline")
"""A deadline (s, the stamps' clock): it may lie ahead by up to :data:`MAX_HOLD_S` plus
the clock-skew bound; receivers drop one farther ahead (a command that would act for
ever)."""
DURATION = float_check(0.0, MAX_STAMP_S)
"""A duration or simulated time (s)."""
ANGLE = float_check(-MAX_ABS_ANGLE_RAD, MAX_ABS_ANGLE_RAD)
SPEED = float_check(-MAX_ABS_SPEED_MPS, MAX_ABS_SPEED_MPS, role="speed")
"""A velocity component or forward speed (m/s); receivers that act on it hold it to
their configured speed limit."""
TURN_RATE = float_check(-MAX_ABS_TURN_RATE_RADPS, MAX_ABS_TURN_RATE_RADPS)
DISTANCE = float_check(0.0, 1e7)
"""A distance between two positions (m; at most 2.83e6 within the position bound)."""
BARRIER = float_check(-1e14, 1e14)
"""A barrier value h = d^2 - Ds^2 (m^2; squared distances within the position bound)."""
