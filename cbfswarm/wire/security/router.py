"""``cbfswarm security router``: keep the enforcing router's session open until stopped.

The command opens the router's session from its ``--zenoh-config`` (``router.json5``);
:func:`run_router` only holds it open until SIGINT, SIGTERM or a stop event, and
restores the previous signal handlers afterwards.
"""

from __future__ import annotations

import signal
import threading
from typing import Any

__all__ = ["run_router"]


def run_router(session: Any, stop: threading.Event | None = None) -> int:
    """Keep a router session open until SIGINT/SIGTERM (or ``stop``) arrives."""
    stop = stop or threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        print(f"cbfswarm security router: running as {session.zid()} (Ctrl-C stops)", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
