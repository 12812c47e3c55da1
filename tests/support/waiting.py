"""Waiting for a condition instead of sleeping and hoping.

A test that needs something to have happened (a message arrived, a counter moved, a
process exited) waits for exactly that, with a timeout generous enough for a loaded
machine: a correct run returns as soon as the condition holds, so only a failing run
pays the timeout. ``time.sleep`` stays for pacing a loop (a 10 Hz sender) and for the
rare window in which something must *not* happen.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

POLL_S = 0.02


def wait_until(
    predicate: Callable[[], object],
    timeout_s: float = 10.0,
    what: str = "condition",
    poll_s: float = POLL_S,
) -> None:
    """Poll ``predicate`` until it is true; AssertionError naming ``what`` after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not met within {timeout_s} s")
        time.sleep(poll_s)


async def until(
    predicate: Callable[[], object],
    timeout_s: float = 10.0,
    what: str = "condition",
    poll_s: float = POLL_S,
) -> None:
    """:func:`wait_until` for coroutines (the event loop keeps running)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not met within {timeout_s} s")
        await asyncio.sleep(poll_s)
