"""`RealSenseSource`: an Intel RealSense through pyrealsense2 — a live camera by serial number, or a recording
played back frame by frame (``.db3`` from pyrealsense2 ≥ 2.58, ROS1 ``.bag`` from older SDKs).

Both paths deliver the SDK's raw frames (after its optional post-processing filters, applied to depth in the SDK)
to one converter: depth in metres from the device's depth scale, colour as RGB, each stream's own intrinsics, and —
when colour is recorded and ``align_to_color`` is on — depth re-projected onto the colour grid, so the frame
carries the **colour** stream's intrinsics (the official DP3 real-robot code unprojects colour-aligned depth with
the depth stream's intrinsics, which shifts the cloud by the lens difference). The alignment is the SDK's
geometry done in numpy: deproject each depth pixel with the depth intrinsics, move it by the depth→colour
extrinsics, project it with the colour intrinsics (the SDK's distortion models, checked against
``rs2_project_point_to_pixel``), fill its footprint and keep the nearest surface; the aligned value is the z of the
point in the colour camera (the SDK keeps the depth camera's z), so back-projection with the colour intrinsics
returns the same 3-D points.

Playback follows the order that delivers every frame (pause, start every sensor with a copying callback, seek to 0,
resume, wait for the end), de-duplicates by frame number and pairs each depth frame with the colour frame nearest
in time. The live path (``pipeline`` + ``wait_for_frames``) cannot run without a camera; it is kept to those few
SDK calls and shares everything else with playback.
"""

from __future__ import annotations

import datetime
import functools
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from dp3_toolkit.collect.hardware.camera_source import CameraFrame, CameraSource
from dp3_toolkit.collect.errors import CameraSourceError

FILTERS = ("decimation", "threshold", "spatial", "temporal", "hole_filling")
_END = object()


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise CameraSourceError("the RealSense source needs pyrealsense2: pip install 'dp3-toolkit[realsense]'"
                                ) from None
    return rs


@dataclass(frozen=True)
class RealSenseConfig:
    """Streams and processing. ``filters``: any of `FILTERS`, applied to depth in that order (the SDK's own
    post-processing blocks); ``threshold`` keeps depths in [``min_depth``, ``max_depth``] metres."""

    width: int = 640
    height: int = 480
    fps: int = 30
    color: bool = True
    align_to_color: bool = True
    filters: tuple[str, ...] = ()
    decimation: int = 2
    min_depth: float = 0.1
    max_depth: float = 2.0

    def __post_init__(self) -> None:
        bad = [f for f in self.filters if f not in FILTERS]
        if bad:
            raise CameraSourceError(f"unknown RealSense filter(s) {bad}; choose from {', '.join(FILTERS)}")
        if not 0 <= self.min_depth < self.max_depth:
            raise CameraSourceError(f"need 0 ≤ min_depth < max_depth, got {self.min_depth}, {self.max_depth}")

    def to_record(self) -> dict[str, Any]:
        return {"width": self.width, "height": self.height, "fps": self.fps, "color": self.color,
                "align_to_color": self.align_to_color, "filters": list(self.filters), "decimation": self.decimation,
                "min_depth": self.min_depth, "max_depth": self.max_depth}


@dataclass(frozen=True)
class StreamIntrinsics:
    """A stream's pinhole model as the SDK states it (``model``: the rs2 distortion name, ``coeffs``: 5 values)."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "none"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_rs(cls, i: Any) -> StreamIntrinsics:
        return cls(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy),
                   str(i.model).split(".")[-1], tuple(float(c) for c in i.coeffs))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return self.model != "none" and any(c != 0.0 for c in self.coeffs)

    def to_record(self) -> dict[str, Any]:
        return {"K": self.K.tolist(), "model": self.model, "coeffs": list(self.coeffs), "width": self.width,
                "height": self.height}


def _distort(x: np.ndarray, y: np.ndarray, intr: StreamIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalized undistorted → distorted coordinates, as the SDK's projection applies each model."""
    if not intr.distorted:
        return x, y
    c = intr.coeffs
    r2 = x * x + y * y
    f = 1 + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2
    if intr.model in ("modified_brown_conrady", "inverse_brown_conrady"):  # tangential on the radially scaled point
        x, y = x * f, y * f
        return x + 2 * c[2] * x * y + c[3] * (r2 + 2 * x * x), y + 2 * c[3] * x * y + c[2] * (r2 + 2 * y * y)
    if intr.model == "brown_conrady":
        return x * f + 2 * c[2] * x * y + c[3] * (r2 + 2 * x * x), y * f + 2 * c[3] * x * y + c[2] * (r2 + 2 * y * y)
    raise CameraSourceError(f"distortion model {intr.model!r} is not supported (none, brown_conrady, "
                            f"modified_brown_conrady, inverse_brown_conrady)")


def project(points: np.ndarray, intr: StreamIntrinsics) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3), with the SDK's projection for the stream's distortion model."""
    p = np.asarray(points)
    x, y = _distort(p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], intr)
    return np.stack([x * intr.fx + intr.ppx, y * intr.fy + intr.ppy], axis=1)


@functools.lru_cache(maxsize=8)
def _rays_cached(intr: StreamIntrinsics) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(intr.width, dtype=float), np.arange(intr.height, dtype=float))
    xd, yd = (uu - intr.ppx) / intr.fx, (vv - intr.ppy) / intr.fy
    x, y = xd, yd
    if intr.distorted and intr.model != "modified_brown_conrady":
        for _ in range(30):
            dx, dy = _distort(x, y, intr)
            x, y = x + (xd - dx), y + (yd - dy)
    r = np.stack([x, y, np.ones_like(x)], axis=-1)
    r.setflags(write=False)
    return r


def rays(intr: StreamIntrinsics) -> np.ndarray:
    """(H, W, 3) rays with unit z through every pixel centre: ``point = ray · depth``, as the SDK deprojects —
    inverting the projection's distortion for brown_conrady and inverse_brown_conrady (fixed-point iterations),
    none for modified_brown_conrady (the SDK does not undistort that model either). Cached per stream; read-only."""
    return _rays_cached(intr)


@functools.lru_cache(maxsize=8)
def _flat_rays32(intr: StreamIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    r = rays(intr).astype(np.float32)
    return r[..., 0].reshape(-1), r[..., 1].reshape(-1)


def align_depth_to_color(depth: np.ndarray, depth_intr: StreamIntrinsics, color_intr: StreamIntrinsics,
                         T_color_depth: np.ndarray) -> np.ndarray:
    """Depth (metres, depth grid) re-projected onto the colour grid; each value is the z of the nearest surface in
    the colour camera, 0 where no depth pixel lands.

    Each depth pixel's centre is moved into the colour camera and projected; it fills the colour pixels whose
    centres lie within its footprint — the depth pixel's size scaled by the two focal lengths and depths
    (``f_c / f_d · z_d / z_c``; the SDK projects the pixel's corners instead, the same footprint up to the
    lens distortion and the cameras' small relative rotation) — and the nearest surface wins."""
    z = depth.reshape(-1).astype(np.float32, copy=False)
    rx, ry = _flat_rays32(depth_intr)
    X, Y = rx * z, ry * z
    R = T_color_depth[:3, :3].astype(np.float32)
    t = T_color_depth[:3, 3].astype(np.float32)
    Zc = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * z + t[2]
    with np.errstate(divide="ignore", invalid="ignore"):  # pixels without depth: dropped below
        xc = (R[0, 0] * X + R[0, 1] * Y + R[0, 2] * z + t[0]) / Zc
        yc = (R[1, 0] * X + R[1, 1] * Y + R[1, 2] * z + t[1]) / Zc
        xc, yc = _distort(xc, yc, color_intr)
        scale = z / Zc
    u, v = xc * color_intr.fx + color_intr.ppx, yc * color_intr.fy + color_intr.ppy
    su, sv = (0.5 * color_intr.fx / depth_intr.fx) * scale, (0.5 * color_intr.fy / depth_intr.fy) * scale
    w, h = color_intr.width, color_intr.height
    ok = (z > 0) & (Zc > 0) & (u + su > -0.5) & (u - su < w - 0.5) & (v + sv > -0.5) & (v - sv < h - 0.5)
    u, v, su, sv, Zc = u[ok], v[ok], su[ok], sv[ok], Zc[ok]
    # Colour pixels whose centres fall inside the footprint; a footprint narrower than a pixel claims the nearest.
    u0 = np.floor(u - su + 0.5).astype(np.int32)
    u1 = np.maximum(np.floor(u + su + 0.5).astype(np.int32), u0 + 1)
    v0 = np.floor(v - sv + 0.5).astype(np.int32)
    v1 = np.maximum(np.floor(v + sv + 0.5).astype(np.int32), v0 + 1)
    out = np.full(h * w, np.inf, np.float32)
    for j in range(int((v1 - v0).max(initial=1))):
        for i in range(int((u1 - u0).max(initial=1))):
            uu, vv = u0 + i, v0 + j
            m = (uu < u1) & (vv < v1) & (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            np.minimum.at(out, vv[m] * w + uu[m], Zc[m])
    out[np.isinf(out)] = 0.0
    return out.reshape(h, w)


def choose_serial(connected: list[str], serial: str | None) -> str:
    """The camera to open: ``serial`` if it is connected, else the first connected one; a clear error otherwise."""
    if not connected:
        raise CameraSourceError("no RealSense camera is connected (pyrealsense2 sees none): plug it into a USB 3 "
                                "port, check `rs-enumerate-devices`, or play a recording back with "
                                "--camera realsense-file:PATH")
    if serial is not None and serial not in connected:
        raise CameraSourceError(f"no RealSense with serial {serial!r} is connected; connected: "
                                f"{', '.join(sorted(connected))}")
    return serial or sorted(connected)[0]


def _extrinsics(e: Any) -> np.ndarray:
    """rs2_extrinsics (rotation column-major) → 4×4 ``T_to_from``."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(e.rotation, float).reshape(3, 3).T
    T[:3, 3] = np.asarray(e.translation, float)
    return T


@dataclass
class _Raw:
    stream: str  # "depth" or "color"
    number: int
    timestamp: float  # seconds
    data: np.ndarray
    intr: StreamIntrinsics
    units: float = 1.0


class RealSenseSource(CameraSource):
    """Frames from a RealSense. Open with `open_device` (live) or `open_recording` (playback)."""

    def __init__(self) -> None:  # use the two constructors below
        self.config = RealSenseConfig()
        self.info: dict[str, Any] = {}
        self.extrinsics: np.ndarray | None = None
        self._T_color_depth = np.eye(4)
        self._filters: list[Any] = []
        self._n = 0

    # ---- opening --------------------------------------------------------------------------------------------------
    @classmethod
    def open_recording(cls, path: str | Path, config: RealSenseConfig | None = None,
                       extrinsics: np.ndarray | None = None) -> RealSenseSource:
        """Play back a recording (``.db3``, or ``.bag`` from pyrealsense2 < 2.58) as fast as it is read."""
        rs = _rs()
        path = Path(path)
        if not path.is_file():
            raise CameraSourceError(f"RealSense recording {path} does not exist")
        self = cls()
        self.config = config or RealSenseConfig()
        self.extrinsics = None if extrinsics is None else np.asarray(extrinsics, float)
        try:
            self._dev = rs.context().load_device(str(path))
        except RuntimeError as exc:
            raise CameraSourceError(f"{path} is not a RealSense recording pyrealsense2 {getattr(rs, '__version__', '')} can read "
                                    f"({exc}); .db3 needs pyrealsense2 ≥ 2.58, .bag one older") from None
        self._playback = self._dev.as_playback()
        self._playback.set_real_time(False)
        sensors = self._dev.query_sensors()
        depth = [(s, p) for s in sensors for p in s.get_stream_profiles() if p.stream_type() == rs.stream.depth]
        color = [(s, p) for s in sensors for p in s.get_stream_profiles() if p.stream_type() == rs.stream.color]
        if not depth:
            raise CameraSourceError(f"{path} has no depth stream (streams: "
                                    f"{sorted({str(p.stream_type()) for s in sensors for p in s.get_stream_profiles()})})"
                                    f"; record with the depth stream enabled")
        if not (self.config.color and color):
            color = []
        self._describe(self._dev, {"kind": "realsense", "path": str(path)}, depth[0][1], color[0][1] if color else None,
                       depth[0][0])
        self._build_filters()
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self._seen: set[tuple[str, int]] = set()
        self._pending: list[_Raw] = []
        self._colors: list[_Raw] = []
        self._ended = False
        self._closed = False
        chosen: dict[int, tuple[Any, list[Any]]] = {}
        for s, p in depth[:1] + color[:1]:
            chosen.setdefault(id(s), (s, []))[1].append(p)
        self._sensors = [s for s, _ in chosen.values()]
        for s, profiles in chosen.values():
            s.open(profiles if len(profiles) > 1 else profiles[0])
        self._playback.pause()
        for s in self._sensors:
            s.start(self._on_frame)
        self._playback.seek(datetime.timedelta(0))
        self._playback.resume()
        self._watch = threading.Thread(target=self._wait_for_end, daemon=True)
        self._watch.start()
        return self

    @classmethod
    def open_device(cls, serial: str | None = None, config: RealSenseConfig | None = None,
                    extrinsics: np.ndarray | None = None, record_to: str | Path | None = None) -> RealSenseSource:
        """Stream from a connected camera (the first one, or the one with ``serial``); ``record_to`` also writes
        the SDK's own recording (``.db3``)."""
        rs = _rs()
        ctx = rs.context()
        serial = choose_serial([d.get_info(rs.camera_info.serial_number) for d in ctx.query_devices()], serial)
        self = cls()
        self.config = c = config or RealSenseConfig()
        self.extrinsics = None if extrinsics is None else np.asarray(extrinsics, float)
        cfg = rs.config()
        cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        if c.color:
            cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        if record_to is not None:
            if Path(record_to).suffix != ".db3":
                raise CameraSourceError(f"pyrealsense2 ≥ 2.58 records only .db3 files, got {record_to}")
            cfg.enable_record_to_file(str(record_to))
        self._pipe = rs.pipeline(ctx)
        profile = self._pipe.start(cfg)
        dp = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        cp = profile.get_stream(rs.stream.color).as_video_stream_profile() if c.color else None
        self._describe(profile.get_device(), {"kind": "realsense", "serial": serial}, dp, cp,
                       profile.get_device().first_depth_sensor())
        self._build_filters()
        return self

    def _describe(self, dev: Any, info: dict[str, Any], depth_profile: Any, color_profile: Any, depth_sensor: Any
                  ) -> None:
        rs = _rs()
        for key in ("name", "serial_number", "firmware_version", "product_line", "usb_type_descriptor"):
            ci = getattr(rs.camera_info, key)
            if dev.supports(ci):
                info[key] = dev.get_info(ci)
        ds = depth_sensor.as_depth_sensor() if depth_sensor.is_depth_sensor() else None
        if ds is None:
            raise CameraSourceError("the depth stream's sensor reports no depth scale (not a depth sensor)")
        self._depth_scale = float(ds.get_depth_scale())
        options = {}
        for opt in depth_sensor.get_supported_options():
            try:
                options[str(opt).split(".")[-1]] = float(depth_sensor.get_option(opt))
            except RuntimeError:
                pass
        info["depth_options"] = options
        info["depth_scale"] = self._depth_scale
        info["depth_intrinsics"] = StreamIntrinsics.from_rs(depth_profile.as_video_stream_profile().get_intrinsics()
                                                           ).to_record()
        if color_profile is not None:
            self._T_color_depth = _extrinsics(depth_profile.get_extrinsics_to(color_profile))
            info["color_intrinsics"] = StreamIntrinsics.from_rs(
                color_profile.as_video_stream_profile().get_intrinsics()).to_record()
            info["T_color_depth"] = self._T_color_depth.tolist()
        info["settings"] = self.config.to_record()
        info["sdk"] = getattr(rs, "__version__", "unknown")
        self._has_color = color_profile is not None
        self.info = info

    def _build_filters(self) -> None:
        rs = _rs()
        c, out = self.config, []
        for name in c.filters:
            if name == "decimation":
                out.append(rs.decimation_filter(c.decimation))
            elif name == "threshold":
                out.append(rs.threshold_filter(c.min_depth, c.max_depth))
            elif name == "spatial":
                out.append(rs.spatial_filter())
            elif name == "temporal":
                out.append(rs.temporal_filter())
            elif name == "hole_filling":
                out.append(rs.hole_filling_filter(1))
        self._filters = out

    # ---- frames ---------------------------------------------------------------------------------------------------
    def _raw(self, f: Any) -> _Raw:
        rs = _rs()
        is_depth = f.profile.stream_type() == rs.stream.depth
        if is_depth:
            for flt in self._filters:
                f = flt.process(f)
        vp = f.profile.as_video_stream_profile()
        data = np.asanyarray(f.get_data()).copy()
        units = self._depth_scale
        if is_depth and f.is_depth_frame():
            units = float(f.as_depth_frame().get_units()) or units
        if not is_depth:
            fmt = vp.format()
            if fmt == rs.format.bgr8:
                data = data[..., ::-1].copy()
            elif fmt in (rs.format.rgba8, rs.format.bgra8):
                data = data[..., [2, 1, 0] if fmt == rs.format.bgra8 else [0, 1, 2]].copy()
            elif fmt != rs.format.rgb8:
                raise CameraSourceError(f"colour format {fmt} is not supported (rgb8, bgr8, rgba8, bgra8)")
        return _Raw("depth" if is_depth else "color", int(f.get_frame_number()), f.get_timestamp() / 1e3, data,
                    StreamIntrinsics.from_rs(vp.get_intrinsics()), units)

    def _on_frame(self, f: Any) -> None:
        try:
            item: Any = self._raw(f)
        except Exception as exc:  # the SDK swallows callback errors: hand them to read()
            item = exc
        self._put(item)

    def _put(self, item: Any) -> None:
        """Queue ``item`` for `read`, waiting while the queue is full (bounded: playback waits for the reader
        instead of filling memory) — but not once the source is closed, which nothing reads any more."""
        while not self._closed:
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _wait_for_end(self) -> None:
        rs = _rs()
        while not self._closed and self._playback.current_status() != rs.playback_status.stopped:
            time.sleep(0.005)
        for s in self._sensors:
            try:
                s.stop()
            except RuntimeError:
                pass
        self._put(_END)  # a plain put blocked for good on a full queue: close() then waited its 5 s for this thread

    def _read(self) -> CameraFrame | None:
        if hasattr(self, "_pipe"):
            return self._read_live()
        while True:
            if self._pending and (not self._has_color or self._ended or
                                  (self._colors and self._colors[-1].timestamp >= self._pending[0].timestamp)):
                depth = self._pending.pop(0)
                return self._frame(depth, self._nearest_color(depth.timestamp))
            if self._ended:
                return None
            item = self._queue.get()
            if item is _END:
                self._ended = True
                continue
            if isinstance(item, Exception):
                raise CameraSourceError(f"RealSense playback failed: {item}") from item
            key = (item.stream, item.number)
            if key in self._seen:
                continue
            self._seen.add(key)
            if item.stream == "depth":
                self._pending.append(item)
            else:
                self._colors = [*self._colors[-3:], item]

    def _nearest_color(self, t: float) -> _Raw | None:
        if not self._colors:
            return None
        return min(self._colors, key=lambda c: abs(c.timestamp - t))

    def _read_live(self) -> CameraFrame:
        frames = self._pipe.wait_for_frames(5000)
        depth = self._raw(frames.get_depth_frame())
        color = self._raw(frames.get_color_frame()) if self._has_color else None
        return self._frame(depth, color)

    def _frame(self, depth: _Raw, color: _Raw | None) -> CameraFrame:
        z = depth.data.astype(np.float32) * np.float32(depth.units)
        intr = depth.intr
        rgb = None
        if color is not None and self.config.align_to_color:  # unaligned colour is not on the depth grid: left out
            z = align_depth_to_color(z, depth.intr, color.intr, self._T_color_depth)
            intr, rgb = color.intr, color.data
        frame = CameraFrame(z, intr.K, depth.timestamp, rgb, self.extrinsics, self._n, rays(intr))
        self._n += 1
        return frame

    def close(self) -> None:
        if hasattr(self, "_pipe"):
            self._pipe.stop()
            return
        if hasattr(self, "_playback"):
            self._closed = True
            if not self._ended:
                self._playback.pause()
                for s in self._sensors:
                    try:
                        s.stop()
                    except RuntimeError:
                        pass
            self._watch.join(timeout=5)
            for s in self._sensors:
                try:
                    s.close()
                except RuntimeError:
                    pass
