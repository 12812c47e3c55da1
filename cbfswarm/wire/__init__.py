"""The wire protocol: key expressions, message schemas and what moves them.

This package is everything that travels between processes. ``cbfswarm.wire`` itself
re-exports the protocol (:mod:`~cbfswarm.wire.keys`, :mod:`~cbfswarm.wire.checks`,
:mod:`~cbfswarm.wire.schema`, :mod:`~cbfswarm.wire.messages`), which needs only
msgpack; the submodules that move messages are imported by name:
:mod:`~cbfswarm.wire.session` (Zenoh sessions), :mod:`~cbfswarm.wire.receive` (decode,
check and count what arrives), :mod:`~cbfswarm.wire.faults` (fault injection),
:mod:`~cbfswarm.wire.cells` (grid cells of pose traffic) and
:mod:`~cbfswarm.wire.security` (the secured profile).
``docs/protocol.md`` describes the same protocol for people who do not use Python.
"""

from cbfswarm.wire.checks import (
    DEFAULT_ARENA_HALF_SIZE_M,
    MAX_ABS_ANGLE_RAD,
    MAX_ABS_POSITION_M,
    MAX_ABS_SPEED_MPS,
    MAX_ABS_TURN_RATE_RADPS,
    MAX_FUTURE_STAMP_S,
    MAX_HOLD_S,
    MAX_INT,
    MAX_STAMP_S,
    MAX_TEXT_LEN,
    MAX_TOKEN_LEN,
)
from cbfswarm.wire.keys import *  # noqa: F403
from cbfswarm.wire.keys import __all__ as _keys_all
from cbfswarm.wire.messages import *  # noqa: F403
from cbfswarm.wire.messages import __all__ as _messages_all
from cbfswarm.wire.schema import MAX_CONTAINERS, MAX_PAYLOAD_BYTES, PROTOCOL_VERSION

__all__ = [
    *_keys_all,
    *_messages_all,
    "DEFAULT_ARENA_HALF_SIZE_M",
    "MAX_ABS_ANGLE_RAD",
    "MAX_ABS_POSITION_M",
    "MAX_ABS_SPEED_MPS",
    "MAX_ABS_TURN_RATE_RADPS",
    "MAX_CONTAINERS",
    "MAX_FUTURE_STAMP_S",
    "MAX_HOLD_S",
    "MAX_INT",
    "MAX_PAYLOAD_BYTES",
    "MAX_STAMP_S",
    "MAX_TEXT_LEN",
    "MAX_TOKEN_LEN",
    "PROTOCOL_VERSION",
]
