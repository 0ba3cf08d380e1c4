"""Exceptions of the dataset package. Every message names the store (and the field) and says how to fix it."""

from __future__ import annotations


class DatasetError(Exception):
    """Base class of every dataset error."""


class NotADatasetError(DatasetError):
    """The path is missing, or is not a zarr store in DP3's layout."""


class IncompatibleDatasetError(DatasetError):
    """An append or merge whose keys, shapes, dtypes or metadata differ from the store's."""


class InvalidEpisodeError(DatasetError):
    """An episode to append with mismatched lengths, missing keys or non-finite values."""


class CorruptDatasetError(DatasetError):
    """A chunk that cannot be decoded, or arrays that contradict each other."""


class InvalidCropError(DatasetError, ValueError):
    """A crop box whose lower corner is not strictly below its upper corner, or not finite."""


class InvalidPointCountError(DatasetError, ValueError):
    """A point count for farthest point sampling that is not a positive integer."""


class LeRobotFormatError(DatasetError):
    """A LeRobot folder that cannot be read (version, no depth, no camera model) or an export that is refused."""
