"""`CameraSource`: where depth frames come from — the simulated camera, a RealSense, or a recording — behind one
small interface, and `frame_cloud`, the one way a frame becomes a processed point cloud.

A `CameraFrame` holds metric z-depth (0 = no return), the OpenCV intrinsics of the stream the depth is expressed
in (the colour stream's once depth is aligned to colour), optional RGB on the same pixel grid, a timestamp in
seconds and, when known, the camera-to-base extrinsics (OpenCV axes). Every source's clouds go through
`dataset.pointcloud` (crop, voxel, outliers, FPS) exactly like the simulator's, so a dataset's
``point_cloud_processing`` record means the same thing whatever recorded it; `fused_cloud` does the same for several
cameras' frames at once (each placed by its own pose, processed together once). The sources are `realsense`,
`mcap_camera` and, in the workcell, `sim.sim_camera`; `cameras.open_camera` picks one from a ``--camera`` value.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from dp3_toolkit.collect.errors import CameraSourceError
from dp3_toolkit.dataset.pointcloud import PointCloudProcessor, backproject, rigid_transform


@dataclass
class CameraFrame:
    """One depth frame, with what it takes to turn it into points."""

    depth: np.ndarray  # (H, W) float32, metres along the optical axis; 0 where there is no return
    intrinsics: np.ndarray  # (3, 3) OpenCV K of the pixel grid ``depth`` lives on
    timestamp: float  # seconds, the source's clock
    color: np.ndarray | None = None  # (H, W, 3) uint8 RGB on the same grid, if recorded
    extrinsics: np.ndarray | None = None  # (4, 4) camera-to-base, if the source knows it
    index: int = 0  # frame number within the source
    rays: np.ndarray | None = None  # (H, W, 3) unit-z rays per pixel when the lens is distorted (else from K)


class CameraSource(ABC):
    """A stream of `CameraFrame` s. ``info`` describes the device and its settings (stored in dataset metadata)."""

    info: dict[str, Any]
    _peeked: CameraFrame | None = None

    @abstractmethod
    def _read(self) -> CameraFrame | None:
        """The source's next frame (subclasses)."""

    def read(self) -> CameraFrame | None:
        """The next frame; None when a recording has ended (a live camera blocks until the next one)."""
        frame, self._peeked = self._peeked, None
        return frame if frame is not None else self._read()

    def peek(self) -> CameraFrame | None:
        """The frame the next `read` returns, without consuming it (what a dataset's metadata is made from)."""
        if self._peeked is None:
            self._peeked = self._read()
        return self._peeked

    def __iter__(self) -> Iterator[CameraFrame]:
        while (frame := self.read()) is not None:
            yield frame

    def close(self) -> None:
        """Release the device or file."""

    def __enter__(self) -> CameraSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def camera_metadata(source: CameraSource, spec: str, calibration: Any = None,
                    calibration_path: str | None = None) -> dict[str, Any]:
    """The dataset's ``camera`` attribute for a camera source: its kind and serial, the device's own description,
    the depth grid and its intrinsics, and the calibration that places it (``calibration``: a
    `calibration.Calibration`) — the fixed camera-to-base transform, or the flange-to-camera one for eye-in-hand.
    Without a calibration, the first frame's own extrinsics (a simulated camera) are recorded."""
    first = source.peek() or source.read()
    info = source.info
    serial = info.get("serial_number") or info.get("serial")
    kind = info.get("kind", "camera")
    name = f"{kind}:{serial}" if serial else (info.get("name") if kind == "mujoco" else None) or kind
    cam: dict[str, Any] = {"name": name, "source": {**info, "spec": spec}}
    if first is not None:
        cam.update(width=int(first.depth.shape[1]), height=int(first.depth.shape[0]),
                   intrinsics=np.asarray(first.intrinsics).tolist())
    if calibration is not None:
        cal = calibration
        if first is None:
            cam.update(width=cal.width, height=cal.height, intrinsics=np.asarray(cal.intrinsics).tolist())
        cam["calibration"] = {"path": str(calibration_path), "setup": cal.setup, "date": cal.date,
                              "residuals": cal.residuals, "n_poses": cal.n_poses}
        if cal.setup == "eye_to_hand":
            cam["extrinsics"] = cal.camera_to_base().tolist()
        else:
            cam["T_flange_camera"] = cal.T.tolist()
    elif first is not None and first.extrinsics is not None:
        cam["extrinsics"] = np.asarray(first.extrinsics).tolist()
    return cam


def cameras_metadata(sources: list[CameraSource], specs: list[str], names: list[str],
                     calibrations: list[Any] | None = None, calibration_paths: list[str | None] | None = None
                     ) -> list[dict[str, Any]]:
    """The dataset's ``cameras`` attribute for cameras fused into one cloud, in their fusing order: each one's
    `camera_metadata` under its name in the dataset, with its ``device`` and the array its depth is stored in (the
    first camera's is ``depth``, the others' ``depth_<name>``)."""
    n = len(sources)
    cals, paths = calibrations or [None] * n, calibration_paths or [None] * n
    out = []
    for i, (cam, spec, name, cal, path) in enumerate(zip(sources, specs, names, cals, paths, strict=True)):
        meta = camera_metadata(cam, spec, cal, path)
        meta["device"], meta["name"] = meta.get("name"), name
        meta["depth_key"] = "depth" if i == 0 else f"depth_{name}"
        out.append(meta)
    return out


def frame_points(frame: CameraFrame, extrinsics: np.ndarray, use_rgb: bool = False
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """Exact back-projection of the frame's valid depth pixels into the base frame (with their colours)."""
    points, valid = backproject(frame.depth, frame.intrinsics, extrinsics, rays=frame.rays)
    colors = None if frame.color is None or not use_rgb else frame.color.reshape(-1, 3)[valid]
    return points[valid], colors


def frame_cloud(frame: CameraFrame, processor: PointCloudProcessor, extrinsics: np.ndarray | None = None
                ) -> np.ndarray:
    """The processed cloud of ``frame``: `frame_points` with ``extrinsics`` (else the frame's own), then the
    processor's crop, filters and FPS. With a crop box, pixels that cannot land in it are dropped first (a
    float32 test against the box, 1 mm wide of it, on rays rotated once per camera pose), so only the survivors
    are back-projected exactly — the same cloud, without transforming every pixel of a 640×480 frame."""
    return fused_cloud([frame], processor, [extrinsics])


def fused_cloud(frames: list[CameraFrame], processor: PointCloudProcessor,
                extrinsics: list[np.ndarray | None] | None = None) -> np.ndarray:
    """One processed cloud from several cameras' frames: each frame's points placed in the base frame by its own
    extrinsics (else the frame's own) and cut to the crop box as in `frame_cloud`, then all of them together
    through the processor once (crop, voxel grid, outlier filter, FPS) — the cloud a single camera seeing all of
    it would give, so a dataset's ``point_cloud`` means the same thing with one camera or three."""
    extrinsics = list(extrinsics) if extrinsics is not None else [None] * len(frames)
    if not frames or len(extrinsics) != len(frames):
        raise CameraSourceError(f"{len(frames)} frame(s) but {len(extrinsics)} camera pose(s): one pose per frame")
    parts = [_cropped_points(f, processor, T if T is not None else f.extrinsics) for f, T in zip(frames, extrinsics)]
    return processor(*merge_points(parts))


def merge_points(parts: list[tuple[np.ndarray, np.ndarray | None]]) -> tuple[np.ndarray, np.ndarray | None]:
    """Several cameras' (points, colours) as one set, in camera order; colours only if every camera has them."""
    if len(parts) == 1:
        return parts[0]
    colors = None if any(c is None for _, c in parts) else np.concatenate([c for _, c in parts])
    return np.concatenate([p for p, _ in parts]), colors


def _cropped_points(frame: CameraFrame, processor: PointCloudProcessor, T: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    if T is None:
        raise CameraSourceError("this frame has no camera-to-base transform: pass a calibration (dp3-calibrate) or "
                                "extrinsics")
    crop = processor.config.crop
    if crop is None:
        return frame_points(frame, T, processor.config.use_rgb)
    h, w = frame.depth.shape
    ray = frame.rays if frame.rays is not None else _pinhole_rays(np.asarray(frame.intrinsics, float), w, h)
    A = _world_rays(ray, np.asarray(T, float))
    z = frame.depth.reshape(-1).astype(np.float32, copy=False)
    lo, hi = np.asarray(crop.low, np.float32) - 1e-3, np.asarray(crop.high, np.float32) + 1e-3
    t = np.asarray(T, np.float32)[:3, 3]
    keep = z > 0
    for k in range(3):
        c = A[k] * z + t[k]
        keep &= (c >= lo[k]) & (c <= hi[k])
    idx = np.flatnonzero(keep)
    cam = ray.reshape(-1, 3)[idx] * z[idx, None].astype(np.float64)
    points = rigid_transform(cam, np.asarray(T, np.float64)).astype(np.float32)
    colors = None if frame.color is None or not processor.config.use_rgb else frame.color.reshape(-1, 3)[idx]
    return points, colors


@functools.lru_cache(maxsize=4)
def _pinhole_rays_cached(K: bytes, w: int, h: int) -> np.ndarray:
    k = np.frombuffer(K).reshape(3, 3)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1)


def _pinhole_rays(K: np.ndarray, w: int, h: int) -> np.ndarray:
    return _pinhole_rays_cached(np.ascontiguousarray(K, np.float64).tobytes(), w, h)


_WORLD_RAYS: dict[tuple[int, bytes], tuple[np.ndarray, np.ndarray]] = {}


def _world_rays(ray: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(3, H·W) float32: each pixel's ray direction rotated into the base frame (cached per rays and rotation)."""
    key = (id(ray), T[:3, :3].tobytes())
    hit = _WORLD_RAYS.get(key)
    if hit is None or hit[0] is not ray:
        r = ray.reshape(-1, 3)
        if len(_WORLD_RAYS) > 8:
            _WORLD_RAYS.clear()
        hit = (ray, np.ascontiguousarray((r @ T[:3, :3].T).T, np.float32))
        _WORLD_RAYS[key] = hit
    return hit[1]
