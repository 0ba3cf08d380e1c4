"""Recorded teleop-device streams: the exact reports a device sent, with their times, in a JSON-lines file.

The first line describes the device (``{"format": "dp3-device-stream", "version": 1, "kind": "spacemouse", "model":
..., "vendor_id": ..., "product_id": ..., ...}`` — a gamepad adds its axis ranges); every other line is one raw
report, ``{"t": seconds since the stream began, "report": "<hex bytes>"}``, or the failure a read ended with,
``{"t": ..., "error": "ENODEV"}`` (an unplugged device) or ``"EIO"``. `ReplayTransport` hands the reports out at
their recorded times, so a replay goes through a device's parser exactly as the live device's reports do; a
`RecordingTransport` wrapped around a live transport writes such a file while the device is used.
"""

from __future__ import annotations

import errno
import json
import os
import threading
import time
from pathlib import Path

from dp3_toolkit.collect.errors import DeviceError
from dp3_toolkit.collect.hardware.teleop_device import Transport

FORMAT = "dp3-device-stream"


def read_stream(path: str | os.PathLike) -> tuple[dict, list[tuple[float, bytes | str]]]:
    """The header and the ``(t, report bytes | error name)`` entries of a stream file."""
    p = Path(path)
    if not p.is_file():
        raise DeviceError(f"{p}: no such device stream (record one with --device-log, or give a live device)")
    entries: list[tuple[float, bytes | str]] = []
    with p.open() as f:
        try:
            header = json.loads(f.readline() or "null")
        except json.JSONDecodeError:
            header = None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise DeviceError(f"{p}: not a device stream (its first line must be a {FORMAT!r} header)")
        for n, line in enumerate(f, start=2):
            if not line.strip():
                continue
            try:
                e = json.loads(line)
                t = float(e["t"])
                entries.append((t, e["error"]) if "error" in e else (t, bytes.fromhex(e["report"])))
            except (json.JSONDecodeError, KeyError, ValueError, TypeError) as exc:
                raise DeviceError(f"{p} line {n}: not a report ({exc}); each line is "
                                  f'{{"t": seconds, "report": "hex"}} or {{"t": seconds, "error": "ENODEV"}}') from None
    if any(b[0] < a[0] for a, b in zip(entries, entries[1:])):
        raise DeviceError(f"{p}: report times go backwards; a stream is in the order the device sent it")
    return header, entries


def write_stream(path: str | os.PathLike, info: dict, entries) -> Path:
    """Write a stream file: ``entries`` are ``(t, report bytes)`` or ``(t, "ENODEV")`` pairs."""
    p = Path(path)
    with p.open("w") as f:
        f.write(json.dumps({"format": FORMAT, "version": 1, **info}) + "\n")
        for t, r in entries:
            f.write(json.dumps({"t": round(float(t), 6), **({"error": r} if isinstance(r, str)
                                                              else {"report": bytes(r).hex()})}) + "\n")
    return p


class ReplayTransport(Transport):
    """A stream file replayed on the wall clock from the first `read` (``speed`` × real time)."""

    def __init__(self, path: str | os.PathLike, speed: float = 1.0) -> None:
        header, self.entries = read_stream(path)
        self.info = {k: v for k, v in header.items() if k not in ("format", "version")}
        self.info["path"] = f"file:{path}"
        self.speed = float(speed)
        self._i = 0
        self._t0: float | None = None

    def read(self, timeout: float) -> bytes | None:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        if self._i >= len(self.entries):
            raise EOFError
        t, report = self.entries[self._i]
        due = self._t0 + t / self.speed
        if due > now + timeout:
            time.sleep(timeout)
            return None
        if due > now:
            time.sleep(due - now)
        self._i += 1
        if isinstance(report, str):
            raise OSError(getattr(errno, report, errno.EIO), f"{report} (recorded)")
        return report


class RecordingTransport(Transport):
    """Passes a live transport's reports through and writes them to a stream file as they arrive."""

    def __init__(self, inner: Transport, path: str | os.PathLike) -> None:
        self.inner = inner
        self.info = inner.info
        self._f = Path(path).open("w")
        self._f.write(json.dumps({"format": FORMAT, "version": 1, **inner.info}) + "\n")
        self._t0: float | None = None
        self._lock = threading.Lock()

    def _t(self) -> float:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        return now - self._t0

    def read(self, timeout: float) -> bytes | None:
        try:
            r = self.inner.read(timeout)
        except OSError as exc:
            self._write({"t": round(self._t(), 6), "error": errno.errorcode.get(exc.errno or errno.EIO, "EIO")})
            raise
        if r is not None:
            self._write({"t": round(self._t(), 6), "report": r.hex()})
        return r

    def _write(self, entry: dict) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.write(json.dumps(entry) + "\n")
                self._f.flush()

    def close(self) -> None:
        with self._lock:
            self._f.close()
        self.inner.close()
