"""Exceptions raised by the workcell: one base class so callers can catch every workcell error at once."""

from __future__ import annotations

from dp3_toolkit.dataset.errors import InvalidCropError, InvalidPointCountError  # noqa: F401  (re-exported)


class WorkcellError(Exception):
    """Base class of every error the simulated workcell raises on bad input."""


class UnknownRobotError(WorkcellError, KeyError):
    """A robot name that is not registered."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class UnknownTaskError(WorkcellError, KeyError):
    """A task name that is not registered, or a task that the chosen robot cannot do."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class InvalidCameraError(WorkcellError, ValueError):
    """Camera settings that cannot render (zero or negative resolution, bad field of view)."""


class RobotModelError(WorkcellError, ValueError):
    """A robot MJCF that lacks an element its role mapping names."""


class CalibrationError(WorkcellError, ValueError):
    """A calibration that cannot be made or read: too few or too similar poses, no board seen, a bad file."""


class CameraSourceError(WorkcellError, ValueError):
    """A camera source that cannot deliver frames: no camera, an unknown serial, a recording without depth."""


class DeviceError(WorkcellError, RuntimeError):
    """A teleop device that cannot be found, opened or read: none plugged in, no access to it, unplugged mid-session,
    or a recorded stream that is not one."""
