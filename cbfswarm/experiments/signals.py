"""SIGTERM that unwinds like Ctrl-C, for commands that must clean up when stopped."""

from __future__ import annotations

import signal
import threading
from typing import Any

__all__ = ["sigterm_interrupts"]


def sigterm_interrupts(terminated: list[bool]) -> Any:
    """Make SIGTERM unwind like Ctrl-C (a KeyboardInterrupt in the main thread), so a
    command stops what it started (children, a recording) instead of dying mid-way;
    ``terminated`` records that it came. Only the first SIGTERM interrupts (a second one
    must not cut the cleanup short). Returns the previous handler, or None off the main
    thread (handlers cannot be set there)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def on_sigterm(signum: int, frame: Any) -> None:
        if not terminated:
            terminated.append(True)
            raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, on_sigterm)
