"""Fixtures shared by the test modules (helpers live in :mod:`tests.support`).

A test module takes what it shares with others from here (fixtures) or from
``tests.support`` (plain helpers), never from another test module
(tests/test_test_modules.py checks that).

Every test also gets two guards (autouse): the signal handlers it found are restored
afterwards (the CLI's ``main`` may change SIGINT's when it was started ignored), and a
child process it started and left running is killed and fails the test.

``scripts/test`` runs the suite on every core (pytest-xdist, ``--dist loadgroup``):
:func:`pytest_collection_modifyitems` keeps on one worker, one after another, the tests
that share a fixture broader than a test, the namespace-bed tests, and the big realtime
swarms (marked ``realtime_swarm``): :mod:`tests.support.parallel`.
"""

from __future__ import annotations

import os
import signal
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from cbfswarm import wire
from tests.support import messages, parallel, waiting
from tests.support.netbed import make_bed
from tests.support.zenoh import session_pair

__all__ = ["make_bed"]  # the network-namespace test bed fixture (tests/support/netbed.py)

# --------------------------------------------------------------------------------------
# Zenoh sessions on loopback
# --------------------------------------------------------------------------------------


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two connected peer sessions on 127.0.0.1: (the one listening, the one connected).

    Which side is which is up to the test (simulator and agents, relay and listener).
    """
    with session_pair() as (first, second, _):
        yield first, second


@pytest.fixture(scope="module")
def module_sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """:func:`sessions` shared by a module's tests (each test then uses its own swarm)."""
    with session_pair() as (first, second, _):
        yield first, second


@pytest.fixture
def swarm() -> str:
    """A swarm id no other test uses (keys of tests sharing sessions do not mix)."""
    return f"t{uuid.uuid4().hex[:12]}"


# --------------------------------------------------------------------------------------
# Waiting and building messages
# --------------------------------------------------------------------------------------


@pytest.fixture
def wait_until() -> Callable[..., None]:
    """:func:`tests.support.waiting.wait_until`: poll a predicate until it holds (or fail
    after its timeout, naming what was awaited) instead of sleeping and hoping."""
    return waiting.wait_until


@pytest.fixture
def make_pose() -> Callable[..., wire.Pose]:
    """:func:`tests.support.messages.pose`: ``make_pose(robot, x, y, tick=None, stamp=None)``."""
    return messages.pose


# --------------------------------------------------------------------------------------
# Guards
# --------------------------------------------------------------------------------------

_GUARDED_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@pytest.fixture(autouse=True)
def _restore_signal_handlers() -> Iterator[None]:
    """A test calling the CLI in-process may install handlers: put the old ones back."""
    before = {signum: signal.getsignal(signum) for signum in _GUARDED_SIGNALS}
    yield
    for signum, handler in before.items():
        if signal.getsignal(signum) is not handler and handler is not None:
            signal.signal(signum, handler)


def _running_children() -> list[int]:
    """PIDs of this process's children that still run (zombies are reaped, not listed)."""
    me = os.getpid()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        state, parent = fields[0], int(fields[1])
        if parent == me and state != "Z":
            found.append(int(entry.name))
    return found


@pytest.fixture(autouse=True)
def _no_child_outlives_its_test() -> Iterator[None]:
    """Fail a test that leaves a child process running (after killing it)."""
    if not Path("/proc").is_dir():  # pragma: no cover - Linux only, like CI
        yield
        return
    before = set(_running_children())
    yield
    left = [pid for pid in _running_children() if pid not in before]
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
    assert not left, f"child processes outlived the test (killed): {left}"


# --------------------------------------------------------------------------------------
# Parallel runs (pytest-xdist)
# --------------------------------------------------------------------------------------


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under ``--dist loadgroup``, an ``xdist_group`` for the tests that must share a
    worker (:func:`tests.support.parallel.groups_of`); the others go wherever a worker
    is free."""
    if config.pluginmanager.has_plugin("xdist"):
        parallel.assign_groups(items)
