"""The agent's share messages: what a receiver keeps, drops and counts (no network)."""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest

from cbfswarm import wire
from cbfswarm.agent.runtime.share_link import KEPT_TICKS, ShareLink
from cbfswarm.wire.receive import Receiver


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    key_expr: str
    payload: _Payload


def _sample(key_robot: str, payload: bytes) -> _Sample:
    return _Sample(wire.shares_key("s", key_robot), _Payload(payload))


def _claims(sender: str, tick: int, q: float = 0.1, to: str = "r0") -> bytes:
    return wire.ShareClaims(sender, tick, 1.0, (to, "r9"), (q, -q)).encode()


@pytest.fixture
def link() -> ShareLink:
    receiver = Receiver("r0", logging.getLogger("test"), roster=("r0", "r1", "r2", "r9"))
    return ShareLink(None, "s", "r0", receiver)  # type: ignore[arg-type]


def test_the_entry_addressed_to_this_robot_is_kept_per_tick(link: ShareLink) -> None:
    link._on_claims(_sample("r1", _claims("r1", 5, 0.25)))  # type: ignore[arg-type]
    link._on_claims(_sample("r1", _claims("r1", 6, 0.5)))  # type: ignore[arg-type]
    assert link.claims(5) == {"r1": (5, 0.25)}
    assert link.claims(6) == {"r1": (6, 0.5)}
    # Without the tick asked for, the newest (which the filter then counts stale).
    assert link.claims(9) == {"r1": (6, 0.5)}
    for tick in range(7, 7 + 2 * KEPT_TICKS):
        link._on_claims(_sample("r1", _claims("r1", tick)))  # type: ignore[arg-type]
    assert 5 not in link._latest["r1"] and len(link._latest["r1"]) <= KEPT_TICKS


def test_spoofed_malformed_out_of_range_and_foreign_messages_are_dropped_and_counted(
    link: ShareLink,
) -> None:
    bad = [
        _sample("r1", _claims("r2", 5)),  # on r1's key, names r2: spoofed
        _sample("r1", b"\x93garbage"),
        _sample(
            "r1",
            msgpack.packb(
                {
                    "v": 1,
                    "t": "shares",
                    "r": "r1",
                    "k": 5,
                    "s": 1.0,
                    "n": ["r0"],
                    "q": [float("nan")],
                }
            ),
        ),
        _sample(
            "r1",
            msgpack.packb(
                {"v": 1, "t": "shares", "r": "r1", "k": 5, "s": 1.0, "n": ["r0"], "q": [1e6]}
            ),
        ),
        _sample("r7", _claims("r7", 5)),  # not on the roster
        _Sample("cbfswarm/s/r1/pose", _Payload(_claims("r1", 5))),  # right payload, bad key
    ]
    for sample in bad:
        link._on_claims(sample)  # type: ignore[arg-type]
    assert link.claims(5) == {}
    assert link.receiver.dropped == len(bad)
    # Not addressed to r0, or its own echo: ignored, not an error.
    link._on_claims(_sample("r2", _claims("r2", 5, to="r1")))  # type: ignore[arg-type]
    link._on_claims(_sample("r0", _claims("r0", 5, to="r1")))  # type: ignore[arg-type]
    assert link.claims(5) == {}


def test_lockstep_wait_returns_when_every_expected_message_is_in(link: ShareLink) -> None:
    async def scenario() -> tuple[bool, bool]:
        link._loop = asyncio.get_running_loop()
        link._arrived = asyncio.Event()
        asyncio.get_running_loop().call_later(
            0.05, link._on_claims, _sample("r1", _claims("r1", 3))
        )
        came = await link.wait_for(["r1"], 3, timeout_s=2.0)
        missing = await link.wait_for(["r1", "r2"], 3, timeout_s=0.05)
        return came, missing

    came, missing = asyncio.run(scenario())
    assert came and not missing


def test_out_of_range_claims_are_not_published() -> None:
    sent: list[bytes] = []

    class Publisher:
        def put(self, payload: bytes) -> None:
            sent.append(payload)

    link = ShareLink(None, "s", "r0", Receiver("r0"))  # type: ignore[arg-type]
    link._publisher = Publisher()
    link.publish(4, [("r1", 0.5), ("r2", float("nan")), ("r3", 1e9)])
    message = wire.ShareClaims.decode(sent[0])
    assert message.neighbors == ("r1",) and message.claims == (0.5,) and message.tick == 4
    assert np.isfinite(message.claims).all()
