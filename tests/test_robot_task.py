"""Teleoperation through the robot interface (`collect/robot_task.py`): the simulated workcell in its own real-time
process stands in for a real arm — same safety layer, same collector, same dataset layout as the in-process task."""

from __future__ import annotations

import io
import os
import pty
import select
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from dp3_toolkit.collect.sim.camera import CameraConfig
from dp3_toolkit.collect.live import LiveCollector
from dp3_toolkit.collect.recording import dataset_metadata
from dp3_toolkit.collect.hardware.robot_io import SafeRobot, SafetyLimits
from dp3_toolkit.collect.sim.sim_process import ProcessSimRobot
from dp3_toolkit.collect.robot_task import RobotTask
from dp3_toolkit.collect.sim.tasks import TaskConfig, make_task
from dp3_toolkit.collect.terminal import StatusLine
from dp3_toolkit.dataset.pointcloud import CropBox
from dp3_toolkit.dataset.store import DatasetWriter, check_compatible, open_dataset

BIN = Path(__file__).resolve().parents[1] / ".venv" / "bin"
CFG = TaskConfig(num_points=256, camera=CameraConfig(84, 84))


@pytest.fixture(scope="module")
def process_robot():
    robot = ProcessSimRobot("gripper", "lift", CFG, seed=3)
    yield robot
    robot.close()


def _task(robot, workspace=None, detector=True, **kw) -> RobotTask:
    crop = CropBox(*map(tuple, robot.crop))
    safe = SafeRobot(robot, SafetyLimits(workspace=workspace or (crop.low, crop.high), period=0.1))
    safe.close = lambda: None  # the module's robot process outlives each test
    return RobotTask("lift", safe, robot.camera(), crop=crop, num_points=256, robot_name="gripper",
                     home_rotation=robot.home_rotation, reset_scene=robot.reset,
                     detector=robot.is_success if detector else None, max_steps=robot.max_steps,
                     extra_metadata=robot.task_metadata, **kw)


def _run_ticks(lc: LiveCollector, n: int) -> None:
    nxt = time.perf_counter()
    for _ in range(n):
        lc.tick()
        nxt += 0.1
        time.sleep(max(0.0, nxt - time.perf_counter()))


def test_keyboard_teleop_records_the_layout_of_the_in_process_task(tmp_path, process_robot):
    task = _task(process_robot)
    ref = make_task("lift", "gripper", CFG)
    try:
        obs, _ = task.reset(3)
        ref_obs, _ = ref.reset(3)
        np.testing.assert_allclose(obs["agent_pos"], ref_obs["agent_pos"], atol=1e-6)  # same scene, same state
        assert {k: v.shape for k, v in obs.items()} == {k: v.shape for k, v in ref_obs.items()}
        np.testing.assert_array_equal(obs["depth"], ref_obs["depth"])
        np.testing.assert_allclose(obs["point_cloud"], ref_obs["point_cloud"], atol=1e-6)  # same cloud processing
        meta, ref_meta = dataset_metadata(task), dataset_metadata(ref)
        check_compatible(ref_meta, meta, "interface vs in-process")  # one dataset can hold both
        for key in ("state_names", "action_names", "joint_names", "crop_box", "randomization", "num_points"):
            assert meta[key] == ref_meta[key], key
        writer = DatasetWriter.create(tmp_path / "rt.zarr", meta)
        lines = []
        lc = LiveCollector(task, writer, None, first_seed=3, port=None, keep_failures=True, out=lines.append)
        lc.handle("start")
        for _ in range(3):
            lc.key("u", nudge=True)  # 3 cm up, 1 cm per press
        _run_ticks(lc, 12)
        lc.handle("save")
        assert lines[-1].startswith("saved episode 0 (12 steps, failed)"), lines
        ds = open_dataset(tmp_path / "rt.zarr")
        ep = ds.load(["state", "action", "point_cloud", "joint_pos", "depth"])
        assert ep["state"].shape == (12, 7) and ep["point_cloud"].shape == (12, 256, 3)
        assert ep["depth"].shape == (12, 84, 84) and ep["joint_pos"].shape == (12, 9)
        z = ep["state"][:, 2]
        assert 0.025 < z[-1] - z[0] < 0.035  # the TCP followed the keys, in real time
        np.testing.assert_allclose(ep["action"][-1, 2], z[0] + 0.03, atol=1e-4)
        # each frame's state is the robot as observed at that tick: the last action was commanded after it
        assert ep["action"][0, 2] > z[0] and np.all(np.diff(ep["state"][:, 2]) > -1e-3)
        lo, hi = np.asarray(meta["crop_box"])
        pc = ep["point_cloud"].reshape(-1, 3)
        pc = pc[np.any(pc != 0, axis=1)]  # padding points (a cloud with fewer points than 256 in the box) are zeros
        assert len(pc) >= 12 * 30
        assert np.all(pc >= lo - 1e-6) and np.all(pc <= hi + 1e-6)
    finally:
        ref.close()


def test_safety_layer_clamps_what_teleop_records(tmp_path, process_robot):
    """A target outside the box is clamped, a jump is rate-limited — the dataset records what was commanded."""
    ws = ((0.3, -0.3, 0.05), (0.7, 0.3, 0.55))
    task = _task(process_robot, workspace=ws)
    task.reset(4)
    lc = LiveCollector(task, DatasetWriter.create(tmp_path / "s.zarr", dataset_metadata(task)), None, first_seed=4,
                       port=None, keep_failures=True, out=lambda _m: None)
    lc.handle("start")
    lc.target.position = lc.target.position + np.array([0.0, 0.0, 0.5])  # far above the box
    _run_ticks(lc, 8)
    z = [task.observe()["agent_pos"][2]]
    assert z[0] <= ws[1][2] + 0.01
    assert task.safe.events["workspace"] >= 1 and task.safe.events["tcp_speed"] >= 1
    lc.handle("discard")


def test_a_save_longer_than_the_watchdog_leaves_the_robot_held_not_stopped(tmp_path):
    """Writing an episode and re-placing the scene send no command for as long as they take (a long episode, a slow
    disk, a loaded machine: longer than the 0.5 s watchdog at times), and so does setting up before the first
    command: the robot is held meanwhile, the watchdog does not latch, and the session goes on."""
    robot = ProcessSimRobot("gripper", "lift", CFG, seed=5)
    crop = CropBox(*map(tuple, robot.crop))
    safe = SafeRobot(robot, SafetyLimits(workspace=(crop.low, crop.high), period=0.1, watchdog=0.3))
    task = RobotTask("lift", safe, robot.camera(), crop=crop, num_points=256, robot_name="gripper",
                     home_rotation=robot.home_rotation, reset_scene=robot.reset, detector=robot.is_success,
                     max_steps=robot.max_steps, extra_metadata=robot.task_metadata)
    try:
        safe.start_watchdog()
        lines: list[str] = []
        lc = LiveCollector(task, DatasetWriter.create(tmp_path / "w.zarr", dataset_metadata(task)), None,
                           first_seed=5, port=None, keep_failures=True, out=lines.append)
        time.sleep(0.6)  # setting up (a browser view, a camera): nothing drives the robot yet
        for episode in range(2):
            lc.handle("start")
            lc.key("u", nudge=True)
            _run_ticks(lc, 5)
            lc.handle("save")
            assert lines[-1].startswith(f"saved episode {episode}"), lines
            time.sleep(0.6)  # as if writing had taken twice the watchdog's period
        assert safe.stopped_by is None and safe.events["stop:watchdog"] == 0
        assert safe.events["watchdog_paused"] >= 4  # each save's write and scene reset
        assert open_dataset(tmp_path / "w.zarr").n_episodes == 2
    finally:
        task.close()


def test_without_a_detector_saving_is_the_operators_verdict(tmp_path, process_robot, monkeypatch):
    """Hardware has no success detector: Enter saves the episode as successful; the status line says so; reset
    drives the arm back to where the session started."""
    monkeypatch.setenv("COLUMNS", "200")  # the status line is cut to the terminal's width, whatever runs the test
    task = _task(process_robot, detector=False)
    task.reset_scene = None  # as on hardware: the operator re-arranges the scene
    start = task.safe.state().tcp_position.copy()
    task._start = (start, task.safe.state().tcp_rotation.copy(), task.tool_q())
    stream = io.StringIO()
    lc = LiveCollector(task, DatasetWriter.create(tmp_path / "op.zarr", dataset_metadata(task)), None,
                       first_seed=0, port=None, status_line=StatusLine(stream, rate=1000.0))
    lc.handle("start")
    lc.key("i", nudge=True)
    _run_ticks(lc, 6)
    text = stream.getvalue()
    assert "\r\x1b[2K" in text and "REC ep 0" in text and "frames" in text and "TCP +0." in text
    assert "tool 80 mm" in text and "success: operator" in text
    lc.handle("save")
    assert "saved episode 0 (6 steps, success)" in stream.getvalue()
    assert open_dataset(tmp_path / "op.zarr").episodes()[0].success
    assert np.linalg.norm(task.safe.state().tcp_position - start) < 0.005  # back at the start pose after saving


def test_browser_view_of_a_robot_without_a_scene_model(tmp_path, process_robot):
    """A real robot has no MuJoCo scene to draw: the browser shows its TCP frame and the cloud."""
    task = _task(process_robot)
    lc = LiveCollector(task, DatasetWriter.create(tmp_path / "b.zarr", dataset_metadata(task)), None, first_seed=6,
                       port=0, out=lambda _m: None)
    try:
        assert lc.view is None and lc.tcp_frame is not None
        lc.key("u", nudge=True)
        _run_ticks(lc, 4)
        pos, _ = task.tcp_pose()
        np.testing.assert_allclose(lc.tcp_frame.position, pos, atol=1e-6)
        assert "lift" in lc.status_md.content and "idle" in lc.status_md.content
    finally:
        lc.server.stop()


def test_gripper_hand_tracking_moves_the_tcp_and_pinch_sets_the_opening(process_robot):
    from dp3_toolkit.collect.hand_teleop import GripperHandDriver
    from dp3_toolkit.retarget import HandFrame, HandSource, RetargetConfig

    class Hand(HandSource):
        def __iter__(self):
            for k in range(20):
                s = k / 19
                lm = np.zeros((21, 3))
                lm[8] = [0.08 - 0.07 * s, 0.0, 0.0]  # the index tip closes onto the thumb tip
                pose = np.eye(4)
                pose[:3, 3] = [0.0, 0.0, 0.05 * s]  # the wrist moves 5 cm along the operator's z
                yield HandFrame(k / 30.0, lm, pose)

    task = _task(process_robot)
    task.reset(5)
    config = RetargetConfig(workspace_scale=0.5)
    driver = GripperHandDriver(task, Hand(), config)
    pos0, rot0 = task.tcp_pose()
    actions = []
    while not driver.exhausted:
        actions.append(driver.action())
    assert driver.frames_used == 20 and driver.tracked
    expected = pos0 + 0.5 * np.asarray(config.operator_to_robot) @ np.array([0.0, 0.0, 0.05])
    np.testing.assert_allclose(actions[-1][:3], expected, atol=1e-9)
    np.testing.assert_allclose(actions[-1][3:6], task.pose_action(pos0, rot0, [0.0])[3:6], atol=1e-9)
    assert actions[-1][6] == pytest.approx(task.tool_low[0]) and actions[0][6] == pytest.approx(task.tool_high[0])
    driver.clutch(False)  # released: the target holds while the operator repositions
    held = driver.action()
    np.testing.assert_array_equal(held, actions[-1])


def _pty_run(args: list[str], keys: list[tuple[float, bytes]], timeout: float = 90.0) -> tuple[int, str]:
    master, slave = pty.openpty()
    proc = subprocess.Popen([str(BIN / "dp3-collect"), *args], stdin=slave, stdout=slave, stderr=slave,
                            close_fds=True)
    os.close(slave)
    out, started, end = b"", None, time.time() + timeout
    while time.time() < end and proc.poll() is None:
        if select.select([master], [], [], 0.05)[0]:
            try:
                out += os.read(master, 65536)
            except OSError:
                break
        if started is None and b"recording " in out:
            started = time.time()
        while started is not None and keys and time.time() > started + keys[0][0]:
            os.write(master, keys.pop(0)[1])
    try:
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    try:
        while select.select([master], [], [], 0.05)[0]:
            out += os.read(master, 65536)
    except OSError:
        pass
    os.close(master)
    return rc, out.decode(errors="replace")


def test_dp3_collect_robot_sim_over_ssh_shows_a_live_status_line(tmp_path):
    out = tmp_path / "ssh.zarr"
    keys = [(0.5, b"b"), (0.8, b"u"), (2.0, b"u"), (3.2, b"\r"), (3.7, b"\x1b")]  # presses > 0.8 s apart: 1 cm each
    rc, text = _pty_run(["--robot", "sim:gripper", "--no-browser", "--keep-failures", "--out", str(out),
                         "--no-mcap", "--num-points", "256"], keys)
    assert rc == 0, text[-3000:]
    assert "\x1b[2K" in text and "REC ep 0" in text and "TCP +0." in text and "success: not yet" in text, text[-3000:]
    assert "saved episode 0" in text and "saved 1 episodes" in text, text[-3000:]
    ds = open_dataset(out)
    assert ds.n_episodes == 1 and ds.attrs["robot"] == "gripper" and ds.attrs["task"] == "lift"
    assert ds.attrs["safety"]["max_tcp_speed"] == 0.25
    z = ds.load(["state"])["state"][:, 2]
    assert z[-1] - z[0] > 0.015  # two key presses, 1 cm each


def test_interface_refusals_change_nothing(tmp_path, capsys):
    from tests.test_collect import refused_here

    calib = tmp_path / "c.json"
    calib.write_text("{}")
    cases = [
        (["--robot", "franka:127.0.0.1"], "needs a real camera"),
        (["--robot", "xarm:127.0.0.1", "--camera", "realsense"], "needs --calibration"),
        (["--robot", "ur:127.0.0.1", "--camera", "realsense", "--calibration", str(calib)], "--workspace"),
        (["--robot", "sim:gripper", "--source", "scripted"], "runs the simulated expert in process"),
        (["--robot", "franka:127.0.0.1", "--camera", "realsense", "--calibration", str(calib), "--workspace",
          "0.3", "-0.3", "0.0", "0.7", "0.3", "0.5"], "cannot reach the Franka at 127.0.0.1"),
        (["--robot", "sim:gripper", "--max-speed", "3"], "--max-speed must be in (0, 1]"),
        (["--robot", "sim:allegro", "--hand-source", "webcam:0"], "for the Allegro hand use the in-process task"),
    ]
    for args, msg in cases:
        assert msg in refused_here(capsys, *args, "--no-browser", "--out", str(tmp_path / "x.zarr")), args
        assert not (tmp_path / "x.zarr").exists()
