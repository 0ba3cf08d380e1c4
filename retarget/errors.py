"""The exceptions `retarget/` raises: each message says what was wrong, where, and how to fix it."""

from __future__ import annotations


class RetargetError(Exception):
    """Base class of every retargeting error."""


class LandmarkError(RetargetError, ValueError):
    """Hand landmarks of the wrong shape, with NaN/inf values, or otherwise unusable."""


class SourceError(RetargetError):
    """A hand-tracking source that cannot be opened or read (unknown kind, missing file, missing extra)."""


class HandModelError(RetargetError):
    """A MuJoCo model that lacks what the retargeter needs (palm body, wrist or fingertip sites)."""
