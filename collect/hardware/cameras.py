"""`open_camera`: the camera a ``--camera`` value names — a RealSense (live or a recording) or a ROS 2 MCAP
recording. The registry of real camera sources; each is imported only when chosen."""

from __future__ import annotations

import numpy as np

from dp3_toolkit.collect.errors import CameraSourceError
from dp3_toolkit.collect.hardware.camera_source import CameraSource
from dp3_toolkit.collect.hardware.mcap_camera import MCAP_DEFAULT_TOPICS, McapCameraSource


def open_camera(spec: str, extrinsics: np.ndarray | None = None, filters: tuple[str, ...] = (),
                align_to_color: bool = True) -> CameraSource:
    """A source from a ``--camera`` value: ``realsense`` (the first connected camera), ``realsense:SERIAL``,
    ``realsense-file:PATH`` (a recording played back), or ``mcap:PATH[,DEPTH_TOPIC,INFO_TOPIC[,COLOR_TOPIC]]`` (a
    ROS 2 recording; the topics default to the RealSense ROS 2 wrapper's aligned-depth ones)."""
    kind, _, arg = spec.partition(":")
    if kind == "mcap":
        path, *topics = arg.split(",")
        if not path or len(topics) not in (0, 2, 3):
            raise CameraSourceError(f"--camera {spec!r}: write mcap:PATH or mcap:PATH,DEPTH_TOPIC,INFO_TOPIC[,COLOR_TOPIC]")
        if not topics:
            topics = list(MCAP_DEFAULT_TOPICS)
        return McapCameraSource(path, topics[0], topics[1], topics[2] if len(topics) > 2 else None, extrinsics)
    if kind in ("realsense", "realsense-file"):
        from dp3_toolkit.collect.hardware.realsense import RealSenseConfig, RealSenseSource

        config = RealSenseConfig(filters=tuple(filters), align_to_color=align_to_color)
        if kind == "realsense-file":
            if not arg:
                raise CameraSourceError("--camera realsense-file:PATH needs the recording's path")
            return RealSenseSource.open_recording(arg, config, extrinsics=extrinsics)
        return RealSenseSource.open_device(arg or None, config, extrinsics=extrinsics)
    raise CameraSourceError(f"unknown camera {spec!r}: use sim, realsense, realsense:SERIAL, realsense-file:PATH or "
                            f"mcap:PATH")
