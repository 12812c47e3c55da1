"""The recording file: every message a swarm sent, in an MCAP file (docs/record.md).

MCAP is the robotics log format that Foxglove, the rosbag2 tooling and many analysis
libraries read. A cbfswarm recording has one channel per Zenoh key
(``cbfswarm/<swarm>/<robot>/<topic>``, ``cbfswarm/<swarm>/sim/tick``, ...), named after
the key. Each message is the payload exactly as it travelled (message encoding
``msgpack``), with its receive time (wall clock, ns) as ``log_time``; each channel's
schema is a JSON Schema (schema encoding ``jsonschema``) generated from the message's
declared fields, so a tool that does not know cbfswarm can decode and check it.
Liveliness tokens (``.../alive``) are channels of message encoding ``json`` carrying
``{"alive": true}`` or ``{"alive": false}``. Two metadata records: ``cbfswarm.run``
(what the recorder knew of the run at the start: swarm, and with ``cbfswarm launch
--record`` the scenario and the configuration) and ``cbfswarm.recorder`` (written when
the file is closed: messages written and dropped).

:class:`RecordingWriter` writes such a file; :func:`open_recording` reads one back, with
a one-line :class:`RecordingError` for a file that is missing, not MCAP, truncated or
not a cbfswarm recording. Both need the ``mcap`` package (``pip install
'cbfswarm[record]'``).
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from cbfswarm import __version__
from cbfswarm.errors import ConfigError, MissingExtraError
from cbfswarm.wire import KEY_PREFIX
from cbfswarm.wire.keys import ALIVE_TOPIC
from cbfswarm.wire.messages import message_json_schema, message_type_of_key

__all__ = [
    "LIVELINESS_ENCODING",
    "MESSAGE_ENCODING",
    "RECORDER_METADATA",
    "RUN_METADATA",
    "SCHEMA_ENCODING",
    "RecordedMessage",
    "Recording",
    "RecordingError",
    "RecordingWriter",
    "open_recording",
    "require_mcap",
]

MESSAGE_ENCODING = "msgpack"
"""Message encoding of every cbfswarm channel (the MCAP registry's ``msgpack``)."""

SCHEMA_ENCODING = "jsonschema"
"""Schema encoding of the cbfswarm channels' schemas."""

LIVELINESS_ENCODING = "json"
"""Message encoding of the liveliness channels (``{"alive": true | false}``)."""

RUN_METADATA = "cbfswarm.run"
"""Metadata record written at the start: what the recorder knew of the run."""

RECORDER_METADATA = "cbfswarm.recorder"
"""Metadata record written at the end: counts of messages written and dropped."""

CHUNK_SIZE_BYTES = 1 << 20
"""A chunk is compressed and written once it holds this much (or at each flush)."""

_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(ConfigError):
    """A recording cannot be read (missing, not MCAP, truncated, not cbfswarm's)."""


def require_mcap() -> Any:
    """The ``mcap`` package, or MissingExtraError naming the extra that brings it."""
    try:
        return importlib.import_module("mcap")
    except ModuleNotFoundError:
        raise MissingExtraError(
            "record",
            "MCAP recordings need the mcap package: pip install 'cbfswarm[record]'",
        ) from None


def _schema_of(key: str) -> tuple[str, str, bytes] | None:
    """(schema name, encoding, data) of a key's channel, or None (liveliness)."""
    cls = message_type_of_key(key)
    if cls is None:
        return None
    data = json.dumps(message_json_schema(cls), indent=1).encode("utf-8")
    return f"cbfswarm.{cls.__name__}", SCHEMA_ENCODING, data


class RecordingWriter:
    """Writes an MCAP recording (see the module doc). Not thread-safe: one writer thread.

    Args:
        path: The file to create (replaced if it exists).
        run_info: The ``cbfswarm.run`` metadata (string values).
        chunk_size: Bytes of messages per compressed chunk.
    """

    def __init__(
        self, path: Path, run_info: dict[str, str], chunk_size: int = CHUNK_SIZE_BYTES
    ) -> None:
        require_mcap()
        from mcap.writer import CompressionType, Writer

        self.path = path
        try:
            self._stream: IO[bytes] = path.open("wb")
        except OSError as error:
            raise ConfigError(f"{path}: cannot write it: {error.strerror}") from None
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"cbfswarm {__version__}")
        self._writer.add_metadata(RUN_METADATA, {"cbfswarm_version": __version__, **run_info})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.messages = 0
        self.bytes = 0
        self.closed = False

    def _channel(self, key: str) -> int:
        channel = self._channels.get(key)
        if channel is not None:
            return channel
        schema = _schema_of(key)
        if schema is None:
            schema_id = 0
            encoding = LIVELINESS_ENCODING if key.endswith(f"/{ALIVE_TOPIC}") else "unknown"
        else:
            name, schema_encoding, data = schema
            schema_id = self._schemas.get(name, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(name, schema_encoding, data)
                self._schemas[name] = schema_id
            encoding = MESSAGE_ENCODING
        channel = self._writer.register_channel(key, encoding, schema_id)
        self._channels[key] = channel
        self._sequence[channel] = 0
        return channel

    @property
    def channel_count(self) -> int:
        """Channels registered so far (one per key)."""
        return len(self._channels)

    def write(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """One message received on ``key`` at ``log_time_ns`` (wall clock, ns)."""
        channel = self._channel(key)
        sequence = self._sequence[channel]
        self._sequence[channel] = sequence + 1
        self._writer.add_message(channel, log_time_ns, payload, log_time_ns, sequence)
        self.messages += 1
        self.bytes += len(payload)

    def write_liveliness(self, key: str, alive: bool, log_time_ns: int) -> None:
        """A liveliness token appeared (``alive``) or went away on ``key``."""
        self.write(key, b'{"alive": true}' if alive else b'{"alive": false}', log_time_ns)

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS, so a recorder
        killed later loses nothing written so far (the mcap writer has no public call
        for this: it closes chunks only when full)."""
        self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
        self._stream.flush()

    def close(self, recorder_info: dict[str, str]) -> None:
        """Write the ``cbfswarm.recorder`` metadata, the summary and the footer."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.add_metadata(RECORDER_METADATA, recorder_info)
            self._writer.finish()
        finally:
            self._stream.close()


@dataclass(frozen=True)
class RecordedMessage:
    """One recorded message.

    Attributes:
        log_time_ns: When the recorder received it (wall clock, ns since the epoch).
        key: The Zenoh key it came on (the channel's topic).
        payload: The payload as it travelled.
        encoding: The channel's message encoding (``msgpack`` or ``json``).
    """

    log_time_ns: int
    key: str
    payload: bytes
    encoding: str

    @property
    def log_time_s(self) -> float:
        """``log_time_ns`` in seconds."""
        return self.log_time_ns * 1e-9


@dataclass
class Recording:
    """A recording opened by :func:`open_recording`.

    Attributes:
        path: The file.
        metadata: Metadata records by name (``cbfswarm.run``, ``cbfswarm.recorder``).
        channels: Message encoding of each channel topic.
        message_counts: Messages per channel topic (from the summary; ``None`` for a
            truncated file, which has none).
        truncated: The file has no footer (the recorder was killed); only the messages
            of the chunks before the cut are read.
    """

    path: Path
    metadata: dict[str, dict[str, str]]
    channels: dict[str, str]
    message_counts: dict[str, int] | None
    truncated: bool = False
    _messages: list[RecordedMessage] | None = field(default=None, repr=False)

    def run_info(self) -> dict[str, Any]:
        """The ``cbfswarm.run`` metadata with its JSON values decoded."""
        info: dict[str, Any] = {}
        for key, value in self.metadata.get(RUN_METADATA, {}).items():
            try:
                info[key] = json.loads(value)
            except ValueError:
                info[key] = value
        return info

    def messages(self) -> Iterator[RecordedMessage]:
        """Every message, in receive order."""
        if self._messages is not None:
            yield from self._messages
            return
        from mcap.reader import make_reader

        with self.path.open("rb") as stream:
            reader = make_reader(stream)
            try:
                for _, channel, message in reader.iter_messages(log_time_order=True):
                    yield RecordedMessage(
                        message.log_time, channel.topic, message.data, channel.message_encoding
                    )
            except Exception as error:  # mcap raises McapError, struct.error, zstd errors
                raise RecordingError(f"{self.path}: corrupt MCAP file: {error}") from None


def open_recording(path: Path, *, allow_truncated: bool = False) -> Recording:
    """Open a cbfswarm recording for reading.

    Args:
        path: The MCAP file.
        allow_truncated: Accept a file without a footer (a recorder that was killed):
            its messages up to the last complete chunk are read into memory.

    Raises:
        RecordingError: in one line: no such file, not an MCAP file, truncated (without
            ``allow_truncated``), corrupt, or not a cbfswarm recording.
        MissingExtraError: the mcap package is not installed.
    """
    require_mcap()
    try:
        size = path.stat().st_size
        with path.open("rb") as stream:
            head = stream.read(len(_MAGIC))
            stream.seek(max(0, size - len(_MAGIC)))
            tail = stream.read(len(_MAGIC))
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except OSError as error:
        raise RecordingError(f"{path}: cannot read it: {error.strerror}") from None
    if head != _MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with MCAP's magic)")
    if tail != _MAGIC or size < 2 * len(_MAGIC):
        if not allow_truncated:
            raise RecordingError(
                f"{path}: truncated MCAP file ({size} bytes, no footer: the recorder was "
                "stopped before it closed the file); --allow-truncated reads the messages "
                "before the cut"
            )
        recording = _read_truncated(path)
    else:
        recording = _read_summary(path)
    _check_cbfswarm(recording)
    return recording


def _read_summary(path: Path) -> Recording:
    from mcap.reader import make_reader

    with path.open("rb") as stream:
        reader = make_reader(stream)
        try:
            summary = reader.get_summary()
            metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
        except Exception as error:  # McapError, struct.error, ...
            raise RecordingError(f"{path}: corrupt MCAP file: {error}") from None
    if summary is None:
        raise RecordingError(f"{path}: MCAP file without a summary section")
    channels = {channel.topic: channel.message_encoding for channel in summary.channels.values()}
    counts: dict[str, int] = {}
    if summary.statistics is not None:
        for channel_id, count in summary.statistics.channel_message_counts.items():
            topic = summary.channels[channel_id].topic
            counts[topic] = counts.get(topic, 0) + count
    return Recording(path, metadata, channels, counts)


def _read_truncated(path: Path) -> Recording:
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    metadata: dict[str, dict[str, str]] = {}
    channels: dict[int, Channel] = {}
    messages: list[RecordedMessage] = []
    with path.open("rb") as stream:
        try:
            for record in StreamReader(stream).records:
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels[record.channel_id]
                    messages.append(
                        RecordedMessage(
                            record.log_time, channel.topic, record.data, channel.message_encoding
                        )
                    )
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
        except Exception:  # the cut (EndOfFile, a half-written chunk): keep what came before
            pass
    messages.sort(key=lambda m: m.log_time_ns)
    topics = {channel.topic: channel.message_encoding for channel in channels.values()}
    return Recording(path, metadata, topics, None, truncated=True, _messages=messages)


def _check_cbfswarm(recording: Recording) -> None:
    ours = [
        topic
        for topic, encoding in recording.channels.items()
        if encoding == MESSAGE_ENCODING and topic.startswith(f"{KEY_PREFIX}/")
    ]
    if ours or RUN_METADATA in recording.metadata:
        return
    found = ", ".join(f"{topic} ({encoding})" for topic, encoding in recording.channels.items())
    raise RecordingError(
        f"{recording.path}: not a cbfswarm recording: no msgpack channel on a "
        f"{KEY_PREFIX}/... key and no {RUN_METADATA} metadata"
        + (f" (its {len(recording.channels)} channel(s): {found[:200]})" if found else "")
    )
