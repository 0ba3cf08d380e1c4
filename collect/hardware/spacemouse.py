"""3Dconnexion SpaceMouse over HID: the models, their report formats, the parser and the live transport (hidapi).

Every model sends HID input reports whose first byte is the report ID:

- report 1 — the older, split format (SpaceNavigator, SpaceMouse Compact, the cabled SpaceMouse Pro): translation
  x, y, z as three little-endian int16 (7 bytes in all); report 2 — rotation rx, ry, rz the same way.
- report 1 — the joint format of the wireless generation (SpaceMouse Wireless, Pro Wireless, the Universal
  Receiver, Enterprise): all six axes in one report, x y z rx ry rz (13 bytes). The parser goes by the report's
  length, so a model that sends either works.
- report 3 — buttons as a bit field: bits 0 and 1 of byte 1 on the two-button models (left, right); on the Pro
  family 15 buttons over bytes 1–4 (`PRO_BUTTONS`).
- other reports (LEDs, battery 0x17) are ignored.

Raw axes follow the device's HID frame — x to the right, y toward the operator, z down, rotations right-handed
about those axes — and reach about ±350 at full deflection. `SpaceMouse` turns them into the `TeleopDevice` frame
(x right, y away from the operator, z up): ``(x, −y, −z, rx, −ry, −rz) / 350``, clipped to [−1, 1].

hidapi (the `hid` module) opens the device by its path (``/dev/hidraw*`` on Linux) and reads one report per call;
it needs read access to the hidraw node (the README's udev rule).
"""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass

import numpy as np

from dp3_toolkit.collect.errors import DeviceError
from dp3_toolkit.collect.hardware.teleop_device import DeviceReading, TeleopDevice, Transport, signed16

#: Raw counts at full deflection.
FULL_SCALE = 350.0
TWO_BUTTONS: tuple[tuple[str, int, int], ...] = (("left", 1, 0), ("right", 1, 1))
#: The SpaceMouse Pro family's buttons: (name, byte, bit) in report 3. A two-button device paired with the Universal
#: Receiver reports its left and right buttons at menu's and fit's bits.
PRO_BUTTONS: tuple[tuple[str, int, int], ...] = (
    ("menu", 1, 0), ("fit", 1, 1), ("t", 1, 2), ("r", 1, 4), ("f", 1, 5), ("roll", 2, 0),
    ("1", 2, 4), ("2", 2, 5), ("3", 2, 6), ("4", 2, 7),
    ("esc", 3, 6), ("alt", 3, 7), ("shift", 4, 0), ("ctrl", 4, 1), ("lock", 4, 2),
)


@dataclass(frozen=True)
class SpaceMouseModel:
    name: str
    vendor_id: int
    product_id: int
    buttons: tuple[tuple[str, int, int], ...]

    @property
    def family(self) -> str:
        """``two-button`` or ``pro``: which button map `dp3-collect` uses."""
        return "pro" if self.buttons is PRO_BUTTONS else "two-button"


MODELS: tuple[SpaceMouseModel, ...] = (
    SpaceMouseModel("SpaceNavigator", 0x046D, 0xC626, TWO_BUTTONS),
    SpaceMouseModel("SpaceNavigator for Notebooks", 0x046D, 0xC628, TWO_BUTTONS),
    SpaceMouseModel("SpaceMouse Pro", 0x046D, 0xC62B, PRO_BUTTONS),
    SpaceMouseModel("SpaceMouse Wireless (cable)", 0x256F, 0xC62E, TWO_BUTTONS),
    SpaceMouseModel("SpaceMouse Wireless (receiver)", 0x256F, 0xC62F, TWO_BUTTONS),
    SpaceMouseModel("SpaceMouse Pro Wireless (cable)", 0x256F, 0xC631, PRO_BUTTONS),
    SpaceMouseModel("SpaceMouse Pro Wireless (receiver)", 0x256F, 0xC632, PRO_BUTTONS),
    SpaceMouseModel("SpaceMouse Compact", 0x256F, 0xC635, TWO_BUTTONS),
    SpaceMouseModel("SpaceMouse Wireless", 0x256F, 0xC63A, TWO_BUTTONS),
    SpaceMouseModel("3Dconnexion Universal Receiver", 0x256F, 0xC652, PRO_BUTTONS),
)
BY_ID = {(m.vendor_id, m.product_id): m for m in MODELS}
BY_NAME = {m.name.lower(): m for m in MODELS}


def model_for(info: dict) -> SpaceMouseModel:
    """The model a stream's ``info`` names (by vendor/product id, else by name)."""
    m = BY_ID.get((int(info.get("vendor_id", -1)), int(info.get("product_id", -1))))
    if m is None:
        m = BY_NAME.get(str(info.get("model", "")).lower())
    if m is None:
        known = ", ".join(f"{x.name} {x.vendor_id:04x}:{x.product_id:04x}" for x in MODELS)
        raise DeviceError(f"{info.get('model') or 'device'} "
                          f"{int(info.get('vendor_id', 0)):04x}:{int(info.get('product_id', 0)):04x} is not a "
                          f"SpaceMouse this reader knows ({known})")
    return m


class SpaceMouse(TeleopDevice):
    """A SpaceMouse read through a `Transport` of raw HID reports."""

    kind = "spacemouse"

    def __init__(self, transport: Transport, poll_hz: float = 250.0) -> None:
        self.model = model_for(transport.info)
        self.buttons = tuple(name for name, _, _ in self.model.buttons)
        super().__init__(transport, poll_hz)
        self.info.setdefault("model", self.model.name)
        self._raw = np.zeros(6)

    def initial(self) -> DeviceReading:
        return DeviceReading(np.zeros(6))

    def apply(self, report: bytes, state: DeviceReading) -> DeviceReading:
        if not report:
            return state
        rid, n = report[0], len(report)
        raw = self._raw
        if rid == 1 and n >= 13:
            raw[:] = [signed16(report[1 + 2 * i], report[2 + 2 * i]) for i in range(6)]
        elif rid == 1 and n >= 7:
            raw[:3] = [signed16(report[1 + 2 * i], report[2 + 2 * i]) for i in range(3)]
        elif rid == 2 and n >= 7:
            raw[3:] = [signed16(report[1 + 2 * i], report[2 + 2 * i]) for i in range(3)]
        elif rid == 3:
            held = frozenset(name for name, byte, bit in self.model.buttons
                             if byte < n and report[byte] >> bit & 1)
            return DeviceReading(state.axes, held, None)
        else:
            return state
        axes = np.clip(raw * np.array([1, -1, -1, 1, -1, -1]) / FULL_SCALE, -1.0, 1.0)
        return DeviceReading(axes, state.buttons, None)


class HidTransport(Transport):
    """A live SpaceMouse through hidapi: one input report per `read`."""

    def __init__(self, path: bytes | str, info: dict) -> None:
        hid = _hid()
        self.path = path.encode() if isinstance(path, str) else path
        self.info = {**info, "path": self.path.decode(errors="replace")}
        self._dev = hid.device()
        try:
            self._dev.open_path(self.path)
        except OSError as exc:
            raise DeviceError(_open_failure(self.info, exc)) from None

    def read(self, timeout: float) -> bytes | None:
        try:
            data = self._dev.read(64, max(1, int(timeout * 1000)))
        except (OSError, ValueError) as exc:
            gone = not os.path.exists(self.info["path"]) if self.info["path"].startswith("/dev/") else False
            raise OSError(errno.ENODEV if gone else errno.EIO, str(exc)) from None
        return bytes(data) if data else None

    def close(self) -> None:
        try:
            self._dev.close()
        except Exception:
            pass


def _open_failure(info: dict, exc: BaseException) -> str:
    path = info.get("path", "")
    why = f"cannot open it ({exc})"
    if path.startswith("/dev/") and os.path.exists(path) and not os.access(path, os.R_OK | os.W_OK):
        why = "permission denied"
    return (f"found {info.get('model', 'a SpaceMouse')} at {path} but {why}: grant your user access to its hidraw node "
            f"(the udev rule in the README, section 'Teleop devices'), then unplug and replug it")


def _hid():
    try:
        import hid
    except ImportError:
        raise DeviceError("the SpaceMouse reader needs hidapi: pip install 'dp3-toolkit[spacemouse]'") from None
    return hid


def find_spacemice() -> list[dict]:
    """Connected SpaceMice: ``model``, ``vendor_id``, ``product_id``, ``path`` (the multi-axis HID interface)."""
    hid = _hid()

    found = []
    for d in hid.enumerate():
        m = BY_ID.get((d.get("vendor_id"), d.get("product_id")))
        if m is None:
            continue
        usage = (d.get("usage_page"), d.get("usage"))
        if usage not in ((1, 8), (0, 0), (None, None)):  # another interface of a receiver (e.g. its keyboard)
            continue
        found.append({"kind": "spacemouse", "model": m.name, "vendor_id": m.vendor_id, "product_id": m.product_id,
                      "path": d["path"].decode(errors="replace") if isinstance(d["path"], bytes) else d["path"],
                      "serial": d.get("serial_number") or ""})
    return found


def live_transport(path: str | None = None) -> HidTransport:
    """The first connected SpaceMouse, or the one at ``path`` (``/dev/hidrawN``), opened with hidapi."""
    devices = find_spacemice()
    if not devices:
        ids = ", ".join(f"{m.vendor_id:04x}:{m.product_id:04x}" for m in MODELS)
        raise DeviceError(f"no SpaceMouse found (USB ids {ids}): plug one in and check that `lsusb` lists it; on "
                          f"Linux give your user access to /dev/hidraw* (README, 'Teleop devices'); or replay a "
                          f"recorded stream with --device file:PATH")
    if path:
        chosen = [d for d in devices if d["path"] == path]
        if not chosen:
            raise DeviceError(f"no SpaceMouse at {path}; connected: "
                              + ", ".join(f"{d['model']} at {d['path']}" for d in devices))
        devices = chosen
    d = devices[0]
    return HidTransport(d["path"], d)
