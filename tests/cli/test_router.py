"""``cbfswarm router``: a plain Zenoh router process that clients reach each other through."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cbfswarm.cli import main
from cbfswarm.wire.session import free_tcp_port, open_session
from tests.support.zenoh import Inbox

WAIT_S = 30.0


def test_clients_reach_each_other_through_the_router_and_reconnect_after_a_restart() -> None:
    """Two clients (no listener, so no direct link) exchange messages only through the
    router process; the router is killed and started again and the same sessions carry
    messages again; SIGTERM stops it with status 0."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    argv = [sys.executable, "-m", "cbfswarm", "router", "--listen", endpoint]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def start() -> subprocess.Popen[str]:
        router = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        assert router.stdout is not None
        line = router.stdout.readline()
        assert "cbfswarm router: running as" in line and endpoint in line, line
        return router

    router = start()
    try:
        listener = open_session([], [endpoint], mode="client")
        talker = open_session([], [endpoint], mode="client")
        try:
            inbox = Inbox(bytes)
            subscriber = listener.declare_subscriber("test/router/**", inbox)

            def delivered(payload: bytes) -> None:
                deadline = time.monotonic() + WAIT_S
                while payload not in inbox.items:
                    assert time.monotonic() < deadline, f"{payload!r} never delivered"
                    talker.put("test/router/x", payload)
                    time.sleep(0.05)

            delivered(b"before")
            router.kill()  # no goodbye: what a crash looks like to the clients
            router.wait(WAIT_S)
            router = start()
            delivered(b"after the restart")
            subscriber.undeclare()
        finally:
            talker.close()
            listener.close()
        router.send_signal(signal.SIGTERM)
        assert router.wait(WAIT_S) == 0
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()
        for stream in (router.stdout, router.stderr):
            if stream is not None:
                stream.close()


def test_router_refuses_a_config_that_is_not_a_router(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "client.json5"
    config.write_text(json.dumps({"mode": "client"}))
    assert main(["router", "--zenoh-config", str(config)]) == 2
    err = capsys.readouterr().err
    assert "cbfswarm router: error:" in err and "mode is 'client'" in err
    assert main(["router", "--listen", "garbage"]) == 2
    assert "Endpoints must be of the form" in capsys.readouterr().err
