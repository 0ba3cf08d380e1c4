"""`DepthCamera`: renders metric depth (and optional RGB) from a fixed MuJoCo camera and back-projects it exactly.

Conventions, stored with every dataset so clouds can be regenerated from depth:
- ``intrinsics`` is the OpenCV pinhole matrix K (pixel centres at integer coordinates, ``cx = (W-1)/2``), derived
  from the camera's vertical field of view. The DP3 reference code uses ``cx = W/2``, a half-pixel shift (≈1 cm at
  1–2 m); we do not.
- ``extrinsics`` is the 4×4 camera-to-world transform in OpenCV axes (x right, y down, z forward).
- ``depth`` is z-depth along the optical axis in metres; pixels that see nothing are 0 (a real sensor's "no return").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from dp3_toolkit.collect.errors import InvalidCameraError
from dp3_toolkit.dataset.pointcloud import backproject

#: MuJoCo's camera looks along −z with y up; OpenCV's looks along +z with y down.
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraConfig:
    """Resolution and channels of the task camera. ``fovy`` (degrees) overrides the model's field of view."""

    width: int = 84
    height: int = 84
    rgb: bool = False
    fovy: float | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise InvalidCameraError(f"camera {name} must be a positive integer number of pixels, got {v!r}")
            if v > 4096:
                raise InvalidCameraError(f"camera {name} {v} is larger than the 4096-pixel limit")
        if self.fovy is not None and not (0.0 < float(self.fovy) < 180.0):
            raise InvalidCameraError(f"camera fovy must be in (0, 180) degrees, got {self.fovy!r}")


class DepthCamera:
    """Renders one named camera of a model. Create it once per model; `render` per step."""

    def __init__(self, model: mujoco.MjModel, camera: str, config: CameraConfig | None = None) -> None:
        self.config = config or CameraConfig()
        self.model = model
        self.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self.camera_id < 0:
            raise InvalidCameraError(f"the model has no camera named {camera!r}")
        self.camera_name = camera
        if self.config.fovy is not None:
            model.cam_fovy[self.camera_id] = float(self.config.fovy)
        if model.cam_sensorsize[self.camera_id].any():
            raise InvalidCameraError(f"camera {camera!r} sets sensorsize; use fovy-based cameras only")
        w, h = self.config.width, self.config.height
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), w)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), h)
        self._depth = mujoco.Renderer(model, height=h, width=w)
        self._depth.enable_depth_rendering()
        self._rgb: mujoco.Renderer | None = None
        if self.config.rgb:
            self._rgb = mujoco.Renderer(model, height=h, width=w)
            self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._far = 0.999 * model.vis.map.zfar * model.stat.extent
        k = self.intrinsics
        u = np.arange(w, dtype=np.float64)
        v = np.arange(h, dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        # Rays in the OpenCV camera frame with unit z: p_cam = ray * depth.
        self._rays = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1)

    @property
    def intrinsics(self) -> np.ndarray:
        """3×3 OpenCV camera matrix from the vertical field of view (square pixels, centred principal point)."""
        w, h = self.config.width, self.config.height
        f = 0.5 * h / math.tan(math.radians(float(self.model.cam_fovy[self.camera_id])) / 2.0)
        return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])

    def extrinsics(self, data: mujoco.MjData) -> np.ndarray:
        """4×4 camera-to-world transform (OpenCV axes) for the posed ``data``."""
        t = np.eye(4)
        t[:3, :3] = data.cam_xmat[self.camera_id].reshape(3, 3) @ _MJ_TO_CV
        t[:3, 3] = data.cam_xpos[self.camera_id]
        return t

    def render_depth(self, data: mujoco.MjData) -> np.ndarray:
        """Metric z-depth (H, W) float32; 0 where the ray hits nothing."""
        self._depth.update_scene(data, camera=self.camera_id)
        depth = self._depth.render().astype(np.float32, copy=False)
        depth[depth >= self._far] = 0.0
        return depth

    def render_rgb(self, data: mujoco.MjData) -> np.ndarray:
        """RGB (H, W, 3) uint8, shadows off. Requires ``CameraConfig(rgb=True)``."""
        if self._rgb is None:
            raise InvalidCameraError("this camera was created without rgb=True")
        self._rgb.update_scene(data, camera=self.camera_id)
        return self._rgb.render()

    def backproject(self, depth: np.ndarray, extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (H*W, 3) float32 for every pixel, and the mask of pixels with finite depth."""
        if depth.shape != self._rays.shape[:2]:
            raise InvalidCameraError(f"depth shape {depth.shape} does not match the camera's {self._rays.shape[:2]}")
        return backproject(depth, self.intrinsics, extrinsics, rays=self._rays)

    def close(self) -> None:
        self._depth.close()
        if self._rgb is not None:
            self._rgb.close()
