"""A stand-in Duckiebot: a real DTPS (dtps-http) node on 127.0.0.1 that takes wheel commands.

It exposes the one topic the ``duckietown-sdk`` motors driver pushes to,
``/<robot>/actuator/wheels/base/pwm_filtered/`` (a pushable DTPS queue, as on a DB21's
switchboard), decodes every pushed value as a ``duckietown_messages`` ``DifferentialPWM``
(which rejects duty cycles outside [-1, 1], as the robot does) and prints it as one JSON
line on stdout. It does not move anything and has no 1 s wheel watchdog.

Run as ``python -m tests.support.dtps_robot --robot NAME --port PORT``; prints
``{"event": "ready", ...}`` once the topic exists, then ``{"event": "pwm", "left": ...,
"right": ..., "t": ...}`` per command. :class:`DtpsRobot` runs it as a subprocess for tests
and stops it by its handle.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

WHEELS_TOPIC = ("actuator", "wheels", "base", "pwm_filtered")
"""Path of the wheels topic below ``/<robot>/`` (``DTPSMotorsDriver`` in duckietown-sdk)."""

_REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class PwmSample:
    """One received command: duty cycles in [-1, 1], and the arrival time (s, time.time())."""

    left: float
    right: float
    t_s: float


class DtpsRobot:
    """The stand-in robot as a subprocess, with the commands it received."""

    def __init__(self, robot: str, port: int) -> None:
        self.robot = robot
        self.port = port
        self.samples: list[PwmSample] = []
        self.errors: list[str] = []
        self._cond = threading.Condition()
        self._process: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()

    def start(self, timeout_s: float = 30.0) -> DtpsRobot:
        env = dict(os.environ, PYTHONPATH=str(_REPO), PYTHONUNBUFFERED="1")
        self._ready.clear()
        self._process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tests.support.dtps_robot",
                "--robot",
                self.robot,
                "--port",
                str(self.port),
            ],
            cwd=_REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, args=(self._process,), daemon=True)
        self._reader.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise AssertionError(f"DTPS robot on port {self.port} not ready in {timeout_s} s")
        return self

    def _read(self, process: subprocess.Popen[str]) -> None:
        assert process.stdout is not None
        for line in process.stdout:
            try:
                event: dict[str, Any] = json.loads(line)
            except json.JSONDecodeError:
                continue
            if event.get("event") == "ready":
                self._ready.set()
            elif event.get("event") == "pwm":
                with self._cond:
                    self.samples.append(PwmSample(event["left"], event["right"], event["t"]))
                    self._cond.notify_all()
            elif event.get("event") == "error":
                with self._cond:
                    self.errors.append(str(event.get("reason")))
                    self._cond.notify_all()

    def wait_for(
        self, predicate: Callable[[list[PwmSample]], bool], timeout_s: float = 10.0
    ) -> list[PwmSample]:
        """Wait until ``predicate(samples)`` holds; returns a copy of the samples."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self.samples):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"condition not met in {timeout_s} s; received {self.samples[-5:]}"
                        f" (of {len(self.samples)}), errors {self.errors}"
                    )
                self._cond.wait(left)
            return list(self.samples)

    def stop(self) -> None:
        """Stop the subprocess (SIGTERM, then SIGKILL) by its handle."""
        process, self._process = self._process, None
        if process is None:
            return
        process.terminate()
        try:
            process.wait(5.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5.0)
        if self._reader is not None:
            self._reader.join(5.0)

    def __enter__(self) -> DtpsRobot:
        return self.start() if self._process is None else self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def _emit(**event: Any) -> None:
    print(json.dumps(event), flush=True)


async def _serve(robot: str, port: int) -> None:
    from dtps import context
    from dtps_http import RawData
    from duckietown_messages.actuators import DifferentialPWM

    ctx = await context(
        "robot", environment={"DTPS_BASE_ROBOT": f"create:http://127.0.0.1:{port}/"}
    )
    try:
        queue = await ctx.navigate(robot, *WHEELS_TOPIC).queue_create()

        async def on_data(rd: RawData) -> None:
            try:
                message = DifferentialPWM.from_rawdata(rd)
            except Exception as error:  # the robot would reject it too
                _emit(event="error", reason=repr(error))
                return
            _emit(event="pwm", left=message.left, right=message.right, t=time.time())

        await queue.subscribe(on_data)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        _emit(event="ready", robot=robot, port=port)
        await stop.wait()
    finally:
        await ctx.aclose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--robot", required=True)
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args()
    asyncio.run(_serve(args.robot, args.port))


if __name__ == "__main__":
    main()
