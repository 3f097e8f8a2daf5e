"""Exceptions of the SfM pipeline: one line each, printed as-is by the CLI."""

from __future__ import annotations

__all__ = ["SfmError", "SfmInputError", "SfmCancelled", "PositioningCollapsed"]


class SfmError(Exception):
    """The reconstruction cannot go on; the message is one line for people."""


class SfmInputError(SfmError, ValueError):
    """The input tracks, sizes or intrinsics are unusable (shape, NaN, too few, ...)."""


class SfmCancelled(SfmError):
    """The progress callback asked the run to stop."""


class PositioningCollapsed(SfmError):
    """Global positioning found no translation the tracks support (points on the cameras)."""


class SecondBasinAbandoned(SfmError):
    """The focal search's second basin's run headed for the best basin: it would repeat it."""
