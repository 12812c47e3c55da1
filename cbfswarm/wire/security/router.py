"""``cbfswarm security router``: keep the enforcing router's session open until stopped.

The command opens the router's session from its ``--zenoh-config`` (``router.json5``);
:func:`run_router` only holds it open until SIGINT, SIGTERM or a stop event, and
restores the previous signal handlers afterwards.
"""

from __future__ import annotations

import threading
from typing import Any

from cbfswarm.wire.router import serve_router

__all__ = ["run_router"]


def run_router(session: Any, stop: threading.Event | None = None) -> int:
    """Keep a router session open until SIGINT/SIGTERM (or ``stop``) arrives."""
    return serve_router(session, "cbfswarm security router", stop=stop)
