"""Gamepads through Linux evdev: Xbox and PlayStation layouts, the event parser and the live transport.

The kernel's gamepad drivers (xpad and hid-microsoft for Xbox pads, hid-playstation and hid-sony for DualShock 4
and DualSense) expose a pad as ``/dev/input/eventN``, which delivers ``struct input_event`` records — on 64-bit
Linux 24 bytes each: ``tv_sec``, ``tv_usec`` (int64), ``type``, ``code`` (uint16), ``value`` (int32) — grouped into
frames ended by a ``SYN_REPORT``. Sticks and triggers are ``EV_ABS`` events whose ranges the device states
(``absinfo``: min, max, flat); buttons are ``EV_KEY`` events (1 press, 0 release). The parser reads those records
straight from the bytes, so a recorded stream of them (`device_stream`) replays through the same code.

The two layouts differ in ranges and in what their button codes mean. Xbox sticks span −32768…32767 and the
triggers 0…1023 (0…255 on the 360; ``ABS_BRAKE``/``ABS_GAS`` over Bluetooth); xpad reports X (the west button) as
``BTN_X`` = ``BTN_NORTH`` and Y (north) as ``BTN_Y`` = ``BTN_WEST``. PlayStation sticks span 0…255 around 128, the
triggers 0…255, and triangle is ``BTN_NORTH``, square ``BTN_WEST``, as the kernel's gamepad spec says. Buttons are
therefore named by position here (``south``, ``east``, ``west``, ``north``, ``lb``, ``rb``, ``back``, ``start``,
``home``, ``lstick``, ``rstick``) and each layout says which code is which, and what its own labels are.

The pad's axes become the `TeleopDevice` frame: left stick → x (right) and y (forward, stick pushed away), right
stick up/down → z, right stick left/right → yaw (right turns right: −rz), D-pad up/down → rx (up tilts the tool
up), D-pad left/right → ry (right rolls right); the right trigger is the analog tool command.

python-evdev finds pads, reads their axis ranges and grabs them (so the desktop does not also act on the presses);
the events themselves are read from the device's file descriptor. Reading needs access to ``/dev/input/event*``
(the ``input`` group, or the README's udev rule).
"""

from __future__ import annotations

import os
import select
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dp3_toolkit.collect.errors import DeviceError
from dp3_toolkit.collect.hardware.teleop_device import DeviceReading, TeleopDevice, Transport

EVENT = struct.Struct("<qqHHi")  # struct input_event on 64-bit Linux
EV_SYN, EV_KEY, EV_ABS = 0x00, 0x01, 0x03
SYN_DROPPED = 3
ABS_X, ABS_Y, ABS_Z, ABS_RX, ABS_RY, ABS_RZ = 0x00, 0x01, 0x02, 0x03, 0x04, 0x05
ABS_GAS, ABS_BRAKE, ABS_HAT0X, ABS_HAT0Y = 0x09, 0x0A, 0x10, 0x11
BTN_SOUTH, BTN_EAST, BTN_NORTH, BTN_WEST = 0x130, 0x131, 0x133, 0x134
BTN_TL, BTN_TR, BTN_TL2, BTN_TR2 = 0x136, 0x137, 0x138, 0x139
BTN_SELECT, BTN_START, BTN_MODE, BTN_THUMBL, BTN_THUMBR = 0x13A, 0x13B, 0x13C, 0x13D, 0x13E
POSITIONS = ("south", "east", "west", "north", "lb", "rb", "back", "start", "home", "lstick", "rstick")


@dataclass(frozen=True)
class Layout:
    name: str
    vendor_ids: tuple[int, ...]
    #: button code → position
    buttons: dict[int, str]
    #: position → the label printed on this pad
    labels: dict[str, str]
    #: the codes of the left and right triggers (analog)
    triggers: tuple[tuple[int, ...], tuple[int, ...]]
    #: the axis ranges assumed when a stream does not state them (min, max)
    stick_range: tuple[int, int]
    trigger_range: tuple[int, int]


XBOX = Layout(
    "xbox", (0x045E,),
    {BTN_SOUTH: "south", BTN_EAST: "east", BTN_NORTH: "west", BTN_WEST: "north", BTN_TL: "lb", BTN_TR: "rb",
     BTN_SELECT: "back", BTN_START: "start", BTN_MODE: "home", BTN_THUMBL: "lstick", BTN_THUMBR: "rstick"},
    {"south": "A", "east": "B", "west": "X", "north": "Y", "lb": "LB", "rb": "RB", "back": "View", "start": "Menu",
     "home": "Xbox", "lstick": "L3", "rstick": "R3", "lt": "LT", "rt": "RT"},
    ((ABS_Z, ABS_BRAKE), (ABS_RZ, ABS_GAS)), (-32768, 32767), (0, 1023))
PLAYSTATION = Layout(
    "playstation", (0x054C,),
    {BTN_SOUTH: "south", BTN_EAST: "east", BTN_WEST: "west", BTN_NORTH: "north", BTN_TL: "lb", BTN_TR: "rb",
     BTN_SELECT: "back", BTN_START: "start", BTN_MODE: "home", BTN_THUMBL: "lstick", BTN_THUMBR: "rstick"},
    {"south": "cross", "east": "circle", "west": "square", "north": "triangle", "lb": "L1", "rb": "R1",
     "back": "Create", "start": "Options", "home": "PS", "lstick": "L3", "rstick": "R3", "lt": "L2", "rt": "R2"},
    ((ABS_Z,), (ABS_RZ,)), (0, 255), (0, 255))
LAYOUTS = {"xbox": XBOX, "playstation": PLAYSTATION}


def layout_for(info: dict) -> Layout:
    """A pad's layout: ``info["layout"]`` if given, else by vendor id, else by name; Xbox otherwise."""
    if info.get("layout") in LAYOUTS:
        return LAYOUTS[info["layout"]]
    vid = int(info.get("vendor_id", 0) or 0)
    for lay in LAYOUTS.values():
        if vid in lay.vendor_ids:
            return lay
    name = str(info.get("model", "")).lower()
    if any(k in name for k in ("playstation", "dualsense", "dualshock", "sony", "wireless controller")):
        return PLAYSTATION
    return XBOX


class Gamepad(TeleopDevice):
    """A gamepad read through a `Transport` of raw ``input_event`` bytes."""

    kind = "gamepad"
    buttons = POSITIONS

    def __init__(self, transport: Transport, poll_hz: float = 250.0) -> None:
        self.layout = layout_for(transport.info)
        super().__init__(transport, poll_hz)
        self.info.setdefault("layout", self.layout.name)
        ranges = {int(k): v for k, v in (transport.info.get("absinfo") or {}).items()}
        self._range: dict[int, tuple[float, float]] = {}
        for code in (ABS_X, ABS_Y, ABS_RX, ABS_RY):
            lo, hi = ranges.get(code, self.layout.stick_range)[:2]
            self._range[code] = (float(lo), float(hi))
        for code in (*self.layout.triggers[0], *self.layout.triggers[1]):
            lo, hi = ranges.get(code, self.layout.trigger_range)[:2]
            self._range[code] = (float(lo), float(hi))
        self._abs = {code: (lo + hi) / 2 for code, (lo, hi) in self._range.items()}
        for code in (*self.layout.triggers[0], *self.layout.triggers[1]):
            self._abs[code] = self._range[code][0]
        self._abs[ABS_HAT0X] = self._abs[ABS_HAT0Y] = 0.0
        self._held: set[str] = set()

    def initial(self) -> DeviceReading:
        return DeviceReading(np.zeros(6), frozenset(), 0.0)

    def _stick(self, code: int) -> float:
        lo, hi = self._range[code]
        return float(np.clip(2.0 * (self._abs[code] - lo) / max(hi - lo, 1.0) - 1.0, -1.0, 1.0))

    def _trigger(self, codes: tuple[int, ...]) -> float:
        vals = []
        for code in codes:
            lo, hi = self._range[code]
            vals.append(np.clip((self._abs[code] - lo) / max(hi - lo, 1.0), 0.0, 1.0))
        return float(max(vals))

    def apply(self, report: bytes, state: DeviceReading) -> DeviceReading:
        if len(report) % EVENT.size:
            raise ValueError(f"{len(report)} bytes is not a whole number of {EVENT.size}-byte input events")
        for _, _, etype, code, value in EVENT.iter_unpack(report):
            if etype == EV_ABS and code in self._abs:
                self._abs[code] = float(value)
            elif etype == EV_KEY and code in self.layout.buttons:
                pos = self.layout.buttons[code]
                (self._held.add if value else self._held.discard)(pos)
        lt, rt = self._trigger(self.layout.triggers[0]), self._trigger(self.layout.triggers[1])
        held = set(self._held)
        if lt > 0.5:
            held.add("lt")
        axes = np.array([self._stick(ABS_X), -self._stick(ABS_Y), -self._stick(ABS_RY),
                         float(-np.sign(self._abs[ABS_HAT0Y])), float(np.sign(self._abs[ABS_HAT0X])),
                         -self._stick(ABS_RX)])
        return DeviceReading(axes, frozenset(held), rt)


def encode(events) -> bytes:
    """``(type, code, value)`` triples as input_event bytes (time fields zero), ended by a SYN_REPORT."""
    out = b"".join(EVENT.pack(0, 0, t, c, v) for t, c, v in events)
    return out + EVENT.pack(0, 0, EV_SYN, 0, 0)


class EvdevTransport(Transport):
    """A live pad: python-evdev opens it, states its ranges and grabs it; events are read from its descriptor."""

    def __init__(self, path: str, grab: bool = True) -> None:
        try:
            import evdev
        except ImportError:
            raise DeviceError("the gamepad reader needs python-evdev: pip install 'dp3-toolkit[gamepad]'") from None

        try:
            self._dev = evdev.InputDevice(path)
        except PermissionError:
            raise DeviceError(_no_access(path)) from None
        except OSError as exc:
            raise DeviceError(f"{path}: cannot open it ({exc.strerror or exc})") from None
        absinfo = {}
        for code in (ABS_X, ABS_Y, ABS_Z, ABS_RX, ABS_RY, ABS_RZ, ABS_GAS, ABS_BRAKE):
            try:
                a = self._dev.absinfo(code)
                absinfo[str(code)] = [a.min, a.max, a.flat]
            except OSError:
                continue
        self.info = {"kind": "gamepad", "model": self._dev.name, "vendor_id": self._dev.info.vendor,
                     "product_id": self._dev.info.product, "path": path, "absinfo": absinfo}
        if grab:
            try:
                self._dev.grab()
            except OSError:
                pass  # another program holds it; we still read its events
        self._fd = self._dev.fd

    def read(self, timeout: float) -> bytes | None:
        r, _, _ = select.select([self._fd], [], [], timeout)
        if not r:
            return None
        data = os.read(self._fd, EVENT.size * 64)
        if not data:
            raise OSError(19, "the device returned no data")
        return data

    def close(self) -> None:
        try:
            self._dev.close()
        except Exception:
            pass


def _no_access(path: str) -> str:
    return (f"found a gamepad at {path} but cannot read it (permission denied): add your user to the 'input' group "
            f"(sudo usermod -aG input $USER, then log in again) or install the README's udev rule ('Teleop devices')")


def find_gamepads(sys_root: str | os.PathLike = "/sys/class/input") -> list[dict]:
    """Gamepads the kernel lists (``/sys/class/input/event*``): those with sticks and a south button; each with
    ``path``, ``model``, ``vendor_id``, ``product_id`` and ``readable``."""
    found = []
    root = Path(sys_root)
    for ev in sorted(root.glob("event*"), key=lambda p: int(p.name[5:]) if p.name[5:].isdigit() else 0):
        dev = ev / "device"
        try:
            keys = _bits((dev / "capabilities" / "key").read_text())
            axes = _bits((dev / "capabilities" / "abs").read_text())
            name = (dev / "name").read_text().strip()
            vid = int((dev / "id" / "vendor").read_text(), 16)
            pid = int((dev / "id" / "product").read_text(), 16)
        except (OSError, ValueError):
            continue
        if BTN_SOUTH in keys and ABS_X in axes and ABS_Y in axes:
            path = f"/dev/input/{ev.name}"
            found.append({"kind": "gamepad", "model": name, "vendor_id": vid, "product_id": pid, "path": path,
                          "readable": os.access(path, os.R_OK)})
    return found


def _bits(text: str) -> set[int]:
    """The set bits of a sysfs capability bitmap (space-separated hex words, most significant first)."""
    words = text.split()
    out = set()
    for i, w in enumerate(reversed(words)):
        v = int(w, 16)
        b = 0
        while v:
            if v & 1:
                out.add(i * 64 + b)
            v >>= 1
            b += 1
    return out


def live_transport(path: str | None = None, sys_root: str | os.PathLike = "/sys/class/input") -> EvdevTransport:
    """The first gamepad the kernel lists, or the one at ``path`` (``/dev/input/eventN``), opened with evdev."""
    if path is None:
        pads = find_gamepads(sys_root)
        if not pads:
            raise DeviceError("no gamepad found (no /dev/input/event* device with sticks and face buttons): plug in "
                              "an Xbox or PlayStation controller (or pair it over Bluetooth) and check that "
                              "`cat /proc/bus/input/devices` lists it; or replay a recorded stream with "
                              "--device file:PATH")
        readable = [p for p in pads if p["readable"]]
        if not readable:
            raise DeviceError(_no_access(pads[0]["path"]).replace("a gamepad", repr(pads[0]["model"])))
        path = readable[0]["path"]
    return EvdevTransport(path)
