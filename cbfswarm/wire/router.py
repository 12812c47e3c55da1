"""Holding a Zenoh router session open: the body of ``cbfswarm router`` and
``cbfswarm security router``.

eclipse-zenoh on PyPI ships no ``zenohd``; a Python session in ``mode: "router"`` routes
for its clients (and enforces a config's access control) for as long as it is open.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Sequence
from typing import Any

__all__ = ["serve_router"]


def serve_router(
    session: Any, name: str, listen: Sequence[str] = (), stop: threading.Event | None = None
) -> int:
    """Keep ``session`` open until SIGINT/SIGTERM (or ``stop``); 0.

    Prints one line once it routes (``NAME: running as ZID ...``), which a supervisor
    can wait for; restores the previous signal handlers afterwards.
    """
    stop = stop or threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        where = f" on {', '.join(listen)}" if listen else ""
        print(f"{name}: running as {session.zid()}{where} (Ctrl-C stops)", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
