"""Exceptions of the policy package. Every message says what was refused, where, and how to fix it."""

from __future__ import annotations


class PolicyError(Exception):
    """Base class of every policy error (the command-line tools print it and exit with 1)."""


class TrainingError(PolicyError):
    """A dataset, run folder or setting the trainer refuses."""


class CheckpointError(PolicyError):
    """A checkpoint file that is missing, unreadable, or not a dp3-toolkit checkpoint."""


class DeploymentError(PolicyError):
    """A checkpoint used where it does not fit: another robot layout, camera or point-cloud processing, or an
    observation of the wrong shape."""
