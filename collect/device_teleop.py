"""Teleoperation by a 6-DoF device (SpaceMouse, gamepad): its reading → a motion command → the TCP target, and its
buttons → the recording lifecycle.

Each control tick `DeviceTeleop.step` takes the device's newest `DeviceReading` and

1. shapes each axis: a **deadband** (no motion below it), then a **sensitivity curve** ``|u|^curve`` over the rest
   of the travel (fine control near the centre, full speed at full deflection);
2. applies the **axis lock** (``translation`` only, ``rotation`` only, or none) and the **speed scale**;
3. maps the device frame (x right, y away from the operator, z up) to the robot: the operator stands behind the
   robot looking along its +x, so device forward is base +x and device right is base −y (the keyboard's I/J/U
   directions); in the **tool frame** the same motion turns with the tool (at the home orientation the two frames
   agree);
4. integrates the linear (m/s) and angular (rad/s) velocity into the `TeleopTarget` over the control period — only
   while the **clutch** is engaged (and, on a gamepad, while the **dead-man** button is held): releasing it stops
   the motion in the same tick;
5. turns button presses into commands (`ButtonMap`): the tool, the lifecycle (start · save, discard, re-record,
   reset, quit) and the device's own settings (frame, lock, speed, clutch).

The target starts at the robot's current TCP pose and only ever moves by the integrated velocity, so switching to
the device is bumpless. Everything here is pure computation on readings, tested on recorded report streams.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dp3_toolkit.collect.hardware.teleop_device import DeviceReading, TeleopDevice
from dp3_toolkit.collect.rotations import rotvec_to_matrix
from dp3_toolkit.collect.teleop import TeleopTarget

#: Device frame → robot base frame for an operator behind the robot looking along +x.
DEVICE_TO_BASE = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
LOCKS = ("none", "translation", "rotation")
SCALES = (0.25, 0.5, 1.0, 2.0)
#: Commands the collector handles (the rest change the device's own settings here).
LIFECYCLE = ("start_save", "discard", "rerecord", "reset", "quit")
ACTION_HELP = {
    "toggle_tool": "toggle the gripper / hand", "start_save": "start an episode · save it", "discard": "discard the episode",
    "rerecord": "re-record: drop the last saved episode", "reset": "reset the scene", "quit": "quit",
    "frame": "base / tool frame", "lock": "axis lock: none → translation only → rotation only",
    "lock_translation": "translation only", "lock_rotation": "rotation only", "unlock": "translation and rotation",
    "faster": "faster", "slower": "slower", "speed": "speed ×0.25 / 0.5 / 1 / 2", "clutch": "clutch on / off",
}


@dataclass
class ButtonMap:
    """What each button does: ``press`` fires when it goes down (buttons with no other role), ``tap`` on a release
    before ``long_press`` s, ``hold`` once it has been down ``long_press`` s, ``chord`` when two go down together;
    ``deadman``: motion only while it is held."""

    press: dict[str, str] = field(default_factory=dict)
    tap: dict[str, str] = field(default_factory=dict)
    hold: dict[str, str] = field(default_factory=dict)
    chord: dict[frozenset, str] = field(default_factory=dict)
    deadman: str | None = None
    long_press: float = 0.8

    def lines(self, labels: dict[str, str] | None = None) -> list[tuple[str, str]]:
        """(button, what it does) rows for help texts, in the device's own labels."""
        lab = labels or {}
        name = (lambda b: lab.get(b, b.upper() if len(b) <= 2 else b.capitalize()))
        rows = [(name(b), ACTION_HELP[a]) for b, a in self.press.items()]
        for b, a in self.tap.items():
            held = self.hold.get(b)
            rows.append((name(b), ACTION_HELP[a] + (f"; hold {self.long_press:g} s: {ACTION_HELP[held]}" if held
                                                    else "")))
        rows += [(" + ".join(sorted(name(b) for b in c)), ACTION_HELP[a]) for c, a in self.chord.items()]
        if self.deadman:
            rows.append((name(self.deadman), "dead-man: hold it to move"))
        return rows


SPACEMOUSE_TWO_BUTTONS = ButtonMap(tap={"left": "toggle_tool", "right": "start_save"},
                                   hold={"right": "discard", "left": "reset"},
                                   chord={frozenset({"left", "right"}): "clutch"})
SPACEMOUSE_PRO = ButtonMap(
    press={"1": "discard", "2": "rerecord", "3": "reset", "4": "frame", "esc": "quit", "t": "lock_translation",
           "r": "lock_rotation", "f": "unlock", "lock": "lock_translation", "alt": "clutch", "shift": "slower",
           "ctrl": "faster"},
    tap={"menu": "toggle_tool", "fit": "start_save"}, hold={"fit": "discard"},
    chord={frozenset({"menu", "fit"}): "clutch"})
GAMEPAD = ButtonMap(
    press={"west": "toggle_tool", "south": "start_save", "east": "discard", "back": "rerecord", "start": "reset",
           "home": "quit", "north": "frame", "lstick": "lock", "rstick": "speed"},
    deadman="lb")


def button_map(device: TeleopDevice) -> ButtonMap:
    if device.kind == "gamepad":
        return GAMEPAD
    family = getattr(getattr(device, "model", None), "family", "two-button")
    return SPACEMOUSE_PRO if family == "pro" else SPACEMOUSE_TWO_BUTTONS


@dataclass
class MotionSettings:
    """``speed`` (m/s) and ``turn_speed`` (rad/s) at full deflection and scale 1."""

    speed: float = 0.15
    turn_speed: float = 0.8
    deadband: float = 0.1
    curve: float = 2.0
    frame: str = "base"
    lock: str = "none"
    scale: float = 1.0
    deadman: bool = True
    invert: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not 0 <= self.deadband < 1:
            raise ValueError(f"--deadband must be in [0, 1), got {self.deadband}")
        if not 0.5 <= self.curve <= 4:
            raise ValueError(f"--curve must be in [0.5, 4], got {self.curve}")
        if self.frame not in ("base", "tool"):
            raise ValueError(f"--frame must be base or tool, got {self.frame!r}")
        if self.lock not in LOCKS:
            raise ValueError(f"--lock must be one of {', '.join(LOCKS)}, got {self.lock!r}")
        if not 0 < self.scale <= 4:
            raise ValueError(f"--speed-scale must be in (0, 4], got {self.scale}")
        bad = [a for a in self.invert if a not in ("x", "y", "z", "rx", "ry", "rz")]
        if bad:
            raise ValueError(f"--invert-axes: unknown axis {bad[0]!r} (use x, y, z, rx, ry, rz)")


def shape(u: np.ndarray, deadband: float, curve: float) -> np.ndarray:
    """Deadband, then ``|u|^curve`` over the remaining travel, sign kept: [−1, 1] → [−1, 1]."""
    a = np.abs(u)
    live = np.clip((a - deadband) / (1.0 - deadband), 0.0, 1.0)
    return np.sign(u) * live ** curve


def unshape(f: np.ndarray, deadband: float, curve: float) -> np.ndarray:
    """The deflection that `shape` maps to ``f`` (0 stays 0)."""
    a = np.abs(f)
    return np.where(a > 0, np.sign(f) * (deadband + (1.0 - deadband) * a ** (1.0 / curve)), 0.0)


@dataclass
class DeviceStatus:
    axes: np.ndarray
    buttons: frozenset[str]
    engaged: bool
    frame: str
    lock: str
    scale: float
    moving: bool
    reports: int


class DeviceTeleop:
    """A `TeleopDevice` driving a `TeleopTarget`; `step` once per control period."""

    def __init__(self, device: TeleopDevice, settings: MotionSettings | None = None,
                 buttons: ButtonMap | None = None) -> None:
        self.device = device
        self.settings = settings or MotionSettings()
        self.map = buttons or button_map(device)
        self.clutch = True
        self._down: dict[str, float] = {}
        self._held_fired: set[str] = set()
        self._chorded: set[str] = set()
        self._prev: frozenset[str] = frozenset()
        self._analog_tool = False
        self.status = DeviceStatus(np.zeros(6), frozenset(), True, self.settings.frame, self.settings.lock,
                                   self.settings.scale, False, 0)

    @property
    def labels(self) -> dict[str, str]:
        layout = getattr(self.device, "layout", None)
        return layout.labels if layout is not None else {}

    # ---- buttons -------------------------------------------------------------------------------------------------
    def _buttons(self, held: frozenset[str], now: float) -> list[str]:
        m, out = self.map, []
        for b in sorted(held - self._prev):  # went down
            self._down[b] = now
            if b in self._chorded:  # the chord already fired with this button
                continue
            chord = next(((c, a) for c, a in m.chord.items() if b in c and c <= held), None)
            if chord is not None:
                out.append(chord[1])
                self._chorded |= chord[0]
            elif b in m.press:
                out.append(m.press[b])
        for b in self._prev - held:  # went up
            t0 = self._down.pop(b, now)
            if b in self._chorded:
                self._chorded.discard(b)
            elif b in m.tap and b not in self._held_fired and now - t0 < m.long_press:
                out.append(m.tap[b])
            self._held_fired.discard(b)
        for b in held:
            if b in m.hold and b not in self._held_fired and b not in self._chorded \
                    and now - self._down.get(b, now) >= m.long_press:
                self._held_fired.add(b)
                out.append(m.hold[b])
        self._prev = held
        return out

    def _setting(self, action: str) -> None:
        s = self.settings
        if action == "frame":
            s.frame = "tool" if s.frame == "base" else "base"
        elif action == "lock":
            s.lock = LOCKS[(LOCKS.index(s.lock) + 1) % len(LOCKS)]
        elif action == "lock_translation":
            s.lock = "translation"
        elif action == "lock_rotation":
            s.lock = "rotation"
        elif action == "unlock":
            s.lock = "none"
        elif action == "speed":
            i = min(range(len(SCALES)), key=lambda k: abs(SCALES[k] - s.scale))
            s.scale = SCALES[(i + 1) % len(SCALES)]
        elif action == "faster":
            s.scale = min(s.scale * 1.5, 4.0)
        elif action == "slower":
            s.scale = max(s.scale / 1.5, 0.05)
        elif action == "clutch":
            self.clutch = not self.clutch

    # ---- one control period --------------------------------------------------------------------------------------
    def motion(self, reading: DeviceReading, rotation: np.ndarray, home_rotation: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Linear (m/s) and angular (rad/s) velocity in the base frame for a reading, with the TCP at ``rotation``."""
        s = self.settings
        u = np.array(reading.axes, dtype=float)
        for a in s.invert:
            u[("x", "y", "z", "rx", "ry", "rz").index(a)] *= -1
        f = shape(u, s.deadband, s.curve) * s.scale
        if s.lock == "translation":
            f[3:] = 0
        elif s.lock == "rotation":
            f[:3] = 0
        v, w = DEVICE_TO_BASE @ (f[:3] * s.speed), DEVICE_TO_BASE @ (f[3:] * s.turn_speed)
        if s.frame == "tool":  # turn with the tool, from its home orientation
            R = rotation @ home_rotation.T
            v, w = R @ v, R @ w
        return v, w

    def step(self, target: TeleopTarget, dt: float, home_rotation: np.ndarray, now: float | None = None
             ) -> list[str]:
        """Move ``target`` by the device's motion over ``dt`` s; the commands its buttons gave (those for the
        collector: `LIFECYCLE`, ``toggle_tool``). Raises `DeviceError` if the device failed."""
        now = time.monotonic() if now is None else now
        r = self.device.reading()
        out = []
        actions = [a for t, held in self.device.button_changes() for a in self._buttons(held, t)]
        for action in actions + self._buttons(r.buttons, now):  # every press and release, then long presses
            if action in LIFECYCLE or action == "toggle_tool":
                out.append(action)
            else:
                self._setting(action)
        engaged = self.clutch and (not self.settings.deadman or self.map.deadman is None
                                   or self.map.deadman in r.buttons)
        v, w = self.motion(r, target.rotation, home_rotation)
        moving = engaged and bool(np.any(v) or np.any(w))
        if moving:
            target.position = target.position + v * dt
            target.rotation = rotvec_to_matrix(w * dt) @ target.rotation
        if r.tool is not None and (r.tool > self.settings.deadband or self._analog_tool):
            # an analog trigger: the tool follows it while pressed; at rest the latched state holds again
            self._analog_tool = r.tool > self.settings.deadband
            target.closure = r.tool if self._analog_tool else None
        self.status = DeviceStatus(r.axes, r.buttons, engaged, self.settings.frame, self.settings.lock,
                                   self.settings.scale, moving, r.reports)
        return out

    def status_text(self) -> str:
        st = self.status
        axes = " ".join(f"{n}{v:+.2f}" for n, v in zip(("x", "y", "z", "rx", "ry", "rz"), st.axes))
        lab = self.labels
        buttons = ",".join(sorted(lab.get(b, b) for b in st.buttons)) or "-"
        why = "" if st.engaged else (" (clutch off)" if not self.clutch else
                                     f" (hold {lab.get(self.map.deadman, self.map.deadman)} to move)")
        return (f"{self.device.kind} {axes} · buttons {buttons} · {'moving' if st.moving else 'still'}{why} · "
                f"frame {st.frame} · lock {st.lock} · speed ×{st.scale:g}")
