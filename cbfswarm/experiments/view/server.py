"""``cbfswarm view``: the page, served on 127.0.0.1, fed frames over a websocket.

One asyncio server (the ``websockets`` library) answers plain HTTP for the page
(``/``, ``/view.js``) and the websocket ``/ws``. Live, Zenoh callbacks feed a
:class:`~cbfswarm.experiments.view.model.SwarmModel` and every connected page receives
a frame every ``1 / FRAME_RATE_HZ`` s (``{"kind": "live", "frame": ...}``). A replay
reads the recording first, samples a frame every ``1 / FRAME_RATE_HZ`` s of recorded
time, and sends them all once (``{"kind": "replay", "frames": [...]}``); the page's
slider and play button move through them.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import json
import logging
import threading
import time
from collections.abc import Callable
from importlib import resources
from typing import Any

from cbfswarm.errors import MissingExtraError
from cbfswarm.experiments.observe import MessageReader
from cbfswarm.experiments.recording import Recording
from cbfswarm.experiments.view.model import SwarmModel, ViewSettings
from cbfswarm.wire import swarm_key

__all__ = [
    "FRAME_RATE_HZ",
    "HOST",
    "ViewServer",
    "replay_frames",
    "require_websockets",
    "subscribe_model",
]

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
"""The view listens on loopback only."""

FRAME_RATE_HZ = 10.0
"""Frames per second sent to the page (live) or sampled from a recording (replay)."""

_PAGES = {"/": ("index.html", "text/html"), "/view.js": ("view.js", "text/javascript")}


def require_websockets() -> Any:
    """The ``websockets`` package, or MissingExtraError naming the extra."""
    try:
        return importlib.import_module("websockets.asyncio.server")
    except ModuleNotFoundError:
        raise MissingExtraError(
            "view", "the browser view needs the websockets package: pip install 'cbfswarm[view]'"
        ) from None


def _page(name: str) -> bytes:
    return resources.files("cbfswarm.experiments.view").joinpath("static", name).read_bytes()


def replay_frames(recording: Recording, settings: ViewSettings) -> list[dict[str, Any]]:
    """A frame every ``1 / FRAME_RATE_HZ`` s of the recording (and its last instant),
    from the first instant every robot has a pose."""
    reader = MessageReader("view", log)
    info = recording.run_info()
    stored = info.get("robot_ids")
    model = SwarmModel(settings, [str(r) for r in stored] if isinstance(stored, list) else ())
    frames: list[dict[str, Any]] = []
    period_s = 1.0 / FRAME_RATE_HZ
    next_s: float | None = None
    last_s = 0.0
    for recorded in recording.messages():
        last_s = recorded.log_time_s
        if next_s is None:
            next_s = last_s
        while last_s >= next_s:
            frame = model.frame(next_s)
            robots = frame["robots"]
            if frames or (robots and all(robot["x"] is not None for robot in robots)):
                frames.append(frame)
            next_s += period_s
        message = reader.recorded(recorded.key, recorded.payload)
        if message is not None:
            model.add(last_s, message)
    if next_s is not None:
        frames.append(model.frame(last_s))
    return frames


class ViewServer:
    """Serves the page and its frames (see the module doc).

    Args:
        port: TCP port on 127.0.0.1 (0: any free one; :attr:`port` tells which).
        model: Live: the model Zenoh feeds (frames are taken from it).
        frames: Replay: every frame, sent once to each page.
        title: Shown on the page (the swarm, or the recording's file name).
    """

    def __init__(
        self,
        port: int,
        *,
        model: SwarmModel | None = None,
        frames: list[dict[str, Any]] | None = None,
        title: str = "cbfswarm",
    ) -> None:
        require_websockets()
        if (model is None) == (frames is None):
            raise ValueError("give a model (live) or frames (replay)")
        self.requested_port = port
        self.port = 0
        self.model = model
        self.frames = frames
        self.title = title
        self._clients: set[Any] = set()
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        """Where the page is (once :meth:`wait_ready` returned)."""
        return f"http://{HOST}:{self.port}/"

    # ------------------------------------------------------------------ http + ws
    def _process_request(self, connection: Any, request: Any) -> Any:
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            return None  # the websocket handshake goes on
        page = _PAGES.get(path)
        if page is None:
            return connection.respond(404, "not found\n")
        name, media_type = page
        response = connection.respond(200, "")
        response.body = _page(name)
        del response.headers["Content-Type"]
        del response.headers["Content-Length"]
        response.headers["Content-Type"] = f"{media_type}; charset=utf-8"
        response.headers["Content-Length"] = str(len(response.body))
        response.headers["Cache-Control"] = "no-store"
        return response

    async def _handler(self, connection: Any) -> None:
        hello = {"kind": "hello", "title": self.title, "replay": self.frames is not None}
        await connection.send(json.dumps(hello))
        if self.frames is not None:
            await connection.send(json.dumps({"kind": "replay", "frames": self.frames}))
        self._clients.add(connection)
        try:
            await connection.wait_closed()
        finally:
            self._clients.discard(connection)

    async def _push_frames(self, model: SwarmModel) -> None:
        from websockets.asyncio.server import broadcast

        period_s = 1.0 / FRAME_RATE_HZ
        while True:
            await asyncio.sleep(period_s)
            if self._clients:
                frame = model.frame(time.time())
                broadcast(self._clients, json.dumps({"kind": "live", "frame": frame}))

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        async with serve(
            self._handler,
            HOST,
            self.requested_port,
            process_request=self._process_request,
            max_size=1 << 20,
        ) as server:
            self.port = int(next(iter(server.sockets)).getsockname()[1])
            pusher = (
                asyncio.ensure_future(self._push_frames(self.model))
                if self.model is not None
                else None
            )
            self._ready.set()
            try:
                await self._stop.wait()
            finally:
                if pusher is not None:
                    pusher.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await pusher

    # ------------------------------------------------------------------ lifecycle
    def run(self, on_ready: Callable[[ViewServer], None] | None = None) -> None:
        """Serve until :meth:`stop` (from another thread) or Ctrl-C; blocks."""
        loop = asyncio.new_event_loop()
        self._loop = loop
        task = loop.create_task(self._serve())
        if on_ready is not None:
            loop.call_soon(self._call_when_ready, on_ready)
        try:
            loop.run_until_complete(task)
        except BaseException:
            if self._stop is not None:
                loop.call_soon(self._stop.set)
                with contextlib.suppress(BaseException):
                    loop.run_until_complete(task)
            raise
        finally:
            self._ready.set()
            loop.close()

    def _call_when_ready(self, on_ready: Callable[[ViewServer], None]) -> None:
        if self._ready.is_set():
            on_ready(self)
        elif self._loop is not None:
            self._loop.call_later(0.01, self._call_when_ready, on_ready)

    def stop(self) -> None:
        """Stop serving (thread-safe)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(stop.set)


def subscribe_model(session: Any, swarm: str, model: SwarmModel) -> list[Any]:
    """Feed ``model`` from ``cbfswarm/<swarm>/**`` on ``session``; returns the
    subscribers (undeclare them when done)."""
    reader = MessageReader("view", log)

    def on_sample(sample: Any) -> None:
        message = reader.sample(sample)
        if message is not None:
            model.add(time.time(), message)

    return [session.declare_subscriber(swarm_key(swarm), on_sample)]
