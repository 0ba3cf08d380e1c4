"""`MujocoCameraSource`: a simulated task camera (the first, or one named) behind the `CameraSource` interface, so code written for real
cameras (the robot-interface teleop, deployment) reads the workcell's camera the same way."""

from __future__ import annotations

from typing import Any

from dp3_toolkit.collect.hardware.camera_source import CameraFrame, CameraSource
from dp3_toolkit.collect.errors import CameraSourceError


class MujocoCameraSource(CameraSource):
    """The simulated task camera: renders the task's current state on every `read`."""

    def __init__(self, task: Any, camera: str | None = None) -> None:
        if task.camera is None:
            raise CameraSourceError("the task was built with render=False; it has no camera to read")
        names = [c.camera_name for c in task.cameras]
        if camera is not None and camera not in names:
            raise CameraSourceError(f"the task renders camera(s) {', '.join(names)}, not {camera!r}")
        self.task = task
        self.cam = task.camera if camera is None else task.cameras[names.index(camera)]
        self._n = 0
        cfg = task.config.camera
        self.info = {"kind": "mujoco", "name": self.cam.camera_name, "width": cfg.width, "height": cfg.height,
                     "rgb": bool(cfg.rgb)}

    def _read(self) -> CameraFrame:
        cam, data = self.cam, self.task.data
        color = cam.render_rgb(data) if self.task.config.camera.rgb else None
        frame = CameraFrame(cam.render_depth(data), cam.intrinsics, float(data.time), color, cam.extrinsics(data),
                            self._n)
        self._n += 1
        return frame
