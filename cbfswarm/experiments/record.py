"""Recording a live swarm: every message on its keys, into an MCAP file.

:class:`SwarmRecorder` subscribes to ``cbfswarm/<swarm>/**`` and to the agents'
liveliness tokens on a Zenoh session. Its callbacks only stamp each sample with the
wall clock and append it to a buffer bounded in bytes (a full buffer drops the sample,
counted per topic and logged at most once a second); one writer thread moves the
buffer into the file (:class:`~cbfswarm.experiments.recording.RecordingWriter`) and
flushes it at least every ``flush_period_s``, so memory stays bounded and a recorder
that is killed loses at most that much. :meth:`SwarmRecorder.stop` writes the rest and
closes the file (summary, footer): call it on Ctrl-C and SIGTERM too
(``cbfswarm record`` and ``cbfswarm launch --record`` do).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cbfswarm.errors import ConfigError
from cbfswarm.experiments.recording import RecordingWriter
from cbfswarm.wire import alive_key, robot_key, sim_tick_key, swarm_key, validate_id
from cbfswarm.wire.keys import (
    ALIVE_TOPIC,
    KEY_PREFIX,
    ROBOT_TOPICS,
    SIM_CELL_TOPIC,
    SIM_NAMESPACE,
    SIM_TICK_TOPIC,
)
from cbfswarm.wire.receive import DropLog

__all__ = [
    "DEFAULT_BUFFER_BYTES",
    "TOPICS",
    "RecordReport",
    "SwarmRecorder",
    "check_topics",
    "parse_topics",
    "topic_keys",
]

log = logging.getLogger(__name__)

DEFAULT_BUFFER_BYTES = 64 << 20
"""Largest amount of payload waiting for the writer thread (64 MiB)."""

FLUSH_PERIOD_S = 1.0
"""The writer hands the file to the OS at least this often (s)."""

_Item = tuple[int, str, bytes | None, bool]  # log time (ns), key, payload, alive

TOPICS = frozenset({*ROBOT_TOPICS, SIM_TICK_TOPIC, SIM_CELL_TOPIC})
"""What can be recorded: every per-robot topic (``alive``: the liveliness tokens), the
simulator's ``tick`` and its grid-cell frames (``cell``)."""


def check_topics(topics: Collection[str]) -> frozenset[str]:
    """``topics`` as a set, or ConfigError naming the unknown ones."""
    chosen = frozenset(topics)
    unknown = sorted(chosen - TOPICS)
    if unknown or not chosen:
        raise ConfigError(f"unknown topic(s) {unknown}; choose from {sorted(TOPICS)}")
    return chosen


def parse_topics(text: str | None) -> frozenset[str] | None:
    """A comma-separated ``--topics`` list (ConfigError for an unknown topic), or None
    (everything) for None."""
    if text is None:
        return None
    return check_topics([t.strip() for t in text.split(",") if t.strip()])


def topic_keys(swarm: str, topics: frozenset[str] | None) -> list[str]:
    """Subscription keys of ``topics`` (``None``: ``cbfswarm/<swarm>/**``, everything)."""
    if topics is None:
        return [swarm_key(swarm)]
    keys = [robot_key(swarm, "*", t) for t in sorted(topics & ROBOT_TOPICS - {ALIVE_TOPIC})]
    if SIM_TICK_TOPIC in topics:
        keys.append(sim_tick_key(swarm))
    if SIM_CELL_TOPIC in topics:
        keys.append(f"{KEY_PREFIX}/{swarm}/{SIM_NAMESPACE}/{SIM_CELL_TOPIC}/**")
    return keys


@dataclass(frozen=True)
class RecordReport:
    """What a recording holds.

    Attributes:
        path: The file.
        messages: Messages written (liveliness changes included).
        channels: Distinct keys recorded.
        dropped: Samples dropped because the buffer was full.
        dropped_by_topic: Those drops per topic (``pose``, ``status``, ``tick``, ...).
        payload_bytes: Payload bytes written (before compression).
        file_bytes: Size of the file once closed.
        duration_s: From the start of the recording to its end (s).
        error: Why writing stopped early (disk full, ...), or ``None``.
    """

    path: Path
    messages: int
    channels: int
    dropped: int
    dropped_by_topic: dict[str, int]
    payload_bytes: int
    file_bytes: int
    duration_s: float
    error: str | None = None

    def summary(self) -> str:
        """One line for the terminal."""
        size_mib = self.file_bytes / (1 << 20)
        per_min = size_mib * 60.0 / self.duration_s if self.duration_s > 0 else 0.0
        return (
            f"recorded {self.messages} messages on {self.channels} keys in "
            f"{self.duration_s:.1f} s to {self.path} ({size_mib:.2f} MiB, "
            f"{per_min:.2f} MiB/min); dropped {self.dropped}"
            + (f" {self.dropped_by_topic}" if self.dropped else "")
        )


class SwarmRecorder:
    """Records everything a swarm sends (see the module doc). Use as a context manager,
    or :meth:`start` then :meth:`stop`.

    Args:
        session: An open Zenoh session (the caller closes it, after :meth:`stop`).
        path: The MCAP file to write.
        swarm: The swarm id (``cbfswarm/<swarm>/**`` is recorded).
        run_info: Extra ``cbfswarm.run`` metadata (string values, e.g. JSON).
        max_buffer_bytes: Payload bytes that may wait for the writer; more are dropped.
        flush_period_s: The file is flushed at least this often (s).
        topics: Record only these topics (:data:`TOPICS`); ``None``: everything of the
            swarm. A key nobody subscribes to costs its publisher nothing in Zenoh, so
            leaving out ``pose`` (which a simulator's ``tick`` repeats) spares the
            simulator one message per robot per tick.
    """

    def __init__(
        self,
        session: Any,
        path: Path,
        swarm: str,
        run_info: dict[str, str] | None = None,
        max_buffer_bytes: int = DEFAULT_BUFFER_BYTES,
        flush_period_s: float = FLUSH_PERIOD_S,
        topics: Collection[str] | None = None,
    ) -> None:
        self.session = session
        self.topics = None if topics is None else check_topics(topics)
        self.path = path
        self.swarm = validate_id("swarm", swarm)
        self.max_buffer_bytes = max_buffer_bytes
        self.flush_period_s = flush_period_s
        self.drops = DropLog(log)
        self._writer = RecordingWriter(path, {"swarm": self.swarm, **(run_info or {})})
        self._cond = threading.Condition()
        self._buffer: deque[_Item] = deque()
        self._buffered_bytes = 0
        self._last_ns = 0
        self._stopping = False
        self._error: str | None = None
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._subscribers: list[Any] = []
        self._started_s = 0.0
        self._report: RecordReport | None = None

    # ------------------------------------------------------------------ callbacks
    def _append(self, key: str, payload: bytes | None, alive: bool) -> None:
        size = 0 if payload is None else len(payload)
        with self._cond:
            if self._stopping:
                return
            if self._error is not None or self._buffered_bytes + size > self.max_buffer_bytes:
                topic = key.rsplit("/", 1)[-1]
                reason = self._error or "recorder buffer full (the disk is slower than the swarm)"
                self.drops.drop("recorder", topic, reason)
                return
            # Stamped under the lock, so the file's order is the time order.
            now_ns = max(time.time_ns(), self._last_ns)
            self._last_ns = now_ns
            self._buffer.append((now_ns, key, payload, alive))
            self._buffered_bytes += size
            self._cond.notify()

    def _on_sample(self, sample: Any) -> None:
        self._append(str(sample.key_expr), sample.payload.to_bytes(), False)

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self._append(str(sample.key_expr), None, sample.kind == zenoh.SampleKind.PUT)

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            with self._cond:
                if not self._buffer and not self._stopping:
                    self._cond.wait(self.flush_period_s)
                batch = list(self._buffer)
                self._buffer.clear()
                self._buffered_bytes = 0
                stopping = self._stopping
            try:
                for log_time_ns, key, payload, alive in batch:
                    if payload is None:
                        self._writer.write_liveliness(key, alive, log_time_ns)
                    else:
                        self._writer.write(key, payload, log_time_ns)
                if time.monotonic() - last_flush >= self.flush_period_s:
                    self._writer.flush()
                    last_flush = time.monotonic()
            except Exception as error:  # disk full, file gone: stop writing, keep counting
                with self._cond:
                    self._error = f"writing {self.path} failed: {error}"
                log.error("%s", self._error)
                return
            if stopping:
                return

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SwarmRecorder:
        """Subscribe and start writing."""
        self._started_s = time.monotonic()
        self._thread.start()
        for key in topic_keys(self.swarm, self.topics):
            self._subscribers.append(self.session.declare_subscriber(key, self._on_sample))
        if self.topics is None or ALIVE_TOPIC in self.topics:
            self._subscribers.append(
                self.session.liveliness().declare_subscriber(
                    alive_key(self.swarm, "*"), self._on_alive, history=True
                )
            )
        return self

    def stop(self) -> RecordReport:
        """Unsubscribe, write what is buffered and close the file (a valid MCAP file
        with its summary). Safe to call twice."""
        if self._report is not None:
            return self._report
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except Exception as failure:  # closing must not lose the file
                log.warning("undeclare failed: %s", failure)
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join()
        with self._cond:
            error = self._error
        by_topic = dict(self.drops.counts)
        dropped = sum(by_topic.values())
        duration_s = time.monotonic() - self._started_s if self._started_s else 0.0
        try:
            self._writer.close(
                {
                    "messages": str(self._writer.messages),
                    "dropped": str(dropped),
                    "dropped_by_topic": ",".join(f"{k}={v}" for k, v in sorted(by_topic.items())),
                    "duration_s": f"{duration_s:.3f}",
                    "error": error or "",
                }
            )
        except OSError as failure:  # disk full at the end: say so, do not hide the run
            error = error or f"closing {self.path} failed: {failure}"
        self._report = RecordReport(
            path=self.path,
            messages=self._writer.messages,
            channels=self._writer.channel_count,
            dropped=dropped,
            dropped_by_topic=by_topic,
            payload_bytes=self._writer.bytes,
            file_bytes=self.path.stat().st_size,
            duration_s=duration_s,
            error=error,
        )
        return self._report

    def __enter__(self) -> SwarmRecorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
