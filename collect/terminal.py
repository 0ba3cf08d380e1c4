"""`TerminalKeys`: raw key reading from a terminal (works headless and over SSH; no display, no X); `StatusLine`:
a one-line live status redrawn in place, with messages printed above it.

Puts the terminal in cbreak mode without echo, reads whatever bytes are waiting (``select`` with no wait) and
decodes them into key names: letters and digits, ``space``, ``enter``, ``esc``, ``ctrl-c``, the arrows (both
``ESC [ A`` and ``ESC O A`` forms). Restores the terminal on exit, also after an exception.
"""

from __future__ import annotations

import os
import select
import shutil
import sys
import termios
import time
import tty

_ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}


def decode(data: bytes) -> list[str]:
    """Key names in a chunk of terminal input."""
    keys: list[str] = []
    i = 0
    while i < len(data):
        b = data[i]
        if b == 0x1B:
            if i + 2 < len(data) and data[i + 1] in (0x5B, 0x4F) and chr(data[i + 2]) in _ARROWS:
                keys.append(_ARROWS[chr(data[i + 2])])
                i += 3
                continue
            keys.append("esc")
        elif b in (0x0D, 0x0A):
            keys.append("enter")
        elif b == 0x20:
            keys.append("space")
        elif b == 0x03:
            keys.append("ctrl-c")
        elif 0x21 <= b < 0x7F:
            keys.append(chr(b).lower())
        i += 1
    return keys


class TerminalKeys:
    """Non-blocking key reader for the controlling terminal (``stdin`` must be a TTY)."""

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stdin
        self.fd = self.stream.fileno()
        self._saved = None

    @staticmethod
    def available(stream=None) -> bool:
        s = stream or sys.stdin
        try:
            return os.isatty(s.fileno())
        except (AttributeError, OSError, ValueError):
            return False

    def __enter__(self) -> TerminalKeys:
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        attrs = termios.tcgetattr(self.fd)
        attrs[3] &= ~(termios.ECHO | termios.ISIG)  # no echo; ^C arrives as a key, handled as quit
        termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._saved is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    def poll(self) -> list[str]:
        data = b""
        while select.select([self.fd], [], [], 0)[0]:
            chunk = os.read(self.fd, 1024)
            if not chunk:
                break
            data += chunk
        return decode(data)


class StatusLine:
    """A status line redrawn in place (carriage return, erase line) at most ``rate`` times a second; `print` puts a
    message on its own line above it. Lines are cut to the terminal's width so they never wrap."""

    def __init__(self, stream=None, rate: float = 5.0) -> None:
        self.stream = stream or sys.stdout
        self.min_interval = 1.0 / rate
        self._text = ""
        self._drawn = 0.0

    def _width(self) -> int:
        return max(20, shutil.get_terminal_size((120, 24)).columns - 1)

    def update(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        self._text = text
        if force or now - self._drawn >= self.min_interval:
            self._drawn = now
            self.stream.write("\r\x1b[2K" + text[: self._width()])
            self.stream.flush()

    def print(self, message: str) -> None:
        self.stream.write("\r\x1b[2K" + message + "\r\n")
        self.update(self._text, force=True)

    def close(self) -> None:
        """Leave the last status on screen and move below it."""
        self.stream.write("\r\n")
        self.stream.flush()
