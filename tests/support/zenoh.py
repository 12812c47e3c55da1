"""Real Zenoh sessions on loopback for tests: 127.0.0.1 only, multicast off, free ports."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import zenoh

from cbfswarm.wire.session import free_tcp_port, open_session
from tests.support.waiting import wait_until


@contextmanager
def session_pair() -> Iterator[tuple[zenoh.Session, zenoh.Session, str]]:
    """Two connected peer sessions (the first listens on the returned endpoint), once
    each sees the other."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    first = open_session(listen=[endpoint])
    try:
        second = open_session(connect=[endpoint])
        try:
            wait_until(
                lambda: (
                    any(True for _ in first.info.peers_zid())
                    and any(True for _ in second.info.peers_zid())
                ),
                timeout_s=10.0,
                what="the two test sessions connected",
            )
            yield first, second, endpoint
        finally:
            second.close()
    finally:
        first.close()


class Inbox:
    """Collects decoded messages from a subscription, with waiting."""

    def __init__(self, decode: Callable[[bytes], Any]) -> None:
        self.decode = decode
        self.items: list[Any] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        item = self.decode(sample.payload.to_bytes())
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def wait_any(self, predicate: Callable[[Any], bool], timeout_s: float) -> Any | None:
        """The first item matching ``predicate``, waiting up to ``timeout_s``; None if none
        came (for polling loops that act between waits)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for item in self.items:
                    if predicate(item):
                        return item
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def wait_for(self, predicate: Callable[[Any], bool], timeout_s: float = 5.0) -> Any:
        """The first item matching ``predicate``; AssertionError after ``timeout_s``."""
        item = self.wait_any(predicate, timeout_s)
        if item is None:
            raise AssertionError(f"no matching message within {timeout_s} s; got {len(self.items)}")
        return item


def put_until_acked(session: zenoh.Session, key: str, payload: bytes, acks: Inbox) -> bool:
    """One publication of ``payload`` unless an ack is already in ``acks``, then up to
    0.1 s for one (for polling with :func:`tests.support.waiting.until`: a put right
    after the agent subscribed may be lost, so it is repeated until answered)."""
    if acks.items:
        return True
    session.put(key, payload)
    return acks.wait_any(lambda _: True, 0.1) is not None
