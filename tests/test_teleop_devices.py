"""Teleop devices without hardware: SpaceMouse HID reports and gamepad evdev events, written from the devices'
documented formats (tests/device_helpers.py), replayed through the readers the live devices use; the motion they
command checked against the robot's motion in MuJoCo; the buttons' lifecycle; `dp3-collect --source spacemouse`
recording the lift expert's motion from a device stream; an unplugged device mid-episode."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from device_helpers import (
    COMPACT,
    DUALSENSE,
    PRO,
    WIRELESS,
    XBOX,
    button_report,
    device_to_raw,
    expert_stream,
    gamepad_frame,
    spacemouse_reports,
)

from dp3_toolkit.collect.device_teleop import DeviceTeleop, MotionSettings, shape
from dp3_toolkit.collect.errors import DeviceError
from dp3_toolkit.collect.hardware.device_stream import ReplayTransport, write_stream
from dp3_toolkit.collect.hardware.devices import open_device
from dp3_toolkit.collect.hardware.gamepad import Gamepad, find_gamepads
from dp3_toolkit.collect.hardware.spacemouse import SpaceMouse
from dp3_toolkit.collect.rotations import matrix_to_rotvec
from dp3_toolkit.collect.sim import CameraConfig, TaskConfig, make_task
from dp3_toolkit.collect.teleop import TeleopTarget
from dp3_toolkit.dataset.store import open_dataset

COLLECT = str(Path(sys.executable).parent / "dp3-collect")


def replay(tmp_path, info, entries, cls, speed=1000.0):
    """A device over a stream file played back (fast), read to its end by the device's own reader thread."""
    dev = cls(ReplayTransport(write_stream(tmp_path / "s.jsonl", info, entries), speed=speed)).start()
    deadline = time.monotonic() + 10
    while not dev.ended and time.monotonic() < deadline:
        time.sleep(0.005)
    assert dev.ended
    return dev


@pytest.mark.parametrize("info,joint", [(COMPACT, False), (WIRELESS, True), (PRO, False)],
                         ids=["compact-split", "wireless-joint", "pro-split"])
def test_spacemouse_reports_parse_to_the_device_frame(tmp_path, info, joint):
    raw = np.array([120, -200, 350, -40, 75, 300])  # HID frame: x right, y toward the operator, z down
    entries = [(0.001 * i, r) for i, r in enumerate(spacemouse_reports(raw, joint=joint))]
    pro = info is PRO
    entries.append((0.01, button_report({"menu", "4"} if pro else {"right"}, pro=pro)))
    dev = replay(tmp_path, info, entries, SpaceMouse)
    r = dev.reading()
    np.testing.assert_allclose(r.axes, np.array([120, 200, -350, -40, -75, -300]) / 350.0)
    assert r.buttons == ({"menu", "4"} if pro else {"right"}) and r.reports == len(entries)
    # the same bytes fed one by one give the same reading (what the reader thread does with each report)
    again = SpaceMouse(ReplayTransport(tmp_path / "s.jsonl"))
    for _, rep in entries:
        last = again.feed(rep)
    np.testing.assert_array_equal(last.axes, r.axes)
    # battery and LED reports are ignored; a full deflection past the nominal range is clipped
    assert again.feed(bytes([0x17, 100])).axes.tolist() == r.axes.tolist()
    big = again.feed(spacemouse_reports([900, 0, 0, 0, 0, 0], joint=joint)[0])
    assert big.axes[0] == 1.0


def test_gamepad_layouts_xbox_and_playstation(tmp_path):
    """The same physical input on both pads: left stick pushed away and right, the west face button (xpad reports
    Xbox X as BTN_NORTH, hid-playstation reports square as BTN_WEST), the right trigger fully in, D-pad up."""
    xbox = replay(tmp_path, XBOX, [(0.0, gamepad_frame({"ABS_Y": -32768, "ABS_X": 32767, "BTN_NORTH": 1,
                                                         "ABS_RZ": 1023, "ABS_HAT0Y": -1}))], Gamepad)
    (tmp_path / "ps").mkdir()
    ps = replay(tmp_path / "ps", DUALSENSE, [(0.0, gamepad_frame({"ABS_Y": 0, "ABS_X": 255, "BTN_WEST": 1,
                                                                  "ABS_RZ": 255, "ABS_HAT0Y": -1}))], Gamepad)
    for dev in (xbox, ps):
        r = dev.reading()
        np.testing.assert_allclose(r.axes, [1, 1, 0, 1, 0, 0], atol=0.01)
        assert r.buttons == {"west"} and r.tool == pytest.approx(1.0)
    assert xbox.layout.labels["west"] == "X" and ps.layout.labels["west"] == "square"
    # at rest: the sticks centred (PlayStation 128 of 0–255), triggers out
    rest = Gamepad(ReplayTransport(tmp_path / "ps" / "s.jsonl"))
    r = rest.feed(gamepad_frame({"ABS_X": 128, "ABS_Y": 128, "ABS_RX": 128, "ABS_RY": 128, "ABS_RZ": 0}))
    assert np.abs(r.axes).max() < 0.01 and r.tool == 0.0
    with pytest.raises(ValueError, match="24-byte"):
        rest.feed(b"\x00" * 10)


def _drive(task, teleop, reports, steps, feed, target=None):
    """Run ``steps`` control periods of ``task`` with the device after ``reports``; the final TCP pose."""
    for rep in reports:
        feed(rep)
    pos, rot = task.tcp_pose()
    target = target or TeleopTarget(position=pos, rotation=rot, tool_open=task.tool_high.copy(),
                                    tool_closed=task.tool_low.copy())
    dt = 1.0 / task.config.control_hz
    for _ in range(steps):
        teleop.step(target, dt, task.home_rotation)
        task.step(task.pose_action(target.position, target.rotation, target.tool))
    return task.tcp_pose()


@pytest.mark.parametrize("axis,direction", [(0, [0, -1, 0]), (1, [1, 0, 0]), (2, [0, 0, 1])],
                         ids=["right-is-minus-y", "forward-is-plus-x", "up-is-plus-z"])
def test_spacemouse_translation_moves_the_robot_the_way_the_cap_moves(tmp_path, axis, direction):
    task = make_task("lift", "gripper", TaskConfig(render=False))
    task.reset(seed=0)
    dev = SpaceMouse(ReplayTransport(write_stream(tmp_path / "s.jsonl", COMPACT, [])))
    teleop = DeviceTeleop(dev, MotionSettings(curve=1.0, deadband=0.0))
    start, _ = task.tcp_pose()
    axes = np.zeros(6)
    axes[axis] = 0.5
    end, _ = _drive(task, teleop, spacemouse_reports(device_to_raw(axes)), 8, dev.feed)
    moved = end - start
    # 0.5 of full deflection at 0.15 m/s for 0.8 s: 6 cm along the expected base axis, little elsewhere
    assert np.dot(moved, direction) == pytest.approx(0.06, abs=0.012)
    assert np.linalg.norm(moved - np.dot(moved, direction) * np.array(direction)) < 0.006
    task.close()


def test_rotation_signs_and_the_tool_frame_in_mujoco(tmp_path):
    task = make_task("lift", "gripper", TaskConfig(render=False))
    task.reset(seed=0)
    dev = SpaceMouse(ReplayTransport(write_stream(tmp_path / "s.jsonl", COMPACT, [])))
    teleop = DeviceTeleop(dev, MotionSettings(curve=1.0, deadband=0.0))
    _, r0 = task.tcp_pose()
    # twisting the cap counter-clockwise (seen from above: +rz about device up) turns the tool +yaw in the base
    _, r1 = _drive(task, teleop, spacemouse_reports(device_to_raw([0, 0, 0, 0, 0, 0.5])), 8, dev.feed)
    yaw = matrix_to_rotvec(r1 @ r0.T)
    assert yaw[2] == pytest.approx(0.5 * 0.8 * 0.8, abs=0.05) and np.abs(yaw[:2]).max() < 0.03
    # in the tool frame, after that turn, pushing forward moves along the turned direction
    teleop.settings.frame = "tool"
    start, rot = task.tcp_pose()
    heading = (rot @ task.home_rotation.T) @ np.array([1.0, 0.0, 0.0])
    end, _ = _drive(task, teleop, spacemouse_reports(device_to_raw([0, 0.5, 0, 0, 0, 0])), 6, dev.feed)
    moved = end - start
    assert np.dot(moved, heading) == pytest.approx(0.045, abs=0.01)
    assert abs(np.cross(moved[:2], heading[:2])) < 0.006
    # tilting forward-back (rx) and sideways (ry) turn the tool about base −y and +x
    teleop.settings.frame = "base"
    _, ra = task.tcp_pose()
    _, rb = _drive(task, teleop, spacemouse_reports(device_to_raw([0, 0, 0, 0.5, 0, 0])), 3, dev.feed)
    w = matrix_to_rotvec(rb @ ra.T)
    assert w[1] < -0.05 and abs(w[0]) < 0.03
    task.close()


def test_deadband_curve_locks_clutch_and_deadman(tmp_path):
    np.testing.assert_allclose(shape(np.array([0.05, 0.1, 0.55, 1.0, -1.0]), 0.1, 2.0), [0, 0, 0.25, 1, -1])
    task = make_task("lift", "gripper", TaskConfig(render=False))
    task.reset(seed=0)
    dev = SpaceMouse(ReplayTransport(write_stream(tmp_path / "s.jsonl", COMPACT, [])))
    teleop = DeviceTeleop(dev)
    start, r0 = task.tcp_pose()
    end, _ = _drive(task, teleop, spacemouse_reports(device_to_raw([0.08, 0, 0, 0, 0, 0.09])), 4, dev.feed)
    assert np.linalg.norm(end - start) < 1e-3  # inside the deadband: no motion
    teleop.settings.lock = "translation"  # rotation ignored, translation kept
    _, r1 = _drive(task, teleop, spacemouse_reports(device_to_raw([0, 0.8, 0, 0, 0, 0.8])), 4, dev.feed)
    assert np.abs(matrix_to_rotvec(r1 @ r0.T)).max() < 0.01
    teleop.settings.lock = "none"
    teleop.clutch = False  # the clutch off: motion stops in the same tick
    a, _ = task.tcp_pose()
    b, _ = _drive(task, teleop, [], 4, dev.feed)
    assert np.linalg.norm(b - a) < 2e-3 and not teleop.status.engaged
    # a gamepad moves only while its dead-man button (LB / L1) is held
    pad = Gamepad(ReplayTransport(write_stream(tmp_path / "p.jsonl", XBOX, [])))
    gt = DeviceTeleop(pad)
    a, _ = task.tcp_pose()
    b, _ = _drive(task, gt, [gamepad_frame({"ABS_Y": -32768})], 4, pad.feed)
    assert np.linalg.norm(b - a) < 2e-3 and "hold LB to move" in gt.status_text()
    c, _ = _drive(task, gt, [gamepad_frame({"BTN_TL": 1})], 4, pad.feed)
    assert c[0] - b[0] > 0.03 and gt.status.moving
    task.close()


def test_buttons_give_the_lifecycle(tmp_path):
    dev = SpaceMouse(ReplayTransport(write_stream(tmp_path / "s.jsonl", COMPACT, [])))
    t = DeviceTeleop(dev)
    target = TeleopTarget(np.zeros(3), np.eye(3), np.array([0.08]), np.array([0.0]))

    def at(now, held):
        dev.feed(button_report(held), at=now)
        return t.step(target, 0.1, np.eye(3), now=now)

    assert at(0.0, {"right"}) == [] and at(0.2, set()) == ["start_save"]  # a tap
    assert at(1.0, {"right"}) == [] and at(1.9, {"right"}) == ["discard"] and at(2.0, set()) == []  # a hold
    assert at(3.0, {"left"}) == [] and at(3.1, set()) == ["toggle_tool"]
    assert at(3.2, {"left"}) == [] and at(4.1, {"left"}) == ["reset"] and at(4.2, set()) == []
    assert at(4.5, {"left", "right"}) == [] and not t.clutch and at(4.7, set()) == []  # the chord: clutch
    assert at(5.0, {"left", "right"}) == [] and t.clutch and at(5.2, set()) == []
    # a tap shorter than a control period, both edges between two ticks, still counts
    dev.feed(button_report({"left"}), at=6.0)
    dev.feed(button_report(set()), at=6.03)
    assert t.step(target, 0.1, np.eye(3), now=6.1) == ["toggle_tool"]
    pad = Gamepad(ReplayTransport(write_stream(tmp_path / "p.jsonl", DUALSENSE, [])))
    g = DeviceTeleop(pad)
    pad.feed(gamepad_frame({"BTN_SOUTH": 1}), at=0.0)
    assert g.step(target, 0.1, np.eye(3), now=0.0) == ["start_save"]  # on press
    pad.feed(gamepad_frame({"BTN_SOUTH": 0, "BTN_NORTH": 1}), at=0.1)  # triangle: base / tool frame
    assert g.step(target, 0.1, np.eye(3), now=0.1) == [] and g.settings.frame == "tool"
    pad.feed(gamepad_frame({"BTN_NORTH": 0, "BTN_THUMBL": 1}), at=0.2)
    g.step(target, 0.1, np.eye(3), now=0.2)
    assert g.settings.lock == "translation"


#: The expert moves up to 0.4 m/s: the stream is made for, and replayed with, these full-deflection speeds.
EXPERT_SPEEDS = {"speed": 0.6, "turn_speed": 1.5}


def _write_expert_stream(tmp_path) -> Path:
    entries, _ = expert_stream("lift", seed=0, **EXPERT_SPEEDS)
    return write_stream(tmp_path / "lift-expert.jsonl", COMPACT, entries)


def test_dp3_collect_records_the_lift_expert_from_a_spacemouse_stream(tmp_path):
    stream = _write_expert_stream(tmp_path)
    out = tmp_path / "sm.zarr"
    r = subprocess.run([COLLECT, "--robot", "gripper", "--task", "lift", "--source", "spacemouse", "--device",
                        f"file:{stream}", "--speed", "0.6", "--turn-speed", "1.5", "--no-browser", "--no-mcap",
                        "--seed", "0", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stdout + r.stderr
    ds = open_dataset(out)
    assert ds.n_episodes == 1 and ds.episodes()[0].success and ds.episodes()[0].source == "spacemouse"
    assert "saved episode 0" in r.stdout and "SpaceMouse Compact" in r.stdout


def test_unplugging_the_device_mid_episode_holds_the_robot_and_keeps_saved_episodes(tmp_path):
    """The stream: start, move, save (kept with --keep-failures), start again, move, then the read fails as an
    unplugged hidraw node does (ENODEV) — through the robot interface and its safety layer."""
    entries: list = [(0.0, button_report({"right"})), (0.05, button_report(set()))]
    for k in range(30):
        entries += [(0.2 + 0.01 * k, r) for r in spacemouse_reports(device_to_raw([0, 0.6, 0, 0, 0, 0]))]
    entries += [(0.55, r) for r in spacemouse_reports(np.zeros(6))]
    entries += [(0.7, button_report({"right"})), (0.75, button_report(set())),  # save
                (1.0, button_report({"right"})), (1.05, button_report(set()))]  # start the next one
    for k in range(30):
        entries += [(1.2 + 0.01 * k, r) for r in spacemouse_reports(device_to_raw([0.6, 0, 0, 0, 0, 0]))]
    entries.append((1.6, "ENODEV"))
    stream = write_stream(tmp_path / "unplug.jsonl", COMPACT, entries)
    out = tmp_path / "u.zarr"
    r = subprocess.run([COLLECT, "--robot", "sim:gripper", "--source", "spacemouse", "--device", f"file:{stream}",
                        "--no-browser", "--no-mcap", "--keep-failures", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "unplugged" in r.stderr and "held still" in r.stderr and "1 saved episode" in r.stderr, r.stderr
    ds = open_dataset(out)
    assert ds.n_episodes == 1 and len(ds.episode(0)["action"]) > 3


def test_the_robot_holds_still_after_a_read_error(tmp_path):
    """In process: after the device fails, every command repeats the last target, and the TCP stays there."""
    from dp3_toolkit.collect.live import LiveCollector
    from dp3_toolkit.collect.recording import dataset_metadata
    from dp3_toolkit.dataset.store import DatasetWriter

    task = make_task("lift", "gripper", TaskConfig(render=False))
    entries = [(0.0, r) for r in spacemouse_reports(device_to_raw([0, 0.7, 0, 0, 0, 0]))] + [(0.25, "EIO")]
    dev = SpaceMouse(ReplayTransport(write_stream(tmp_path / "e.jsonl", COMPACT, entries)))
    messages: list[str] = []
    lc = LiveCollector(task, DatasetWriter.create(tmp_path / "h.zarr", dataset_metadata(task)), None, port=None,
                       device=DeviceTeleop(dev), out=messages.append)
    dev.start()
    actions = []
    for _ in range(12):
        lc.tick()
        actions.append(task.pose_action(lc.target.position, lc.target.rotation, lc.target.tool))
        time.sleep(0.05)
    assert lc.device_error is not None and "stopped answering (EIO)" in lc.device_error
    assert any("held still" in m for m in messages)
    tail = np.array(actions[-5:])
    assert np.ptp(tail, axis=0).max() == 0.0  # the target no longer moves
    p1, _ = task.tcp_pose()
    for _ in range(5):
        lc.tick()
    p2, _ = task.tcp_pose()
    assert np.linalg.norm(p2 - p1) < 1e-3
    task.close()


def test_no_device_and_bad_streams_are_one_clear_error(tmp_path):
    out = tmp_path / "none.zarr"
    for source, what in (("spacemouse", "no SpaceMouse found"), ("gamepad", "no gamepad found")):
        r = subprocess.run([COLLECT, "--source", source, "--no-browser", "--out", str(out)], capture_output=True,
                           text=True, timeout=120, stdin=subprocess.DEVNULL)
        assert r.returncode == 1 and what in r.stderr and "--device file:PATH" in r.stderr, r.stderr
        assert r.stderr.count("error:") == 1 and not out.exists()
    junk = tmp_path / "junk.jsonl"
    junk.write_text("hello\n")
    with pytest.raises(DeviceError, match="not a device stream"):
        open_device("spacemouse", f"file:{junk}")
    with pytest.raises(DeviceError, match="no such device stream"):
        open_device("gamepad", f"file:{tmp_path / 'missing.jsonl'}")
    with pytest.raises(DeviceError, match="is not a SpaceMouse"):
        open_device("spacemouse", f"file:{write_stream(tmp_path / 'k.jsonl', {'model': 'keyboard'}, [])}")


def test_gamepads_are_found_from_the_kernels_sysfs_entries(tmp_path):
    """find_gamepads reads /sys/class/input/event*/device as the kernel lays it out: a pad (BTN_SOUTH and two
    stick axes) is listed, a keyboard is not."""
    def entry(n, name, vendor, keys_hex, abs_hex):
        d = tmp_path / f"event{n}" / "device"
        (d / "capabilities").mkdir(parents=True)
        (d / "id").mkdir()
        (d / "name").write_text(name + "\n")
        (d / "id" / "vendor").write_text(vendor + "\n")
        (d / "id" / "product").write_text("0b13\n")
        (d / "capabilities" / "key").write_text(keys_hex + "\n")
        (d / "capabilities" / "abs").write_text(abs_hex + "\n")

    # BTN_SOUTH is bit 0x130 = 304: word 4 (of 64 bits) bit 48; ABS_X, ABS_Y bits 0, 1
    entry(3, "AT Translated Set 2 keyboard", "0001", "fffffffffffffffe", "0")
    entry(7, "Xbox Wireless Controller", "045e", "7fff000000000000 0 0 0 0", "3003f")
    pads = find_gamepads(tmp_path)
    assert [p["model"] for p in pads] == ["Xbox Wireless Controller"]
    assert pads[0]["path"] == "/dev/input/event7" and pads[0]["vendor_id"] == 0x045E


def test_status_line_and_browser_show_the_devices_live_state(tmp_path, monkeypatch):
    import io

    from dp3_toolkit.collect.live import LiveCollector
    from dp3_toolkit.collect.recording import dataset_metadata
    from dp3_toolkit.collect.terminal import StatusLine
    from dp3_toolkit.dataset.store import DatasetWriter

    monkeypatch.setenv("COLUMNS", "400")
    task = make_task("hand_lift", "allegro", TaskConfig(camera=CameraConfig(32, 32)))
    pad = Gamepad(ReplayTransport(write_stream(tmp_path / "p.jsonl", DUALSENSE, [])))
    stream = io.StringIO()
    lc = LiveCollector(task, DatasetWriter.create(tmp_path / "s.zarr", dataset_metadata(task)), None, port=0,
                       device=DeviceTeleop(pad), status_line=StatusLine(stream, rate=1000.0))
    try:
        start, _ = task.tcp_pose()
        pad.feed(gamepad_frame({"ABS_Y": 0, "BTN_TL": 1, "ABS_RZ": 255}))  # stick away, L1 held, R2 fully in
        for _ in range(3):
            lc.tick()
        text = stream.getvalue()
        assert "gamepad x+0.00 y+1.00" in text and "buttons L1" in text and "moving" in text and "frame base" in text
        md = lc.device_md.content
        assert "buttons: L1" in md and "moving" in md and "frame **base**" in md
        # R2 closes the Allegro hand toward its closed pose (a hand command from the trigger)
        np.testing.assert_allclose(lc.target.tool, task.tool_low, atol=1e-6)
        assert task.tcp_pose()[0][0] - start[0] > 0.01
        pad.feed(gamepad_frame({"BTN_TL": 0}))  # the dead-man released: held, and both views say so
        lc.tick()
        assert "hold L1 to move" in stream.getvalue() and "dead-man released" in lc.device_md.content
    finally:
        lc.server.stop()
        task.close()
