"""Teleop-device report streams written from the devices' documented formats (not by our parsers), and a stream
made from a task expert's motion.

SpaceMouse: HID input reports, report ID first — the split format (report 1 translation, report 2 rotation, three
little-endian int16 each) or the joint format (report 1 with all six axes), report 3 the button bit field; raw axes
in the device's HID frame (x right, y toward the operator, z down). Gamepad: 24-byte ``struct input_event`` records
(int64 tv_sec, int64 tv_usec, uint16 type, uint16 code, int32 value), frames ended by SYN_REPORT.
"""

from __future__ import annotations

import struct

import numpy as np

EV_SYN, EV_KEY, EV_ABS = 0, 1, 3
CODES = {"ABS_X": 0, "ABS_Y": 1, "ABS_Z": 2, "ABS_RX": 3, "ABS_RY": 4, "ABS_RZ": 5, "ABS_HAT0X": 16,
         "ABS_HAT0Y": 17, "BTN_SOUTH": 0x130, "BTN_EAST": 0x131, "BTN_NORTH": 0x133, "BTN_WEST": 0x134,
         "BTN_TL": 0x136, "BTN_TR": 0x137, "BTN_SELECT": 0x13A, "BTN_START": 0x13B, "BTN_MODE": 0x13C,
         "BTN_THUMBL": 0x13D, "BTN_THUMBR": 0x13E}
COMPACT = {"kind": "spacemouse", "model": "SpaceMouse Compact", "vendor_id": 0x256F, "product_id": 0xC635}
WIRELESS = {"kind": "spacemouse", "model": "SpaceMouse Wireless", "vendor_id": 0x256F, "product_id": 0xC62E}
PRO = {"kind": "spacemouse", "model": "SpaceMouse Pro", "vendor_id": 0x046D, "product_id": 0xC62B}
XBOX = {"kind": "gamepad", "model": "Microsoft X-Box One S pad", "vendor_id": 0x045E, "product_id": 0x02EA,
        "absinfo": {"0": [-32768, 32767, 128], "1": [-32768, 32767, 128], "2": [0, 1023, 0],
                    "3": [-32768, 32767, 128], "4": [-32768, 32767, 128], "5": [0, 1023, 0]}}
DUALSENSE = {"kind": "gamepad", "model": "Sony Interactive Entertainment DualSense Wireless Controller",
             "vendor_id": 0x054C, "product_id": 0x0CE6,
             "absinfo": {"0": [0, 255, 0], "1": [0, 255, 0], "2": [0, 255, 0], "3": [0, 255, 0],
                         "4": [0, 255, 0], "5": [0, 255, 0]}}
#: The raw HID button bits of the two-button models (byte 1) and of the Pro (bytes 1–4).
TWO_BUTTON_BITS = {"left": (1, 0), "right": (1, 1)}
PRO_BUTTON_BITS = {"menu": (1, 0), "fit": (1, 1), "1": (2, 4), "2": (2, 5), "3": (2, 6), "4": (2, 7), "esc": (3, 6),
                   "alt": (3, 7), "shift": (4, 0), "ctrl": (4, 1)}


def i16(v: float) -> bytes:
    return struct.pack("<h", int(round(np.clip(v, -32768, 32767))))


def spacemouse_reports(raw_axes, joint: bool = False) -> list[bytes]:
    """The report(s) carrying six raw axis values (HID frame)."""
    t, r = raw_axes[:3], raw_axes[3:]
    if joint:
        return [bytes([1]) + b"".join(i16(v) for v in (*t, *r))]
    return [bytes([1]) + b"".join(i16(v) for v in t), bytes([2]) + b"".join(i16(v) for v in r)]


def button_report(held, pro: bool = False) -> bytes:
    bits = PRO_BUTTON_BITS if pro else TWO_BUTTON_BITS
    data = bytearray(5 if pro else 3)
    data[0] = 3
    for name in held:
        byte, bit = bits[name]
        data[byte] |= 1 << bit
    return bytes(data)


def device_to_raw(axes) -> np.ndarray:
    """Device-frame axes in [−1, 1] (x right, y forward, z up) → raw HID counts (x right, y toward the operator,
    z down), 350 at full deflection."""
    a = np.asarray(axes, float)
    return a * np.array([1, -1, -1, 1, -1, -1]) * 350.0


def event(etype: int, code: int, value: int, t: float = 0.0) -> bytes:
    sec = int(t)
    return struct.pack("<qqHHi", sec, int((t - sec) * 1e6), etype, code, int(value))


def gamepad_frame(values: dict, t: float = 0.0) -> bytes:
    """One evdev frame: ``{"ABS_X": v, "BTN_SOUTH": 1, ...}`` then SYN_REPORT."""
    out = b""
    for name, v in values.items():
        out += event(EV_ABS if name.startswith("ABS") else EV_KEY, CODES[name], v, t)
    return out + event(EV_SYN, 0, 0, t)


def expert_stream(task_name: str = "lift", seed: int = 0, hz: float = 100.0, control_hz: float = 10.0,
                  speed: float = 0.15, turn_speed: float = 0.8, deadband: float = 0.1, curve: float = 2.0,
                  lead: float = 0.35):
    """A SpaceMouse Compact stream that reproduces the task expert's TCP motion under dp3-collect's default device
    settings: for each control period, the deflection whose shaped velocity moves the target by the expert's step,
    sent at ``hz``; the left button toggles the gripper where the expert's command crosses half-closed; the right
    button starts the episode first. The motion begins ``lead`` s in, half a period off the control ticks, so each
    tick reads the middle of one period's reports. Returns ``[(t, report), ...]`` and the number of steps."""
    from dp3_toolkit.collect.rotations import matrix_to_rotvec, rotvec_to_matrix
    from dp3_toolkit.collect.sim import TaskConfig, make_task

    task = make_task(task_name, "gripper", TaskConfig(render=False))
    task.reset(seed=seed)
    prev_p, prev_R = task.tcp_pose()
    expert = task.make_expert()
    expert.reset()
    actions = []
    while not expert.done:
        actions.append(expert.act())
        task.step(actions[-1])
    home, half = task.home_rotation, 0.5 * (task.tool_low[0] + task.tool_high[0])
    task.close()
    to_device = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T  # base → device
    dt = 1.0 / control_hz
    entries: list[tuple[float, bytes]] = [(0.0, button_report({"right"})), (0.05, button_report(set()))]
    t, closed = lead, False
    for a in actions:
        p, R = a[:3], rotvec_to_matrix(a[3:6]) @ home
        f = np.concatenate([to_device @ (p - prev_p) / dt / speed,
                            to_device @ matrix_to_rotvec(R @ prev_R.T) / dt / turn_speed])
        u = np.where(np.abs(f) > 1e-9, np.sign(f) * (deadband + (1 - deadband) * np.abs(f) ** (1 / curve)), 0.0)
        reports = spacemouse_reports(device_to_raw(np.clip(u, -1, 1)))
        entries += [(round(t + k / hz, 6), r) for k in range(int(round(hz * dt))) for r in reports]
        if (float(a[6]) < half) != closed:
            closed = not closed
            entries += [(round(t + 0.001, 6), button_report({"left"})), (round(t + 0.03, 6), button_report(set()))]
        t += dt
        prev_p, prev_R = p, R
    entries += [(round(t, 6), r) for r in spacemouse_reports(np.zeros(6))]
    entries.sort(key=lambda e: e[0])
    return entries, len(actions)
