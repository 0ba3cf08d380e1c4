"""dp3-collect with a real camera: a RealSense recording written by pyrealsense2 replaces the simulated camera
beside the simulated robot; its clouds are the recording's depth placed by the calibration file and processed like
simulated ones, the dataset records the device and the calibration, and a missing camera, a missing or mismatched
calibration and a recording that ends too early are refused."""

from __future__ import annotations

import atexit
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from dp3_toolkit.collect.hardware.calibration import Calibration, CharucoBoard
from dp3_toolkit.collect.hardware.camera_source import frame_cloud
from dp3_toolkit.collect.hardware.realsense import RealSenseSource, StreamIntrinsics, rays
from dp3_toolkit.dataset.pointcloud import PointCloudProcessor, processing_from_attrs
from dp3_toolkit.dataset.store import open_dataset
from realsense_helpers import intrinsics, write_recording

COLLECT = str(Path(sys.executable).parent / "dp3-collect")
W, H = 64, 48
COLOR = intrinsics(W, H, 70.0, 70.0, 31.5, 23.5)
DEPTH = intrinsics(W, H, 60.0, 60.0, 31.5, 23.5)


def camera_to_base() -> np.ndarray:
    """A camera 1.2 m in front of the robot looking back at it (OpenCV axes: z forward, y down)."""
    T = np.eye(4)
    T[:3, :3] = np.stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]], axis=1)
    T[:3, 3] = [1.2, 0.0, 0.3]
    return T


_RECORDINGS: dict[tuple[int, str], Path] = {}  # written once per test process (each takes 1/30 s per frame)


def make_recording(tmp_path: Path, frames: int, serial: str = "123456789012") -> Path:
    """A RealSense recording of a tilted board in ``tmp_path`` (a copy of the one this process wrote first)."""
    key = (frames, serial)
    if key not in _RECORDINGS:
        folder = Path(tempfile.mkdtemp(prefix="dp3-rs-recording-"))
        atexit.register(shutil.rmtree, folder, True)
        _RECORDINGS[key] = _write_board(folder, frames, serial)
    return Path(shutil.copyfile(_RECORDINGS[key], tmp_path / "table.db3"))


def _write_board(tmp_path: Path, frames: int, serial: str) -> Path:
    d = StreamIntrinsics.from_rs(DEPTH)
    z = 0.75 / (rays(d) @ np.array([0.0, 0.3, 1.0]) / np.linalg.norm([0.0, 0.3, 1.0]))  # a tilted board
    raw = np.repeat(np.round(z / 0.001).astype(np.uint16)[None], frames, axis=0)
    raw[:, :, :8] = 0  # no return on the left edge
    rgb = np.random.default_rng(0).integers(0, 256, (frames, H, W, 3), dtype=np.uint8)
    T = np.eye(4)
    T[0, 3] = 0.015
    return write_recording(tmp_path / "table.db3", raw, rgb, DEPTH, COLOR, T, fps=30, serial=serial)


def calibration(tmp_path: Path, K: np.ndarray, size=(W, H)) -> Path:
    cal = Calibration("eye_to_hand", camera_to_base(), K, np.zeros(5), size[0], size[1], CharucoBoard(),
                      {"reprojection_px": 0.1, "hand_eye_px": 0.2, "hand_eye_mm": 0.3, "hand_eye_deg": 0.05}, 12)
    return cal.save(tmp_path / "calib.json")


def run(*args):
    return subprocess.run([COLLECT, *map(str, args)], capture_output=True, text=True, timeout=600, check=False,
                          stdin=subprocess.DEVNULL)


def test_collect_records_a_realsense_recording_beside_the_simulated_robot(tmp_path):
    rec = make_recording(tmp_path, 130)
    cal = calibration(tmp_path, StreamIntrinsics.from_rs(COLOR).K)
    out = tmp_path / "real.zarr"
    p = run("--robot", "gripper", "--task", "lift", "--source", "scripted", "--episodes", "1", "--num-points", "128",
            "--camera", f"realsense-file:{rec}", "--calibration", cal, "--out", out, "--no-mcap")
    assert p.returncode == 0, p.stderr
    ds = open_dataset(out)
    ep = ds.episode(0)
    n = len(ep["action"])
    assert ds.n_episodes == 1 and n > 10
    assert ep["depth"].shape == (n, H, W) and ep["point_cloud"].shape == (n, 128, 3)
    cam = ds.attrs["camera"]
    assert cam["source"]["serial_number"] == "123456789012" and cam["source"]["kind"] == "realsense"
    assert cam["calibration"]["setup"] == "eye_to_hand" and cam["calibration"]["n_poses"] == 12
    np.testing.assert_allclose(cam["intrinsics"], StreamIntrinsics.from_rs(COLOR).K)  # colour-aligned depth
    np.testing.assert_allclose(cam["extrinsics"], camera_to_base())
    # The stored clouds are the recording's frames, in order, through the dataset's own processing record.
    proc = PointCloudProcessor(processing_from_attrs(ds.attrs))
    with RealSenseSource.open_recording(rec, extrinsics=camera_to_base()) as src:
        for i in range(n):
            frame = src.read()
            np.testing.assert_array_equal(ep["depth"][i], frame.depth)
            np.testing.assert_array_equal(ep["point_cloud"][i], frame_cloud(frame, proc))
    crop = np.array(ds.attrs["crop_box"])
    real = ep["point_cloud"][0]
    assert (real >= crop[0] - 1e-6).all() and (real <= crop[1] + 1e-6).all()
    assert cam["name"] == "realsense:123456789012"
    # A second session (another recording of the same camera) appends to the same dataset (the entry point in this
    # process: no second interpreter start-up).
    from dp3_toolkit.collect.cli import main

    second = make_recording(tmp_path / "b", 130) if (tmp_path / "b").mkdir() is None else None
    assert main(["--robot", "gripper", "--task", "lift", "--source", "scripted", "--episodes", "1", "--num-points",
                 "128", "--camera", f"realsense-file:{second}", "--calibration", str(cal), "--out", str(out),
                 "--no-mcap"]) == 0
    assert open_dataset(out).n_episodes == 2


def test_real_camera_refusals_leave_no_dataset(tmp_path, capsys):
    """Each refusal is one error and exit status 1 before a dataset is written (dp3-collect's entry point in this
    process; its console script runs in the test above)."""
    from test_collect import refused_here

    rec = make_recording(tmp_path, 12)
    out = tmp_path / "x.zarr"
    base = ("--robot", "gripper", "--task", "lift", "--source", "scripted", "--episodes", "1", "--no-mcap",
            "--out", str(out))
    good = str(calibration(tmp_path, StreamIntrinsics.from_rs(COLOR).K))
    (wrong := tmp_path / "wrong").mkdir()  # calibration() writes DIR/calib.json
    (none := tmp_path / "none").mkdir()
    for args, message in (
            (("--camera", "realsense", "--calibration", str(calibration(none, np.eye(3)))),
             "no RealSense camera is connected"),
            (("--camera", f"realsense-file:{rec}"), "needs a calibration file"),
            (("--camera", f"realsense-file:{rec}", "--calibration",
              str(calibration(wrong, np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]), (640, 480)))),
             "was made for a 640×480 image"),
            (("--camera", f"realsense-file:{rec}", "--calibration", good, "--workers", "2"), "--workers 1"),
            (("--camera", f"realsense-file:{rec}", "--calibration", good), "the recording ended after 12 frames")):
        assert message in refused_here(capsys, *base, *args)
        assert not out.exists() or open_dataset(out).n_episodes == 0


def test_eye_in_hand_camera_moves_with_the_tcp_in_the_dataset_and_the_viewer(tmp_path):
    """An eye-in-hand calibration: each frame's cloud is placed by that frame's TCP pose; the viewer's frustum
    follows the TCP and its crop edit re-processes with the moving camera."""
    import socket

    from dp3_toolkit.dataset.tools import moving_camera_pose
    from dp3_toolkit.viewer.cli import serve

    rec = make_recording(tmp_path, 130)
    T_fc = np.eye(4)
    T_fc[:3, 3] = [0.0, 0.05, -0.04]  # 5 cm beside the TCP, 4 cm up, looking along the tool axis (down)
    cal = Calibration("eye_in_hand", T_fc, StreamIntrinsics.from_rs(COLOR).K, np.zeros(5), W, H, CharucoBoard(),
                      {"reprojection_px": 0.1, "hand_eye_px": 0.2, "hand_eye_mm": 0.3, "hand_eye_deg": 0.05}, 11)
    out = tmp_path / "wrist.zarr"
    p = run("--robot", "gripper", "--task", "lift", "--source", "scripted", "--episodes", "1", "--num-points", "128",
            "--camera", f"realsense-file:{rec}", "--calibration", cal.save(tmp_path / "wrist.json"), "--out", out,
            "--no-mcap")
    assert p.returncode == 0, p.stderr
    ds = open_dataset(out)
    cam = ds.attrs["camera"]
    assert "extrinsics" not in cam and np.allclose(cam["T_flange_camera"], T_fc)
    ep = ds.episode(0)
    n = len(ep["action"])
    poses = [moving_camera_pose(ep["state"][i], ds.attrs["home_rotation"], T_fc) for i in range(n)]
    assert np.linalg.norm(poses[0][:3, 3] - poses[-1][:3, 3]) > 0.1  # the camera travelled with the hand
    proc = PointCloudProcessor(processing_from_attrs(ds.attrs))
    with RealSenseSource.open_recording(rec) as src:
        for i in (0, n // 2, n - 1):
            while (frame := src.read()).index < i:
                pass
            expected = frame_cloud(frame, proc, poses[i])
            np.testing.assert_allclose(ep["point_cloud"][i], expected, atol=1e-5)

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server, viewer, _ = serve(str(out), port=port)
    try:
        assert viewer.flange_camera is not None and viewer.can_edit_crop
        for i in (0, n - 1):
            viewer.show_frame(i)
            np.testing.assert_allclose(viewer.frustum.position, poses[i][:3, 3], atol=1e-5)
        copy = open_dataset(viewer.write_crop())
        np.testing.assert_allclose(copy.episode(0)["point_cloud"], ep["point_cloud"], atol=1e-5)
    finally:
        viewer.stop()
        server.stop()


def test_viewer_places_the_camera_by_another_calibration_file(tmp_path):
    """dp3-view --calibration: a new calibration (the camera found 5 cm off) moves the frustum, the uncropped depth
    and, written back, the re-processed clouds — the recording itself is unchanged."""
    import socket

    from dp3_toolkit.viewer.cli import serve

    rec = make_recording(tmp_path, 130)
    out = tmp_path / "real.zarr"
    p = run("--robot", "gripper", "--task", "lift", "--source", "scripted", "--episodes", "1", "--num-points", "128",
            "--camera", f"realsense-file:{rec}", "--calibration", calibration(tmp_path, StreamIntrinsics.from_rs(
                COLOR).K), "--out", out, "--no-mcap")
    assert p.returncode == 0, p.stderr
    moved = camera_to_base()
    moved[:3, 3] += [0.0, 0.05, 0.0]
    new = Calibration("eye_to_hand", moved, StreamIntrinsics.from_rs(COLOR).K, np.zeros(5), W, H, CharucoBoard(),
                      {"hand_eye_mm": 0.4}, 14).save(tmp_path / "new.json")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server, viewer, _ = serve(str(out), port=port, calibration=str(new))
    try:
        np.testing.assert_allclose(viewer.frustum.position, moved[:3, 3], atol=1e-6)
        copy = open_dataset(viewer.write_crop())
    finally:
        viewer.stop()
        server.stop()
    np.testing.assert_allclose(copy.attrs["camera"]["extrinsics"], moved)
    old = open_dataset(out)
    np.testing.assert_allclose(old.attrs["camera"]["extrinsics"], camera_to_base())  # the recording is unchanged
    a, b = old.episode(0)["point_cloud"][0], copy.episode(0)["point_cloud"][0]
    real = lambda c: c[np.abs(c).sum(1) > 0]  # noqa: E731
    assert abs(real(b)[:, 1].mean() - real(a)[:, 1].mean() - 0.05) < 0.01  # the same wall, 5 cm along y
