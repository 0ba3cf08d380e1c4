"""`open_device`: the teleop device a ``--source`` and ``--device`` value name — a SpaceMouse (hidapi) or a gamepad
(evdev), the first one connected, the one at a path, or a recorded stream replayed (``file:PATH``). The registry of
teleop devices; each reader's library is imported only when it is chosen."""

from __future__ import annotations

from dp3_toolkit.collect.errors import DeviceError
from dp3_toolkit.collect.hardware.device_stream import RecordingTransport, ReplayTransport
from dp3_toolkit.collect.hardware.gamepad import Gamepad
from dp3_toolkit.collect.hardware.spacemouse import SpaceMouse
from dp3_toolkit.collect.hardware.teleop_device import TeleopDevice

DEVICES = {"spacemouse": SpaceMouse, "gamepad": Gamepad}


def open_device(kind: str, spec: str = "auto", log: str | None = None) -> TeleopDevice:
    """A device of ``kind`` (``spacemouse`` or ``gamepad``) from a ``--device`` value: ``auto`` (the first one
    connected), a path (``/dev/hidrawN``, ``/dev/input/eventN``) or ``file:PATH`` (a recorded stream, replayed in
    real time). ``log`` writes the live device's reports to a stream file as they arrive."""
    if kind not in DEVICES:
        raise DeviceError(f"unknown teleop device {kind!r}: use {' or '.join(DEVICES)}")
    if spec.startswith("file:"):
        transport = ReplayTransport(spec[len("file:"):])
        recorded = transport.info.get("kind")
        if recorded and recorded != kind:
            raise DeviceError(f"{spec[len('file:'):]} records a {recorded}, not a {kind}: use --source {recorded}")
        return DEVICES[kind](transport)
    path = None if spec in ("", "auto") else spec
    if kind == "spacemouse":
        from dp3_toolkit.collect.hardware.spacemouse import live_transport
    else:
        from dp3_toolkit.collect.hardware.gamepad import live_transport
    transport = live_transport(path)
    if log:
        transport = RecordingTransport(transport, log)
    return DEVICES[kind](transport)
