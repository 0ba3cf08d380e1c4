"""`McapCameraSource`: depth (and colour) frames from a ROS 2 MCAP recording, decoded as `dp3-dataset import` does."""

from __future__ import annotations

import os

import numpy as np

from dp3_toolkit.collect.errors import CameraSourceError
from dp3_toolkit.collect.hardware.camera_source import CameraFrame, CameraSource

#: The RealSense ROS 2 wrapper's colour-aligned depth and its camera info.
MCAP_DEFAULT_TOPICS = ("/camera/camera/aligned_depth_to_color/image_raw",
                       "/camera/camera/aligned_depth_to_color/camera_info")


class McapCameraSource(CameraSource):
    """Depth (and optional colour) from a ROS 2 MCAP recording: ``sensor_msgs/Image`` depth (16UC1 mm or 32FC1 m)
    with its ``sensor_msgs/CameraInfo`` — the decoding `dp3-dataset import` uses."""

    def __init__(self, path: str | os.PathLike, depth_topic: str, camera_info_topic: str,
                 color_topic: str | None = None, extrinsics: np.ndarray | None = None) -> None:
        from dp3_toolkit.dataset.mcap_import import McapImportError, TopicMap, decode_image, read_ros2

        topics = {"depth": depth_topic, "camera_info": camera_info_topic}
        if color_topic:
            topics["rgb"] = color_topic
        try:
            streams = read_ros2(path, TopicMap(topics=topics))
        except McapImportError as exc:
            raise CameraSourceError(str(exc)) from None
        for k, msgs in streams.items():
            if not msgs:
                raise CameraSourceError(f"{path}: no messages on {topics[k]!r} ({k}); it is not a depth recording "
                                        f"with these topics")
        info = streams["camera_info"][0][1]
        self._K = np.asarray(info.k, float).reshape(3, 3)
        self._depth = streams["depth"]
        self._color = streams.get("rgb", [])
        self._decode = decode_image
        self._where = str(path)
        self._extrinsics = None if extrinsics is None else np.asarray(extrinsics, float)
        self._i = 0
        self.info = {"kind": "mcap", "path": str(path), "topics": topics, "width": int(info.width),
                     "height": int(info.height), "distortion_model": str(getattr(info, "distortion_model", ""))}

    def _read(self) -> CameraFrame | None:
        if self._i >= len(self._depth):
            return None
        stamp, msg = self._depth[self._i]
        depth = self._decode(msg, f"{self._where} depth")
        color = None
        if self._color:  # the colour image nearest in time
            j = int(np.argmin([abs(s - stamp) for s, _ in self._color]))
            color = self._decode(self._color[j][1], f"{self._where} rgb")
            if color.shape[:2] != depth.shape:
                raise CameraSourceError(f"{self._where}: colour {color.shape[:2]} and depth {depth.shape} images are "
                                        f"not on one pixel grid (register depth to colour when recording)")
        frame = CameraFrame(depth, self._K, stamp / 1e9, color, self._extrinsics, self._i)
        self._i += 1
        return frame
