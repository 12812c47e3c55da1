"""Fixtures shared by every test folder."""

from tests.support.netbed import make_bed

__all__ = ["make_bed"]
