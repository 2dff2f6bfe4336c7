"""Errors of the SfM package: ValueError subclasses a user can act on (the CLI turns them into one line)."""

from __future__ import annotations


class SfmError(ValueError):
    """Structure from motion could not produce what was asked (names the input and what was expected)."""


class TooFewRegisteredError(SfmError):
    """Fewer than the minimum number of frames (3) were registered into one model."""
