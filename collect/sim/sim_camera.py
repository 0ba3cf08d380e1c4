"""`MujocoCameraSource`: the simulated task camera behind the `CameraSource` interface, so code written for real
cameras (the robot-interface teleop, deployment) reads the workcell's camera the same way."""

from __future__ import annotations

from typing import Any

from dp3_toolkit.collect.hardware.camera_source import CameraFrame, CameraSource
from dp3_toolkit.collect.errors import CameraSourceError


class MujocoCameraSource(CameraSource):
    """The simulated task camera: renders the task's current state on every `read`."""

    def __init__(self, task: Any) -> None:
        if task.camera is None:
            raise CameraSourceError("the task was built with render=False; it has no camera to read")
        self.task = task
        self._n = 0
        cfg = task.config.camera
        self.info = {"kind": "mujoco", "name": task.camera.camera_name, "width": cfg.width, "height": cfg.height,
                     "rgb": bool(cfg.rgb)}

    def _read(self) -> CameraFrame:
        cam, data = self.task.camera, self.task.data
        color = cam.render_rgb(data) if self.task.config.camera.rgb else None
        frame = CameraFrame(cam.render_depth(data), cam.intrinsics, float(data.time), color, cam.extrinsics(data),
                            self._n)
        self._n += 1
        return frame
