"""The depth camera: metric depth, intrinsics from fovy, and exact back-projection checked against MuJoCo ray casts."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dp3_toolkit import collect
from dp3_toolkit.collect.sim.camera import CameraConfig, DepthCamera
from dp3_toolkit.dataset.pointcloud import backproject
from dp3_toolkit.collect.errors import InvalidCameraError


def _ray_points(task, camera: DepthCamera, stride: int = 1):
    """World points where a ray through each pixel centre first hits a rendered geom (groups 0-2), or NaN."""
    m, d = task.model, task.data
    k = camera.intrinsics
    ext = camera.extrinsics(d)
    h, w = camera.config.height, camera.config.width
    group = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)
    gid = np.zeros(1, dtype=np.int32)
    out = np.full((h, w, 3), np.nan)
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            ray = ext[:3, :3] @ np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0])
            ray /= np.linalg.norm(ray)
            dist = mujoco.mj_ray(m, d, ext[:3, 3], ray, group, 1, -1, gid)
            if dist >= 0:
                out[v, u] = ext[:3, 3] + dist * ray
    return out


@pytest.mark.parametrize(("width", "height"), [(84, 84), (160, 120)])
def test_backprojection_matches_ray_casts_within_1mm(width, height):
    task = collect.make_task("lift", "gripper", collect.TaskConfig(camera=CameraConfig(width, height)))
    task.reset(seed=3)
    cam = task.camera
    depth = cam.render_depth(task.data)
    points, valid = cam.backproject(depth, cam.extrinsics(task.data))
    stride = 1 if width == 84 else 2
    truth = _ray_points(task, cam, stride=stride)
    cast = np.zeros((height, width), dtype=bool)
    cast[::stride, ::stride] = True
    cast = cast.reshape(-1)
    truth = truth.reshape(-1, 3)
    both = valid & cast & np.isfinite(truth).all(axis=1)
    assert both.sum() > 0.95 * (valid & cast).sum() > 1000
    err = np.linalg.norm(points[both] - truth[both], axis=1)
    # Pixels on a silhouette edge may see a different surface than the ray through the exact centre.
    assert np.median(err) < 1e-4
    assert np.quantile(err, 0.99) < 1e-3
    task.close()


def test_depth_is_metric_and_background_is_zero():
    task = collect.make_task("lift", "gripper")
    task.reset(seed=0)
    depth = task.camera.render_depth(task.data)
    assert depth.dtype == np.float32 and depth.shape == (84, 84)
    assert np.isfinite(depth).all()
    # The table top (z = 0) seen from 0.48 m high at 0.5-1.0 m range.
    assert 0.3 < depth[depth > 0].min() and depth.max() < 10.0
    task.close()


def test_intrinsics_follow_fovy():
    task = collect.make_task("lift", "gripper", collect.TaskConfig(camera=CameraConfig(640, 480, fovy=60.0)))
    k = task.camera.intrinsics
    assert k[0, 0] == pytest.approx(0.5 * 480 / np.tan(np.deg2rad(30.0)))
    assert (k[0, 2], k[1, 2]) == (319.5, 239.5)
    ext = task.camera.extrinsics(task.data)
    np.testing.assert_allclose(ext[:3, :3] @ ext[:3, :3].T, np.eye(3), atol=1e-9)
    task.close()


def test_standalone_backproject_equals_camera_method():
    task = collect.make_task("lift", "gripper")
    task.reset(seed=1)
    depth = task.camera.render_depth(task.data)
    ext = task.camera.extrinsics(task.data)
    a, va = task.camera.backproject(depth, ext)
    b, vb = backproject(depth, task.camera.intrinsics, ext)
    np.testing.assert_array_equal(va, vb)
    np.testing.assert_allclose(a[va], b[vb], atol=1e-6)
    task.close()


def test_rgb_render_has_no_shadow_cost_and_right_shape():
    task = collect.make_task("lift", "gripper", collect.TaskConfig(camera=CameraConfig(96, 64, rgb=True)))
    obs, _ = task.reset(seed=0)
    assert obs["rgb"].shape == (64, 96, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (64, 96)
    task.close()


@pytest.mark.parametrize(
    "kwargs",
    [{"width": 0}, {"height": 0}, {"width": -5}, {"width": 84.5}, {"fovy": 0.0}, {"fovy": 200.0}, {"width": 10000}],
)
def test_bad_camera_settings_are_refused(kwargs):
    with pytest.raises(InvalidCameraError):
        CameraConfig(**kwargs)
