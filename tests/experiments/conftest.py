"""Fixtures of the experiment tests."""

from tests.support.recording import recorded_lockstep

__all__ = ["recorded_lockstep"]
