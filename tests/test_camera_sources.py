"""Camera sources: RealSense recordings written by pyrealsense2 itself (software device + recorder) and played back
through `RealSenseSource` (frames, depth scale, intrinsics, extrinsics, timestamps, device info; colour-aligned
depth unprojected with the colour intrinsics; the SDK's filters; our projection against the SDK's), the simulated
camera as a source (the same cloud the task observes), a ROS 2 MCAP recording as a source, and the refusals."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np
import pyrealsense2 as rs
import pytest
from dp3_toolkit.collect.hardware.camera_source import CameraFrame, frame_cloud
from dp3_toolkit.collect.hardware.cameras import open_camera
from dp3_toolkit.collect.hardware.mcap_camera import McapCameraSource
from dp3_toolkit.collect.errors import CameraSourceError
from dp3_toolkit.collect.sim.sim_camera import MujocoCameraSource
from dp3_toolkit.collect.hardware.realsense import (
    RealSenseConfig,
    RealSenseSource,
    StreamIntrinsics,
    choose_serial,
    project,
    rays,
)
from dp3_toolkit.collect.rotations import rotvec_to_matrix
from dp3_toolkit.dataset.pointcloud import PointCloudConfig, PointCloudProcessor
from realsense_helpers import intrinsics, write_recording

N, H, W, FPS = 6, 48, 64, 30
PLANE_N = np.array([0.15, -0.2, 1.0]) / np.linalg.norm([0.15, -0.2, 1.0])  # a tilted wall in the depth camera
PLANE_D = 0.8


def plane_depth(intr: StreamIntrinsics, step: int = 0) -> np.ndarray:
    """z-depth of the plane n·p = d (moved 1 cm further per frame) seen through ``intr``."""
    r = rays(intr)
    return (PLANE_D + 0.01 * step) / (r @ PLANE_N)


def plane_residual(points_depth_frame: np.ndarray, step: int = 0) -> np.ndarray:
    return np.abs(points_depth_frame @ PLANE_N - (PLANE_D + 0.01 * step))


D_INTR = intrinsics(W, H, 60.0, 60.0, 31.5, 23.5)
C_INTR = intrinsics(W, H, 75.0, 74.0, 33.0, 22.0)
T_CD = np.eye(4)
T_CD[:3, :3] = rotvec_to_matrix(np.array([0.0, math.radians(2.0), 0.0]))
T_CD[:3, 3] = [0.015, 0.0, 0.0]  # the colour lens 15 mm beside the depth origin, turned 2°


def recording(tmp_path, color=True, depth=True, patch=False):
    d = StreamIntrinsics.from_rs(D_INTR)
    raw = np.stack([np.round(plane_depth(d, i) / 0.001) for i in range(N)]).astype(np.uint16)
    if patch:
        raw[:, 20:26, 30:36] = 0  # a hole for the hole-filling filter
    rgb = np.random.default_rng(0).integers(0, 256, (N, H, W, 3), dtype=np.uint8)
    path = write_recording(tmp_path / "cam.db3", raw if depth else None, rgb if color else None, D_INTR, C_INTR, T_CD,
                           FPS)
    return path, raw, rgb


def test_playback_keeps_depth_scale_intrinsics_timestamps_and_device_info(tmp_path):
    path, raw, _ = recording(tmp_path)
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = rotvec_to_matrix(np.array([0.3, -0.2, 0.1]))
    T_base_cam[:3, 3] = [1.0, 0.2, 0.5]
    with RealSenseSource.open_recording(path, RealSenseConfig(align_to_color=False), extrinsics=T_base_cam) as src:
        frames = list(src)
    assert [f.index for f in frames] == list(range(N))  # every frame, once, in order
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(N) / FPS, atol=1e-6)
    d = StreamIntrinsics.from_rs(D_INTR)
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.depth, raw[i].astype(np.float32) * np.float32(src.info["depth_scale"]))
        np.testing.assert_array_equal(f.intrinsics, d.K)
        assert f.color is None  # unaligned colour is not on the depth grid
    assert src.info["serial_number"] == "123456789012" and src.info["firmware_version"] == "5.16.0.1"
    assert src.info["depth_scale"] == pytest.approx(0.001)
    np.testing.assert_allclose(src.info["T_color_depth"], T_CD, atol=1e-6)
    assert src.info["settings"]["align_to_color"] is False
    # The processed cloud: exact back-projection into the base frame, then crop + FPS — every point on the wall.
    proc = PointCloudProcessor(PointCloudConfig(num_points=256))
    cloud = frame_cloud(frames[2], proc)
    assert cloud.shape == (256, 3)
    in_cam = (cloud - T_base_cam[:3, 3]) @ T_base_cam[:3, :3]
    assert plane_residual(in_cam, 2).max() < 0.6e-3  # 1 mm depth steps
    with pytest.raises(CameraSourceError, match="no camera-to-base transform"):
        frame_cloud(CameraFrame(frames[0].depth, frames[0].intrinsics, 0.0), proc)


def test_aligned_depth_is_unprojected_with_the_colour_intrinsics(tmp_path):
    path, raw, rgb = recording(tmp_path)
    with RealSenseSource.open_recording(path) as src:
        frames = list(src)
    assert len(frames) == N
    c = StreamIntrinsics.from_rs(C_INTR)
    T_dc = np.linalg.inv(np.asarray(src.info["T_color_depth"]))
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.intrinsics, c.K)  # the grid the depth now lives on
        np.testing.assert_array_equal(f.color, rgb[i])  # the colour frame recorded at the same time
        valid = f.depth.reshape(-1) > 0
        assert valid.mean() > 0.85  # the wall fills the colour view except a border the depth camera does not see
        pts_c = rays(c).reshape(-1, 3)[valid] * f.depth.reshape(-1, 1)[valid]
        pts_d = pts_c @ T_dc[:3, :3].T + T_dc[:3, 3]
        # Every aligned pixel is a point of the wall: the footprint splat keeps each within half a depth pixel.
        assert np.median(plane_residual(pts_d, i)) < 1e-3 and plane_residual(pts_d, i).max() < 6e-3
    # The official real-robot code's mistake — colour-aligned depth unprojected with the depth intrinsics — puts
    # the same pixels about a centimetre off the wall.
    valid = frames[0].depth.reshape(-1) > 0
    z = frames[0].depth.reshape(-1, 1)[valid]
    right = (rays(c).reshape(-1, 3)[valid] * z) @ T_dc[:3, :3].T + T_dc[:3, 3]
    wrong = (rays(StreamIntrinsics.from_rs(D_INTR)).reshape(-1, 3)[valid] * z) @ T_dc[:3, :3].T + T_dc[:3, 3]
    assert np.median(plane_residual(wrong)) > max(5e-3, 10 * np.median(plane_residual(right)))


@pytest.mark.parametrize("model", ["none", "brown_conrady", "modified_brown_conrady", "inverse_brown_conrady"])
def test_projection_and_deprojection_match_the_sdk(model):
    coeffs = (0.0,) * 5 if model == "none" else (0.08, -0.04, 0.0015, -0.001, 0.01)
    ri = intrinsics(640, 480, 610.0, 608.0, 321.5, 243.0, model, coeffs)
    ours = StreamIntrinsics.from_rs(ri)
    pts = np.random.default_rng(1).uniform([-0.3, -0.2, 0.4], [0.3, 0.2, 1.2], (200, 3))
    sdk = np.array([rs.rs2_project_point_to_pixel(ri, p.tolist()) for p in pts])
    np.testing.assert_allclose(project(pts, ours), sdk, atol=2e-3)
    r = rays(ours)
    for u, v in [(0, 0), (100, 400), (321, 243), (639, 479), (600, 20)]:
        np.testing.assert_allclose(r[v, u], rs.rs2_deproject_pixel_to_point(ri, [float(u), float(v)], 1.0),
                                   atol=1e-4)


def test_sdk_filters_run_on_replayed_depth(tmp_path):
    path, raw, _ = recording(tmp_path, patch=True)
    with RealSenseSource.open_recording(path, RealSenseConfig(align_to_color=False, filters=("decimation",))) as src:
        f = src.read()
    assert f.depth.shape == (H // 2, W // 2)
    assert f.intrinsics[0, 0] == pytest.approx(30.0, rel=0.02)  # the decimated stream's own intrinsics
    with RealSenseSource.open_recording(path, RealSenseConfig(align_to_color=False, filters=("hole_filling",))) as src:
        f = src.read()
    assert raw[0, 20:26, 30:36].max() == 0 and (f.depth[20:26, 30:36] > 0).all()
    cfg = RealSenseConfig(align_to_color=False, filters=("threshold",), min_depth=0.1, max_depth=0.75)
    with RealSenseSource.open_recording(path, cfg) as src:
        f = src.read()
    plain = raw[0] * 0.001
    assert (f.depth[(plain > 0.76)] == 0).all() and (f.depth[(plain < 0.74) & (plain > 0)] > 0).all()
    with pytest.raises(CameraSourceError, match="unknown RealSense filter"):
        RealSenseConfig(filters=("median",))


def test_missing_camera_unknown_serial_and_recordings_without_depth_are_refused(tmp_path):
    with pytest.raises(CameraSourceError, match="no RealSense camera is connected"):
        RealSenseSource.open_device()  # this machine has none
    with pytest.raises(CameraSourceError, match="no RealSense with serial '999' is connected; connected: 123, 456"):
        choose_serial(["456", "123"], "999")
    assert choose_serial(["456", "123"], None) == "123"
    with pytest.raises(CameraSourceError, match="does not exist"):
        RealSenseSource.open_recording(tmp_path / "none.db3")
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"not a recording" * 100)
    with pytest.raises(CameraSourceError, match="is not a RealSense recording"):
        RealSenseSource.open_recording(junk)
    path, _, _ = recording(tmp_path, depth=False)
    with pytest.raises(CameraSourceError, match="has no depth stream"):
        RealSenseSource.open_recording(path)


def test_simulated_camera_source_gives_the_tasks_own_cloud():
    from dp3_toolkit.collect import CameraConfig, TaskConfig, make_task

    task = make_task("lift", "gripper", TaskConfig(camera=CameraConfig(84, 84), num_points=512))
    obs, _ = task.reset(seed=4)
    frame = MujocoCameraSource(task).read()
    np.testing.assert_array_equal(frame.depth, obs["depth"])
    np.testing.assert_array_equal(frame_cloud(frame, task.pointcloud), obs["point_cloud"])
    task.close()


@pytest.mark.parametrize("pose", ["tilted", "axis-aligned"])
def test_the_crop_prefilter_keeps_exactly_the_points_of_a_full_back_projection(pose):
    """`frame_cloud` tests each pixel against the crop box before back-projecting it exactly (float32, 1 mm wide of
    the box): the cloud is that of back-projecting every pixel and cropping — with depths on the box's faces, rays
    parallel to its slabs (a camera looking straight down) and pixels with no return."""
    from dp3_toolkit.collect.hardware.camera_source import frame_points
    from dp3_toolkit.dataset.pointcloud import CropBox

    rng = np.random.default_rng(3)
    h, w = 60, 80
    K = np.array([[70.0, 0, 40.0], [0, 70.0, 30.0], [0, 0, 1]])  # the centre pixel's ray is the optical axis
    T = np.eye(4)
    if pose == "tilted":
        eye, target = np.array([0.7, -0.5, 0.8]), np.array([0.05, 0.0, 0.1])
        fwd = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        T[:3, :3] = np.stack([right, np.cross(fwd, right), fwd], axis=1)  # OpenCV axes: x right, y down, z ahead
        T[:3, 3] = eye
        crop = CropBox((-0.2, -0.3, -0.05), (0.3, 0.25, 0.4))
    else:  # looking straight down from 1 m: world x = camera x, world y = −camera y
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = [0.0, 0.0, 1.0]
        crop = CropBox((-0.1, -0.12, 0.2), (0.15, 0.1, 0.6))
    n = h * w  # as many points as pixels: FPS keeps every cropped point, in order, so any one missing shows
    proc = PointCloudProcessor(PointCloudConfig(num_points=n, crop=crop))
    full = PointCloudProcessor(PointCloudConfig(num_points=n))
    sampled = PointCloudProcessor(PointCloudConfig(num_points=256, crop=crop))
    base = rng.uniform(0.2, 1.4, (h, w)).astype(np.float32)
    for i in range(4):
        depth = base + np.float32(0.03 * i)
        depth[rng.random((h, w)) < 0.05] = 0.0  # no return
        if pose == "axis-aligned":  # depths landing exactly on the box's top and bottom faces (z = 1 - depth)
            depth[::7, ::5] = np.float32(1.0 - 0.6)
            depth[3::7, ::5] = np.float32(1.0 - 0.2)
        frame = CameraFrame(depth, K, float(i))
        points, _ = frame_points(frame, T)
        expected = full(points[crop.mask(points)])
        got = frame_cloud(frame, proc, T)
        np.testing.assert_array_equal(got, expected)
        assert 100 < (np.abs(got).sum(axis=1) > 0).sum() == int(crop.mask(points).sum())
        np.testing.assert_array_equal(frame_cloud(frame, sampled, T), sampled(points[crop.mask(points)]))


def test_mcap_recording_as_a_source(tmp_path):
    from test_mcap import _sim_bag

    bag = tmp_path / "cam.mcap"
    truth, ext, _ = _sim_bag(bag, steps=4, with_cloud=False)
    src = McapCameraSource(bag, "/camera/depth/image_raw", "/camera/depth/camera_info", extrinsics=ext)
    frames = list(src)
    assert len(frames) == 12  # 4 control steps × 3 camera frames
    np.testing.assert_allclose(np.diff([f.timestamp for f in frames]), [1 / 30, 1 / 30, 0.1 - 2 / 30] * 3 + [1 / 30] * 2,
                               atol=1e-6)
    np.testing.assert_allclose(frames[3].depth, np.round(truth[1]["depth"] * 1000) / 1000, atol=1e-6)
    assert src.info["width"] == 64 and frames[0].intrinsics.shape == (3, 3)
    with pytest.raises(CameraSourceError, match="none of the mapped topics"):
        McapCameraSource(bag, "/nope", "/nope_info")
    same = open_camera(f"mcap:{bag},/camera/depth/image_raw,/camera/depth/camera_info", extrinsics=ext).read()
    np.testing.assert_array_equal(same.depth, frames[0].depth)
    with pytest.raises(CameraSourceError, match="aligned_depth_to_color"):
        open_camera(f"mcap:{bag}")  # the RealSense wrapper's default topics are not in this bag
    with pytest.raises(CameraSourceError, match="unknown camera 'kinect'"):
        open_camera("kinect")


OLD_SDK = Path(__file__).resolve().parents[1] / ".venv-rs257" / "bin" / "python"


def test_a_bag_written_by_an_older_sdk_plays_back(tmp_path):
    """pyrealsense2 2.57.7 (in .venv-rs257, from `.ci/setup.sh --test`) writes the ROS1 .bag format; ours reads it."""
    if not OLD_SDK.exists():
        pytest.skip(".venv-rs257 (pyrealsense2 2.57.7) is not set up: run .ci/setup.sh --test")
    d = StreamIntrinsics.from_rs(D_INTR)
    raw = np.stack([np.round(plane_depth(d, i) / 0.001) for i in range(N)]).astype(np.uint16)
    np.save(tmp_path / "raw.npy", raw)
    script = (f"import sys, numpy as np; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
              "from realsense_helpers import intrinsics, write_recording; "
              f"raw = np.load({str(tmp_path / 'raw.npy')!r}); "
              f"write_recording({str(tmp_path / 'old.bag')!r}, raw, None, intrinsics({W}, {H}, 60.0, 60.0, 31.5, 23.5), "
              "None, serial='222333444555')")
    p = subprocess.run([str(OLD_SDK), "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert p.returncode == 0, p.stderr
    with RealSenseSource.open_recording(tmp_path / "old.bag") as src:
        frames = list(src)
    assert len(frames) == N and src.info["serial_number"] == "222333444555"
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.depth, raw[i].astype(np.float32) * np.float32(src.info["depth_scale"]))
    np.testing.assert_array_equal(frames[0].intrinsics, d.K)


def test_the_devices_depth_scale_is_read_not_assumed(tmp_path):
    """A camera with 0.1 mm depth units (as D405s report): metres are raw × that scale, not × 1 mm."""
    raw = np.full((3, H, W), 8000, np.uint16)  # 0.8 m at 0.1 mm per unit
    path = write_recording(tmp_path / "fine.db3", raw, None, D_INTR, units=0.0001)
    with RealSenseSource.open_recording(path, RealSenseConfig(align_to_color=False)) as src:
        f = src.read()
    assert src.info["depth_scale"] == pytest.approx(1e-4)
    np.testing.assert_allclose(f.depth, 0.8, atol=1e-6)


def test_closing_a_playback_the_reader_fell_behind_on_leaves_no_thread_behind(tmp_path):
    """A recording longer than the frames a source queues (64), barely read before it is closed — dp3-collect
    ending a session, a refused dp3-deploy: the watcher that marks the end used to block for good putting the end
    marker on the full queue, and close() waited 5 s for it. Now close() ends it."""
    import threading
    import time

    d = StreamIntrinsics.from_rs(D_INTR)
    raw = np.repeat(np.round(plane_depth(d) / 0.001).astype(np.uint16)[None], 60, axis=0)
    rgb = np.zeros((60, H, W, 3), np.uint8)
    path = write_recording(tmp_path / "long.db3", raw, rgb, D_INTR, C_INTR, T_CD, FPS)
    before = set(threading.enumerate())
    src = RealSenseSource.open_recording(path)
    assert src.read() is not None
    time.sleep(1.0)  # the playback runs to its end while the queue is full
    src.close()
    for t in set(threading.enumerate()) - before:
        t.join(timeout=1.0)
    assert not [t for t in set(threading.enumerate()) - before if t.is_alive()]
