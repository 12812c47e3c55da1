"""Link faults in the kernel's packet path: loss, delay, jitter, reordering (a netem
stand-in built on NFQUEUE).

``tc qdisc ... netem`` needs the kernel's ``sch_netem``, which some kernels (this
project's CI machines among them) are built without. Netfilter's NFQUEUE is there
wherever iptables is: an iptables rule hands every packet of a link to a queue, and a
process decides each packet's fate (``NF_ACCEPT`` or ``NF_DROP``) and *when* to give it
back. Holding the verdict is a real delay inside the kernel: the sending socket has
already sent the packet, TCP's timers run, retransmissions and ACKs go through the
same queue. Verdicts for packets held for different times come back out of order, so
jitter reorders packets as netem's jitter does.

One :class:`LinkEmulator` serves any number of network namespaces (one netlink socket
bound in each, opened with ``setns``), each with an uplink queue (the namespace's
``OUTPUT``) and a downlink queue (its ``INPUT``). It is run as a process by
:class:`cbfswarm.experiments.netbed.Bed` (``python -m cbfswarm.experiments.netbed.linkem``)
and controlled with one JSON object per line on its standard input::

    {"op": "attach", "netns": "NS"}            -> "attached NS"
    {"op": "shape", "netns": "NS", "up": {...}, "down": {...}}   -> "shaped NS"
    {"op": "stats"}                           -> "stats {...}"
    {"op": "quit"}                            (or end of input)

where ``up``/``down`` are :class:`LinkFaults` fields (``loss``, ``delay_ms``,
``jitter_ms``, ``reorder``, ``seed``). It answers on standard output, one line per
request, and ``error MESSAGE`` when a request fails. It exits when its input closes,
so it never outlives the process that started it.

The protocol (``linux/netfilter/nfnetlink_queue.h``) is spoken directly over a netlink
socket, so nothing beyond the standard library is needed. Linux only, as root.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import heapq
import json
import math
import os
import random
import selectors
import signal
import socket
import struct
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["DOWNLINK_QUEUE", "UPLINK_QUEUE", "LinkEmulator", "LinkFaults", "LinkStats", "main"]

UPLINK_QUEUE = 0
"""Queue number of a namespace's outgoing packets (iptables ``OUTPUT``)."""
DOWNLINK_QUEUE = 1
"""Queue number of a namespace's incoming packets (iptables ``INPUT``)."""

QUEUE_MAXLEN = 20_000
"""Packets the kernel holds per queue before it drops (netem's default limit is 1000)."""

# linux/netlink.h, linux/netfilter/nfnetlink.h, linux/netfilter/nfnetlink_queue.h
_NETLINK_NETFILTER = 12
_NLMSG_ERROR = 2
_NLM_F_REQUEST = 0x1
_NLM_F_ACK = 0x4
_NFNL_SUBSYS_QUEUE = 3
_NFQNL_MSG_PACKET = 0
_NFQNL_MSG_VERDICT = 1
_NFQNL_MSG_CONFIG = 2
_NFQA_PACKET_HDR = 1
_NFQA_VERDICT_HDR = 2
_NFQA_CFG_CMD = 1
_NFQA_CFG_PARAMS = 2
_NFQA_CFG_QUEUE_MAXLEN = 3
_NFQNL_CFG_CMD_BIND = 1
_NFQNL_CFG_CMD_UNBIND = 2
_NFQNL_COPY_META = 1
_NF_DROP = 0
_NF_ACCEPT = 1
_CLONE_NEWNET = 0x40000000
_NFNL_VERSION = 0


@dataclass(frozen=True)
class LinkFaults:
    """What one direction of a link does to its packets (netem's knobs).

    Attributes:
        loss: Probability a packet is dropped, in [0, 1).
        delay_ms: Delay added to every packet that is not dropped (ms).
        jitter_ms: Each packet's delay is ``delay_ms`` plus a uniform draw in
            ``[-jitter_ms, +jitter_ms]`` (never below 0): packets overtake each other.
        reorder: Probability a packet skips the delay (netem's ``reorder``): it
            overtakes the packets held before it.
        seed: Seed of the draws (``None``: from the OS).
    """

    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder: float = 0.0
    seed: int | None = None

    def __post_init__(self) -> None:
        for name in ("loss", "reorder"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value < 1.0):
                raise ValueError(f"{name} must be in [0, 1), got {value!r}")
        for name in ("delay_ms", "jitter_ms"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")

    @property
    def active(self) -> bool:
        return bool(self.loss or self.delay_ms or self.jitter_ms or self.reorder)

    def describe(self) -> str:
        """netem-like text: ``loss 20% delay 100ms 20ms``."""
        parts = []
        if self.loss:
            parts.append(f"loss {100 * self.loss:g}%")
        if self.delay_ms or self.jitter_ms:
            parts.append(
                f"delay {self.delay_ms:g}ms" + (f" {self.jitter_ms:g}ms" * bool(self.jitter_ms))
            )
        if self.reorder:
            parts.append(f"reorder {100 * self.reorder:g}%")
        return " ".join(parts) or "none"


@dataclass
class LinkStats:
    """Packets of one queue so far."""

    offered: int = 0
    dropped: int = 0
    delayed: int = 0
    reordered: int = 0
    """Released before a packet that arrived earlier (overtook it)."""


@dataclass
class _Queue:
    number: int
    faults: LinkFaults = field(default_factory=LinkFaults)
    rng: random.Random = field(default_factory=random.Random)
    stats: LinkStats = field(default_factory=LinkStats)
    last_release_s: float = -math.inf
    """Release time of the latest packet scheduled so far (reordering is counted
    against it)."""

    def shape(self, faults: LinkFaults) -> None:
        self.faults = faults
        self.rng = random.Random(faults.seed)


class _Namespace:
    """One network namespace's netlink socket and its two queues."""

    def __init__(self, name: str, sock: socket.socket) -> None:
        self.name = name
        self.sock = sock
        self.queues = {n: _Queue(n) for n in (UPLINK_QUEUE, DOWNLINK_QUEUE)}


def _setns(fd: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, _CLONE_NEWNET) != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"setns: {os.strerror(code)}")


@contextlib.contextmanager
def _in_netns(name: str) -> Iterator[None]:
    """Run the block in network namespace ``name`` (``/run/netns/NAME``); sockets opened
    inside stay bound to it after the block."""
    with open("/proc/self/ns/net", "rb") as home:
        with open(f"/run/netns/{name}", "rb") as target:
            _setns(target.fileno())
        try:
            yield
        finally:
            _setns(home.fileno())


def _attr(kind: int, payload: bytes) -> bytes:
    length = 4 + len(payload)
    return struct.pack("=HH", length, kind) + payload + b"\0" * (-length % 4)


def _message(msg_type: int, flags: int, queue: int, attrs: bytes, seq: int = 0) -> bytes:
    body = struct.pack("=BBH", socket.AF_UNSPEC, _NFNL_VERSION, socket.htons(queue)) + attrs
    header = struct.pack("=IHHII", 16 + len(body), msg_type, flags, seq, 0)
    return header + body


def _attrs(data: bytes) -> dict[int, bytes]:
    found: dict[int, bytes] = {}
    offset = 0
    while offset + 4 <= len(data):
        length, kind = struct.unpack_from("=HH", data, offset)
        if length < 4:
            break
        found[kind & 0x3FFF] = data[offset + 4 : offset + length]
        offset += (length + 3) & ~3
    return found


class LinkEmulator:
    """The NFQUEUE side of shaped links in several namespaces (see the module doc)."""

    def __init__(self) -> None:
        self._selector = selectors.DefaultSelector()
        self._namespaces: dict[str, _Namespace] = {}
        self._pending: list[tuple[float, int, str, int, int]] = []
        self._order = 0
        self._seq = 0

    # ------------------------------------------------------------------ control
    def attach(self, netns: str) -> None:
        """Bind both queues of ``netns`` (before any iptables rule sends packets there:
        without a listener the kernel drops them)."""
        if netns in self._namespaces:
            return
        with _in_netns(netns):
            sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, _NETLINK_NETFILTER)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            sock.bind((0, 0))
            # ENOBUFS instead of silently losing verdict requests when we fall behind.
            for queue in (UPLINK_QUEUE, DOWNLINK_QUEUE):
                self._config(
                    sock, queue, _attr(_NFQA_CFG_CMD, struct.pack("!BxH", _NFQNL_CFG_CMD_BIND, 0))
                )
                self._config(
                    sock, queue, _attr(_NFQA_CFG_PARAMS, struct.pack("!IB", 0, _NFQNL_COPY_META))
                )
                self._config(
                    sock, queue, _attr(_NFQA_CFG_QUEUE_MAXLEN, struct.pack("!I", QUEUE_MAXLEN))
                )
        except Exception:
            sock.close()
            raise
        sock.setblocking(False)
        namespace = _Namespace(netns, sock)
        self._namespaces[netns] = namespace
        self._selector.register(sock, selectors.EVENT_READ, namespace)

    def shape(self, netns: str, up: LinkFaults, down: LinkFaults) -> None:
        """Set the faults of both directions of ``netns``'s link (counters are kept)."""
        namespace = self._namespaces[netns]
        namespace.queues[UPLINK_QUEUE].shape(up)
        namespace.queues[DOWNLINK_QUEUE].shape(down)

    def stats(self) -> dict[str, dict[str, dict[str, int]]]:
        """Counters: namespace -> ``up``/``down`` -> :class:`LinkStats` fields."""
        return {
            name: {
                "up": asdict(ns.queues[UPLINK_QUEUE].stats),
                "down": asdict(ns.queues[DOWNLINK_QUEUE].stats),
            }
            for name, ns in self._namespaces.items()
        }

    def close(self) -> None:
        """Release every held packet, unbind the queues, close the sockets."""
        for _, _, name, queue, packet_id in self._pending:
            namespace = self._namespaces.get(name)
            if namespace is not None:
                with contextlib.suppress(OSError):
                    self._verdict(namespace.sock, queue, packet_id, _NF_ACCEPT)
        self._pending.clear()
        for namespace in self._namespaces.values():
            for queue in (UPLINK_QUEUE, DOWNLINK_QUEUE):
                with contextlib.suppress(OSError):
                    namespace.sock.send(
                        _message(
                            (_NFNL_SUBSYS_QUEUE << 8) | _NFQNL_MSG_CONFIG,
                            _NLM_F_REQUEST,
                            queue,
                            _attr(_NFQA_CFG_CMD, struct.pack("!BxH", _NFQNL_CFG_CMD_UNBIND, 0)),
                        )
                    )
            self._selector.unregister(namespace.sock)
            namespace.sock.close()
        self._namespaces.clear()
        self._selector.close()

    # ------------------------------------------------------------------ netlink
    def _config(self, sock: socket.socket, queue: int, attrs: bytes) -> None:
        """A config request, waiting for the kernel's acknowledgement."""
        self._seq += 1
        sock.send(
            _message(
                (_NFNL_SUBSYS_QUEUE << 8) | _NFQNL_MSG_CONFIG,
                _NLM_F_REQUEST | _NLM_F_ACK,
                queue,
                attrs,
                self._seq,
            )
        )
        while True:
            data = sock.recv(65536)
            offset = 0
            while offset + 16 <= len(data):
                length, kind, _, seq, _ = struct.unpack_from("=IHHII", data, offset)
                if kind == _NLMSG_ERROR and seq == self._seq:
                    (code,) = struct.unpack_from("=i", data, offset + 16)
                    if code != 0:
                        raise OSError(
                            -code, f"nfqueue config of queue {queue}: {os.strerror(-code)}"
                        )
                    return
                offset += (length + 3) & ~3

    @staticmethod
    def _verdict(sock: socket.socket, queue: int, packet_id: int, verdict: int) -> None:
        sock.send(
            _message(
                (_NFNL_SUBSYS_QUEUE << 8) | _NFQNL_MSG_VERDICT,
                _NLM_F_REQUEST,
                queue,
                _attr(_NFQA_VERDICT_HDR, struct.pack("!II", verdict, packet_id)),
            )
        )

    def _receive(self, namespace: _Namespace, now: float) -> None:
        while True:
            try:
                data = namespace.sock.recv(1 << 20)
            except BlockingIOError:
                return
            except OSError as error:
                if error.errno == errno.ENOBUFS:  # we fell behind; the kernel dropped some
                    continue
                raise
            offset = 0
            while offset + 20 <= len(data):
                length, kind, _, _, _ = struct.unpack_from("=IHHII", data, offset)
                if length < 20:
                    break
                if kind == (_NFNL_SUBSYS_QUEUE << 8) | _NFQNL_MSG_PACKET:
                    (queue_be,) = struct.unpack_from("=H", data, offset + 18)
                    attrs = _attrs(data[offset + 20 : offset + length])
                    header = attrs.get(_NFQA_PACKET_HDR)
                    queue = namespace.queues.get(socket.ntohs(queue_be))
                    if header is not None and queue is not None:
                        (packet_id,) = struct.unpack_from("!I", header)
                        self._decide(namespace, queue, packet_id, now)
                offset += (length + 3) & ~3

    def _decide(self, namespace: _Namespace, queue: _Queue, packet_id: int, now: float) -> None:
        faults, rng, stats = queue.faults, queue.rng, queue.stats
        stats.offered += 1
        if faults.loss and rng.random() < faults.loss:
            stats.dropped += 1
            self._verdict(namespace.sock, queue.number, packet_id, _NF_DROP)
            return
        delay_s = faults.delay_ms / 1e3
        if faults.jitter_ms:
            delay_s += rng.uniform(-faults.jitter_ms, faults.jitter_ms) / 1e3
        if faults.reorder and rng.random() < faults.reorder:
            delay_s = 0.0
        delay_s = max(0.0, delay_s)
        release = now + delay_s
        if release < queue.last_release_s:
            stats.reordered += 1
        queue.last_release_s = max(queue.last_release_s, release)
        if delay_s <= 0.0:
            self._verdict(namespace.sock, queue.number, packet_id, _NF_ACCEPT)
            return
        stats.delayed += 1
        self._order += 1
        heapq.heappush(
            self._pending, (release, self._order, namespace.name, queue.number, packet_id)
        )

    def _release_due(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            _, _, name, queue, packet_id = heapq.heappop(self._pending)
            namespace = self._namespaces.get(name)
            if namespace is not None:
                # OSError: the packet is gone (its queue was flushed)
                with contextlib.suppress(OSError):
                    self._verdict(namespace.sock, queue, packet_id, _NF_ACCEPT)

    def watch(self, fileobj: Any) -> None:
        """Also wake :meth:`serve_once` when ``fileobj`` is readable (the control input)."""
        self._selector.register(fileobj, selectors.EVENT_READ, None)

    def serve_once(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` (less when a held packet is due) for packets; decide
        on every packet that arrived and release the due ones. Returns whether a
        watched file became readable."""
        now = time.monotonic()
        if self._pending:
            timeout_s = min(timeout_s, max(0.0, self._pending[0][0] - now))
        readable = False
        for key, _ in self._selector.select(timeout_s):
            if isinstance(key.data, _Namespace):
                self._receive(key.data, time.monotonic())
            else:
                readable = True
        self._release_due(time.monotonic())
        return readable


def _faults(data: dict[str, Any] | None) -> LinkFaults:
    return LinkFaults(**(data or {}))


def _handle(emulator: LinkEmulator, line: str) -> str | None:
    """One control request; the answer line, or None to quit."""
    request = json.loads(line)
    op = request.get("op")
    if op == "attach":
        emulator.attach(str(request["netns"]))
        return f"attached {request['netns']}"
    if op == "shape":
        emulator.shape(
            str(request["netns"]), _faults(request.get("up")), _faults(request.get("down"))
        )
        return f"shaped {request['netns']}"
    if op == "stats":
        return "stats " + json.dumps(emulator.stats())
    if op == "quit":
        return None
    raise ValueError(f"unknown op {op!r}")


def main() -> int:
    """Serve requests from standard input (see the module doc) until it closes."""
    # Ctrl-C at the terminal is for the process that controls this one: it closes the
    # input, and the held packets are released then.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    emulator = LinkEmulator()
    control = sys.stdin.fileno()
    os.set_blocking(control, False)
    emulator.watch(control)
    buffered = b""
    try:
        while True:
            if not emulator.serve_once(1.0):
                continue
            try:
                chunk = os.read(control, 65536)
            except BlockingIOError:
                continue
            if not chunk:
                return 0
            buffered += chunk
            while b"\n" in buffered:
                line, buffered = buffered.split(b"\n", 1)
                if not line.strip():
                    continue
                try:
                    answer = _handle(emulator, line.decode())
                except Exception as error:  # one line back, the emulator goes on
                    answer = f"error {type(error).__name__}: {error}".replace("\n", " ")
                if answer is None:
                    return 0
                print(answer, flush=True)
    finally:
        emulator.close()


if __name__ == "__main__":
    sys.exit(main())
