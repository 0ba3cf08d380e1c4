"""`TeleopDevice`: a 6-DoF teleoperation device read in the background, and the `DeviceReading` it yields.

A reading is the device's state after every report it has sent so far, in one convention for every device: six
axes in [−1, 1] in the **device frame** (x to the operator's right, y away from the operator, z up; rotations
right-handed about those axes), the names of the buttons held, and an analog tool command in [0, 1] where the device
has one (a gamepad trigger). A reader's thread polls its `Transport` at ≥ 100 Hz; `reading()` never blocks. Every
change of the buttons held is also queued with its time (`button_changes`), so a tap shorter than a control period
is not lost between two ticks.

The transport is the live device (hidapi for a SpaceMouse, a ``/dev/input/event*`` file descriptor for a gamepad)
or a recorded stream (`device_stream.ReplayTransport`), so a recording goes through exactly the parsing code the
live device does. A read error or an unplugged device makes `reading()` raise `DeviceError`, which names the device
and what happened; the caller holds the robot.
"""

from __future__ import annotations

import errno
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

import numpy as np

from dp3_toolkit.collect.errors import DeviceError

AXES = ("x", "y", "z", "rx", "ry", "rz")


@dataclass(frozen=True)
class DeviceReading:
    """``axes`` (6,) in [−1, 1] (device frame), ``buttons`` held, ``tool`` in [0, 1] or None (no analog tool
    control), ``received`` (s, monotonic) when the last report arrived, ``reports`` counted so far."""

    axes: np.ndarray
    buttons: frozenset[str] = frozenset()
    tool: float | None = None
    received: float = 0.0
    reports: int = 0


class Transport(ABC):
    """Where a reader's raw reports come from: a live device or a recording of one."""

    #: What the stream comes from (kind, model, vendor/product ids, path, axis ranges): kept with a recording.
    info: dict

    @abstractmethod
    def read(self, timeout: float) -> bytes | None:
        """The next raw report, waiting at most ``timeout`` s; None if none came. Raises OSError when the device
        fails or is unplugged, EOFError when a recording has ended."""

    def close(self) -> None:
        """Release the device."""


class TeleopDevice(ABC):
    """A device read by a background thread: `start`, then `reading()` every control tick, then `close`."""

    kind = "device"
    #: Every button the device has, by our name, in the order help texts list them.
    buttons: tuple[str, ...] = ()

    def __init__(self, transport: Transport, poll_hz: float = 250.0) -> None:
        self.transport = transport
        self.info = dict(transport.info)
        self.poll_timeout = 1.0 / poll_hz
        self._lock = threading.Lock()
        self._state = self.initial()
        self._reports = 0
        self._received = 0.0
        self._error: BaseException | None = None
        self._changes: deque[tuple[float, frozenset[str]]] = deque(maxlen=256)
        self._ended = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: Monotonic times at which the reader came back from the transport (the polling rate's evidence).
        self.polls = 0

    @property
    def name(self) -> str:
        return str(self.info.get("model") or self.kind)

    @abstractmethod
    def initial(self) -> DeviceReading:
        """The reading before any report (axes at rest, no button)."""

    @abstractmethod
    def apply(self, report: bytes, state: DeviceReading) -> DeviceReading:
        """The reading after one raw report: the device's parser."""

    # ---- the reader thread -------------------------------------------------------------------------------------
    def start(self) -> TeleopDevice:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name=f"{self.kind} reader", daemon=True)
            self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self.transport.read(self.poll_timeout)
                self.polls += 1
                if raw is not None:
                    self.feed(raw)
            except EOFError:
                with self._lock:
                    self._ended = True
                return
            except Exception as exc:  # OSError from the device, or a report the parser cannot read
                with self._lock:
                    self._error = exc
                return

    def feed(self, raw: bytes, at: float | None = None) -> DeviceReading:
        """Apply one raw report that arrived at ``at`` (monotonic s; now by default) — what the reader thread does
        with each report it reads."""
        with self._lock:
            s = self.apply(raw, self._state)
            self._reports += 1
            self._received = time.monotonic() if at is None else at
            if s.buttons != self._state.buttons:
                self._changes.append((self._received, s.buttons))
            self._state = DeviceReading(s.axes, s.buttons, s.tool, self._received, self._reports)
            return self._state

    def button_changes(self) -> list[tuple[float, frozenset[str]]]:
        """Every change of the buttons held since the last call, in order: ``(time, buttons held after it)``."""
        with self._lock:
            out = list(self._changes)
            self._changes.clear()
            return out

    def reading(self) -> DeviceReading:
        """The newest state. Raises `DeviceError` once the device has failed; it stays failed."""
        with self._lock:
            if self._error is not None:
                where = self.info.get("path")
                raise DeviceError(f"{self.name}{f' ({where})' if where else ''}: {describe(self._error)} after "
                                  f"{self._reports} reports") from self._error
            return self._state

    @property
    def ended(self) -> bool:
        """A recorded stream was read to its end (a live device never ends)."""
        with self._lock:
            return self._ended

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self.transport.close()


def describe(exc: BaseException) -> str:
    """What a reader's exception means for the operator."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENODEV, errno.EIO, errno.ENXIO, errno.ESHUTDOWN):
        return f"the device was unplugged or stopped answering ({errno.errorcode.get(exc.errno, exc.errno)})"
    if isinstance(exc, OSError):
        return f"read error: {exc.strerror or exc}"
    return f"a report could not be read: {exc}"


def signed16(lo: int, hi: int) -> int:
    """A little-endian int16 from its two bytes."""
    v = lo | (hi << 8)
    return v - 0x10000 if v & 0x8000 else v
