"""Writing real RealSense recordings without a camera: pyrealsense2's software device and recorder, fed synthetic
frames at the stream rate (the file format is the SDK's own, so playback exercises the real reader)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs


def intrinsics(w: int, h: int, fx: float, fy: float, cx: float, cy: float, model: str = "brown_conrady",
               coeffs=(0.0, 0.0, 0.0, 0.0, 0.0)) -> rs.intrinsics:
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = w, h, fx, fy, cx, cy
    i.model = getattr(rs.distortion, model)
    i.coeffs = list(coeffs)
    return i


def write_recording(path: Path, depth_raw: np.ndarray | None, color: np.ndarray | None, depth_intr=None,
                    color_intr=None, T_color_depth: np.ndarray | None = None, fps: int = 30, units: float = 0.001,
                    serial: str = "123456789012", firmware: str = "5.16.0.1") -> Path:
    """``depth_raw`` (N, H, W) uint16 in ``units`` metres, ``color`` (N, H, W, 3) uint8 RGB; either may be None."""
    dev = rs.software_device()
    for info, value in ((rs.camera_info.name, "Intel RealSense D435 (synthetic)"),
                        (rs.camera_info.serial_number, serial), (rs.camera_info.firmware_version, firmware)):
        dev.update_info(info, value) if dev.supports(info) else dev.register_info(info, value)
    streams = []
    uid = 0
    if depth_raw is not None:
        ds = dev.add_sensor("Stereo Module")
        ds.add_read_only_option(rs.option.depth_units, units)
        n, h, w = depth_raw.shape
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs.stream.depth, 0, uid, w, h, fps, 2
        vs.fmt, vs.intrinsics = rs.format.z16, depth_intr
        dp = ds.add_video_stream(vs, True).as_video_stream_profile()
        streams.append((ds, dp, depth_raw, 2))
        uid += 1
    if color is not None:
        cs = dev.add_sensor("RGB Camera")
        n, h, w, _ = color.shape
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs.stream.color, 0, uid, w, h, fps, 3
        vs.fmt, vs.intrinsics = rs.format.rgb8, color_intr
        cp = cs.add_video_stream(vs, True).as_video_stream_profile()
        streams.append((cs, cp, color, 3))
    if depth_raw is not None and color is not None:
        T = np.eye(4) if T_color_depth is None else np.asarray(T_color_depth, float)
        ext = rs.extrinsics()
        ext.rotation = T[:3, :3].T.reshape(-1).tolist()  # column-major; the default is all zeros
        ext.translation = T[:3, 3].tolist()
        streams[0][1].register_extrinsics_to(streams[1][1], ext)
    recorder = rs.recorder(str(path), dev)
    queues = []
    for sensor, profile, _, _ in streams:
        sensor.open(profile)
        q = rs.frame_queue()
        sensor.start(q)
        queues.append(q)
    for i in range(len(streams[0][2])):
        for sensor, profile, frames, bpp in streams:
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(frames[i])
            f.bpp, f.stride = bpp, frames.shape[2] * bpp
            f.timestamp, f.domain, f.frame_number, f.profile = i * 1000.0 / fps, rs.timestamp_domain.hardware_clock, i, profile
            if bpp == 2:
                f.depth_units = units
            sensor.on_video_frame(f)
        time.sleep(1.0 / fps)  # the recorder stamps arrival time: feed at the stream rate
    for sensor, *_ in streams:
        sensor.stop()
        sensor.close()
    recorder.pause()
    del recorder
    return Path(path)
