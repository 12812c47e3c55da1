"""Debian's Chromium, headless, driven by Playwright (its own browser download unused)."""

from __future__ import annotations

import shutil
import signal
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = "/usr/bin/chromium"
"""Debian's package ``chromium`` (scripts/test installs it)."""

CHROMIUM_FLAGS = [
    "--no-sandbox",  # root, as on CI
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    # Without these Chromium dials out at start; this machine's network refuses it.
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@contextmanager
def chromium_page(width: int = 1260, height: int = 880) -> Iterator[Any]:
    """A page of a fresh headless Chromium (its own empty profile), closed afterwards."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (scripts/test does)")
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="cbfswarm-chromium-")
    try:
        with sync_playwright() as playwright:
            context = playwright.chromium.launch_persistent_context(
                profile,
                executable_path=CHROMIUM,
                headless=True,
                args=CHROMIUM_FLAGS,
                viewport={"width": width, "height": height},
            )
            try:
                yield context.pages[0] if context.pages else context.new_page()
            finally:
                context.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


class ViewProcess:
    """``cbfswarm view`` in the background; :attr:`url` once it serves."""

    def __init__(self, argv: list[str]) -> None:
        self.stderr = ""
        self.process = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        assert self.process.stdout is not None
        line = self.process.stdout.readline()
        if " at http://" not in line:
            self.stop()
            raise AssertionError(f"cbfswarm view did not serve: {line!r} {self.stderr!r}")
        self.url = line.split(" at ", 1)[1].split(" ", 1)[0]

    def stop(self) -> int:
        """SIGINT (Ctrl-C), then SIGKILL if it does not go; its exit status."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                _, self.stderr = self.process.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                _, self.stderr = self.process.communicate()
        return self.process.returncode
