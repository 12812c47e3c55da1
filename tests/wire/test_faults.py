"""The fault injector: loss, delay, jitter and reordering of publications."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from cbfswarm.cli.options import faults_from_args
from cbfswarm.errors import InvalidParameterError
from cbfswarm.wire.faults import FaultConfig, FaultInjector
from tests.support.waiting import wait_until
from tests.support.zenoh import Inbox


class Recorder:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.delivered: list[tuple[int, float]] = []

    def sender(self, index: int) -> Callable[[], None]:
        def send() -> None:
            with self.lock:
                self.delivered.append((index, time.monotonic()))

        return send

    def wait(self, count: int, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.delivered) >= count:
                    return
            time.sleep(0.01)
        raise AssertionError(f"only {len(self.delivered)} of {count} delivered")


def test_drop_loses_about_the_asked_fraction_and_counts_it() -> None:
    injector = FaultInjector(FaultConfig(drop=0.2, seed=3))
    recorder = Recorder()
    for i in range(5000):
        injector.put(recorder.sender(i))
    injector.close()
    stats = injector.stats
    assert stats.offered == 5000 and stats.dropped + len(recorder.delivered) == 5000
    # Binomial(5000, 0.2): mean 1000, sd 28; 5 sd either way.
    assert 860 <= stats.dropped <= 1140
    assert [i for i, _ in recorder.delivered] == sorted(i for i, _ in recorder.delivered)


def test_delay_holds_every_message_at_least_that_long() -> None:
    injector = FaultInjector(FaultConfig(delay_ms=80.0))
    recorder = Recorder()
    offered = {}
    for i in range(20):
        offered[i] = time.monotonic()
        injector.put(recorder.sender(i))
    recorder.wait(20)
    injector.close()
    for i, at in recorder.delivered:
        assert at - offered[i] >= 0.08
    assert [i for i, _ in recorder.delivered] == list(range(20))  # no jitter: in order
    assert injector.stats.delayed == 20 and injector.stats.reordered == 0


def test_jitter_reorders_and_counts_it() -> None:
    injector = FaultInjector(FaultConfig(delay_ms=1.0, jitter_ms=50.0, seed=1))
    recorder = Recorder()
    for i in range(200):
        injector.put(recorder.sender(i))
        time.sleep(0.001)
    recorder.wait(200)
    injector.close()
    order = [i for i, _ in recorder.delivered]
    assert order != sorted(order) and sorted(order) == list(range(200))
    assert injector.stats.reordered > 0


def test_closing_loses_what_is_still_in_flight() -> None:
    """A message held when close() runs is never delivered, nor one offered after it.

    Message 2, offered with message 0 by another injector that stays open and held a
    little longer, marks the moment by which message 0 would have arrived. The check
    needs close() to return before message 0 was due; on a machine so loaded that it
    did not, the attempt proves nothing and is repeated. (This was a bare 0.1 s window
    against a 5 s delay, which could not see a delivery close() failed to cancel.)
    """
    delay_s = 0.2
    for _ in range(5):
        injector = FaultInjector(FaultConfig(delay_ms=1000.0 * delay_s))
        control = FaultInjector(FaultConfig(delay_ms=1000.0 * (delay_s + 0.1)))
        recorder = Recorder()
        offered_at = time.monotonic()
        injector.put(recorder.sender(0))
        control.put(recorder.sender(2))
        injector.close()
        held_when_closed = time.monotonic() < offered_at + delay_s
        injector.put(recorder.sender(1))
        recorder.wait(1)
        control.close()
        if held_when_closed:
            break
    assert held_when_closed, "close() never ran before the message was due"
    assert [i for i, _ in recorder.delivered] == [2]
    assert recorder.delivered[0][1] - offered_at >= delay_s + 0.1
    assert injector.stats.offered == 2 and injector.stats.delayed == 1


def test_faults_through_a_real_zenoh_publisher(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    first, second = sessions
    inbox = Inbox(bytes)
    sub = second.declare_subscriber("t/faulty", inbox)
    publisher = first.declare_publisher("t/faulty")
    try:
        wait_until(lambda: publisher.matching_status.matching, what="the subscription known")
        injector = FaultInjector(FaultConfig(drop=0.5, delay_ms=20.0, seed=7))
        for i in range(200):
            injector.put(lambda i=i: publisher.put(str(i).encode()))
        expected = 200 - injector.stats.dropped  # drops are decided when offered
        wait_until(lambda: len(inbox.items) >= expected, what=f"{expected} deliveries")
        injector.close()
    finally:
        sub.undeclare()
        publisher.undeclare()
    assert len(inbox.items) == expected and injector.stats.failed == 0
    assert 50 < injector.stats.dropped < 150


@pytest.mark.parametrize(
    "kwargs", [{"drop": 1.0}, {"drop": -0.1}, {"drop": float("nan")}, {"delay_ms": -1.0}]
)
def test_bad_fault_settings_are_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(InvalidParameterError):
        FaultConfig(**kwargs)


def test_no_fault_flags_means_no_injector() -> None:
    import argparse

    assert faults_from_args(argparse.Namespace(drop=0.0, delay_ms=0.0, jitter_ms=0.0)) is None
