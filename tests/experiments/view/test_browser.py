"""The browser view in a real browser: headless Chromium (Debian's) loads the page while
a real multi-process swarm runs, or while a recording is replayed; the screenshot must
show the robots in their status colours where the page says it drew them, at the
places the simulator puts them."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from cbfswarm import wire
from cbfswarm.coordinator.goals import GoalIssuer
from cbfswarm.experiments.observe import STATUS_COLOURS
from cbfswarm.sim.trajectory import Trajectory
from cbfswarm.wire.session import open_session
from tests.support.browser import ViewProcess, chromium_page
from tests.support.launching import CLI, assert_all_stopped, endpoint_of_running, running_swarm
from tests.support.recording import AGENTS

SWARM_16 = 16
SCREENSHOT_ENV = "CBFSWARM_VIEW_SCREENSHOT"
"""Set to a path to keep the 16-robot screenshot (docs/figures/view16.png is one)."""


def _rgb(colour: str) -> tuple[int, int, int]:
    return tuple(int(colour[i : i + 2], 16) for i in (1, 3, 5))  # type: ignore[return-value]


def _shows_colour(image: Image.Image, at: list[float], colour: str, box: int = 2) -> bool:
    """Some pixel within ``box`` px of ``at`` has ``colour`` (to 12 per channel)."""
    want = np.array(_rgb(colour))
    x, y = round(at[0]), round(at[1])
    patch = np.asarray(image.convert("RGB"))[y - box : y + box + 1, x - box : x + box + 1]
    return bool((np.abs(patch.reshape(-1, 3).astype(int) - want).max(axis=1) <= 12).any())


def _check_drawn(shot: Path, drawn: list[dict[str, Any]]) -> None:
    image = Image.open(shot)
    for robot in drawn:
        assert robot["colour"] == STATUS_COLOURS[robot["cls"]], robot
        assert _shows_colour(image, robot["probePage"], robot["colour"]), (
            f"{robot['id']}: no {robot['cls']} pixel at {robot['probePage']}"
        )


class _Ticks:
    """The simulator's ticks as a test client sees them (receive time, poses)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seen: list[tuple[float, dict[str, tuple[float, float]]]] = []

    def __call__(self, sample: Any) -> None:
        tick = wire.SimTick.decode(sample.payload.to_bytes())
        with self.lock:
            self.seen.append((time.time(), {p.robot: (p.x_m, p.y_m) for p in tick.poses}))

    def around(
        self, when_s: float, *, before_s: float, after_s: float
    ) -> list[dict[str, tuple[float, float]]]:
        """The poses of the ticks received from ``before_s`` before to ``after_s`` after."""
        with self.lock:
            return [p for t, p in self.seen if when_s - before_s <= t <= when_s + after_s]

    def last(self) -> dict[str, tuple[float, float]]:
        with self.lock:
            return self.seen[-1][1]


@pytest.mark.realtime_swarm
def test_the_live_view_shows_a_running_swarm_in_chromium(tmp_path: Path) -> None:
    out = tmp_path / "swarm"
    shot = tmp_path / "view16.png"
    # --hold: on a loaded machine Chromium may come up after the robots are home, so the
    # swarm must stay up; the binding pairs are then made on demand by sending every
    # robot across the circle once the page draws.
    with running_swarm(out, SWARM_16, "--hold") as (launcher, _):
        endpoint = endpoint_of_running(out)
        ticks = _Ticks()
        session = open_session(listen=[], connect=[endpoint])
        view = ViewProcess([*CLI, "view", "--connect", endpoint, "--port", "0"])
        try:
            subscriber = session.declare_subscriber(wire.sim_tick_key("swarm"), ticks)
            with chromium_page() as page, GoalIssuer(session, "swarm", "test") as issuer:
                page.goto(view.url)
                page.wait_for_function(
                    "() => { const v = window.cbfswarmView;"
                    f" return v.frames >= 30 && v.drawn.length === {SWARM_16}"
                    " && v.chartPoints >= 20; }",
                    timeout=120_000,
                )
                if not page.evaluate("() => window.cbfswarmView.frame.pairs.length > 0"):
                    for robot, (x, y) in ticks.last().items():
                        issuer.send(robot, -x, -y)
                page.wait_for_function(
                    "() => window.cbfswarmView.frame.pairs.length > 0", timeout=120_000
                )
                page.evaluate("() => { window.cbfswarmView.hold = true; }")  # one frame
                page.screenshot(path=str(shot))
                state = page.evaluate(
                    "() => ({drawn: window.cbfswarmView.drawn, frame: window.cbfswarmView.frame,"
                    " text: document.querySelector('aside').innerText})"
                )
            subscriber.undeclare()
        finally:
            session.close()
            assert view.stop() == 0, view.stderr
            launcher.send_signal(signal.SIGINT)
            launcher.communicate(timeout=60)
    assert_all_stopped(out)
    frame, drawn = state["frame"], state["drawn"]
    ids = [f"r{i}" for i in range(SWARM_16)]
    assert sorted(r["id"] for r in drawn) == sorted(ids)
    # Each robot is drawn at a pose the simulator gave it shortly before the frame (on
    # a loaded machine the view may lag the test's own subscriber by a second or so,
    # hence a window in time, and an exact match in place).
    recent = ticks.around(frame["t"], before_s=3.0, after_s=1.0)
    assert recent, "no simulator tick near the frame's time"
    for robot in frame["robots"]:
        gap = min(
            np.hypot(robot["x"] - p[robot["id"]][0], robot["y"] - p[robot["id"]][1]) for p in recent
        )
        assert gap < 1e-6, (robot, gap)
        assert robot["goal"] is not None and robot["token"] is not None
    # The screenshot shows each robot in its status colour where the page drew it.
    _check_drawn(shot, drawn)
    assert frame["tick_hz"] > 5 and frame["latency_ms"] is not None and frame["dmin"] > 0.1
    assert "Hz" in state["text"] and "ms" in state["text"]
    keep = os.environ.get(SCREENSHOT_ENV)
    if keep:
        shutil.copy(shot, keep)


def test_a_recording_replays_with_a_slider_and_play(
    recorded_lockstep: tuple[Path, Path], tmp_path: Path
) -> None:
    out, recording = recorded_lockstep
    trajectory = Trajectory.load(out / "trajectory.npz")
    view = ViewProcess([*CLI, "view", str(recording), "--port", "0"])
    try:
        with chromium_page() as page:
            page.goto(view.url)
            page.wait_for_function("() => window.cbfswarmView.frames > 10", timeout=30_000)
            assert page.is_visible("#slider") and page.is_visible("#play")
            count = page.evaluate("() => window.cbfswarmView.frames")

            def robots_at(index: int) -> dict[str, list[float]]:
                page.eval_on_selector(
                    "#slider",
                    "(s, i) => { s.value = i; s.dispatchEvent(new Event('input')); }",
                    index,
                )
                frame = page.evaluate("() => window.cbfswarmView.frame")
                return {r["id"]: [r["x"], r["y"]] for r in frame["robots"]}

            start, end = robots_at(0), robots_at(count - 1)
            shot = tmp_path / "replay.png"
            page.screenshot(path=str(shot))
            _check_drawn(shot, page.evaluate("() => window.cbfswarmView.drawn"))
            robots_at(0)
            page.click("#play")
            page.wait_for_function("() => window.cbfswarmView.index >= 5", timeout=10_000)
            assert page.inner_text("#play") == "pause"
    finally:
        assert view.stop() == 0, view.stderr
    ids = trajectory.robot_ids
    assert sorted(start) == sorted(ids) and len(ids) == AGENTS
    for i, robot in enumerate(ids):
        np.testing.assert_allclose(start[robot], trajectory.positions[0, i], atol=1e-9)
        np.testing.assert_allclose(end[robot], trajectory.positions[-1, i], atol=1e-9)


@pytest.mark.parametrize("path", ["/", "/view.js"])
def test_the_page_is_served_on_loopback_only(
    recorded_lockstep: tuple[Path, Path], path: str
) -> None:
    import urllib.request

    _, recording = recorded_lockstep
    view = ViewProcess([*CLI, "view", str(recording), "--port", "0"])
    try:
        assert view.url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(view.url.rstrip("/") + path, timeout=10) as answer:
            body = answer.read().decode()
            kind = answer.headers["Content-Type"]
        assert ("text/html" if path == "/" else "text/javascript") in kind
        assert ("cbfswarmView" in body) if path == "/view.js" else ("view.js" in body)
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(view.url + "nothing", timeout=10)
    finally:
        assert view.stop() == 0, view.stderr


def test_a_port_in_use_is_a_one_line_error(recorded_lockstep: tuple[Path, Path]) -> None:
    import socket
    import subprocess

    _, recording = recorded_lockstep
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(
            [*CLI, "view", str(recording), "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert done.returncode == 2, done.stderr
    line = done.stderr.strip()
    assert line.startswith("cbfswarm view: error: cannot serve on 127.0.0.1:") and "\n" not in line
