"""Keyboard teleoperation of the end effector: the key map, held-key tracking and the commanded target pose.

The same letters work in the terminal and in the browser; they avoid the browser viewer's camera keys
(W A S D Q E and the arrows), and the terminal also accepts the arrows for x/y.

=========  ==========================  =========  ==========================
key        action                      key        action
=========  ==========================  =========  ==========================
I / K      forward / back (+x / −x)    R / F      yaw left / right
J / L      left / right (+y / −y)      T / G      pitch up / down
U / O      up / down (+z / −z)         Y / H      roll left / right
space      toggle gripper / hand       C / V      close / open
M / N      faster / slower             B          start recording an episode
Enter      save the episode            X          discard the episode
Z          re-record: drop the last    P          reset the scene (new seed)
           saved episode
Esc or ^C  quit (terminal)
=========  ==========================  =========  ==========================

Terminals (and browser hotkeys) send only key presses, repeated at ~30 Hz after the OS's auto-repeat delay. The
first press of a key moves one step (1 cm or ~5°, scaled by the speed), so a tap is precise; once repeats arrive the
key counts as held until shortly after its last repeat, so holding a key moves smoothly at the set speed and
releasing it stops within ~0.15 s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dp3_toolkit.collect.rotations import rotvec_to_matrix

MOTION_KEYS: dict[str, tuple[str, int, float]] = {
    # key: (kind, axis, sign)
    "i": ("move", 0, 1.0), "k": ("move", 0, -1.0), "up": ("move", 0, 1.0), "down": ("move", 0, -1.0),
    "j": ("move", 1, 1.0), "l": ("move", 1, -1.0), "left": ("move", 1, 1.0), "right": ("move", 1, -1.0),
    "u": ("move", 2, 1.0), "o": ("move", 2, -1.0),
    "y": ("turn", 0, 1.0), "h": ("turn", 0, -1.0),
    "t": ("turn", 1, 1.0), "g": ("turn", 1, -1.0),
    "r": ("turn", 2, 1.0), "f": ("turn", 2, -1.0),
}
COMMAND_KEYS: dict[str, str] = {
    "space": "toggle_tool", "c": "close_tool", "v": "open_tool",
    "m": "faster", "n": "slower",
    "b": "start", "enter": "save", "x": "discard", "z": "rerecord", "p": "reset",
    "esc": "quit", "ctrl-c": "quit",
}
KEY_HELP = [
    ("I / K", "forward / back"), ("J / L", "left / right"), ("U / O", "up / down"),
    ("R / F", "yaw"), ("T / G", "pitch"), ("Y / H", "roll"),
    ("space", "toggle gripper"), ("C / V", "close / open"), ("M / N", "faster / slower"),
    ("B", "start episode"), ("Enter", "save"), ("X", "discard"), ("Z", "re-record last"),
    ("P", "reset scene"), ("Esc", "quit"),
]


@dataclass
class HeldKeys:
    """Which motion keys are held, from press events only: a press within ``repeat_window`` of the previous press
    of the same key is an auto-repeat, and a repeating key stays held for ``repeat_hold`` after its last press."""

    repeat_window: float = 0.8
    repeat_hold: float = 0.15
    _last: dict[str, float] = field(default_factory=dict)
    _repeating: set[str] = field(default_factory=set)

    def press(self, key: str, now: float | None = None) -> bool:
        """Record a press; True if it is a first press (the caller moves one step), False for a repeat."""
        now = time.monotonic() if now is None else now
        repeat = key in self._last and now - self._last[key] <= self.repeat_window
        if repeat:
            self._repeating.add(key)
        else:
            self._repeating.discard(key)
        self._last[key] = now
        return not repeat

    def held(self, now: float | None = None) -> set[str]:
        now = time.monotonic() if now is None else now
        for key in list(self._repeating):
            if now - self._last[key] > self.repeat_hold:
                self._repeating.discard(key)
        for key in [k for k, t in self._last.items() if now - t > self.repeat_window]:
            del self._last[key]
        return set(self._repeating)


@dataclass
class TeleopTarget:
    """The commanded TCP pose and tool, integrated from held keys at the control rate."""

    position: np.ndarray
    rotation: np.ndarray
    tool_open: np.ndarray
    tool_closed: np.ndarray
    closed: bool = False
    #: An analog tool command in [0, 1] (a gamepad trigger) while one is given; it overrides ``closed``.
    closure: float | None = None
    speed: float = 0.10  # m/s
    turn_speed: float = 0.6  # rad/s
    step_time: float = 0.1  # a single press moves as far as holding for this long

    @property
    def tool(self) -> np.ndarray:
        if self.closure is not None:
            return self.tool_open + float(self.closure) * (self.tool_closed - self.tool_open)
        return self.tool_closed if self.closed else self.tool_open

    def integrate(self, held: set[str], dt: float) -> None:
        v = np.zeros(3)
        w = np.zeros(3)
        for key in held:
            kind, axis, sign = MOTION_KEYS[key]
            (v if kind == "move" else w)[axis] += sign
        self.position = self.position + self.speed * dt * np.clip(v, -1, 1)
        if w.any():
            self.rotation = rotvec_to_matrix(self.turn_speed * dt * np.clip(w, -1, 1)) @ self.rotation

    def nudge(self, key: str) -> None:
        """One discrete step: a first key press, or an on-screen button click."""
        self.integrate({key}, self.step_time)

    def command(self, name: str) -> None:
        if name in ("toggle_tool", "close_tool", "open_tool"):
            self.closure = None
        if name == "toggle_tool":
            self.closed = not self.closed
        elif name == "close_tool":
            self.closed = True
        elif name == "open_tool":
            self.closed = False
        elif name == "faster":
            self.speed, self.turn_speed = min(self.speed * 1.5, 0.5), min(self.turn_speed * 1.5, 2.0)
        elif name == "slower":
            self.speed, self.turn_speed = max(self.speed / 1.5, 0.01), max(self.turn_speed / 1.5, 0.05)
