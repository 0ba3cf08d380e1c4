"""Point-cloud processing shared by simulated and real cameras: back-projection, crop box, optional voxel/outlier
filtering, FPS. It lives in ``dataset`` so that stores can regenerate clouds from depth without the simulator.

The order is: world-frame crop → (optional) voxel downsampling → (optional) statistical outlier removal → farthest
point sampling to exactly N points, zero-padded when fewer survive (as DP3 does). Output is float32 (N, 3), or
(N, 6) with RGB in 0–255 appended, DP3's colour convention.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from dp3_toolkit.dataset.errors import InvalidCropError, InvalidPointCountError


@dataclass(frozen=True)
class CropBox:
    """An axis-aligned world-frame box; points outside it are dropped."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo = np.asarray(self.low, dtype=float)
        hi = np.asarray(self.high, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise InvalidCropError(f"crop box corners must have 3 values each, got low={self.low} high={self.high}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise InvalidCropError(f"crop box corners must be finite, got low={self.low} high={self.high}")
        if not (lo < hi).all():
            bad = ", ".join("xyz"[i] for i in np.flatnonzero(lo >= hi))
            raise InvalidCropError(
                f"impossible crop box: low must be below high on every axis, but not on {bad} "
                f"(low={tuple(lo)}, high={tuple(hi)})"
            )
        object.__setattr__(self, "low", tuple(float(v) for v in lo))
        object.__setattr__(self, "high", tuple(float(v) for v in hi))

    def mask(self, points: np.ndarray) -> np.ndarray:
        p = points[:, :3]
        return np.all((p >= np.asarray(self.low, p.dtype)) & (p <= np.asarray(self.high, p.dtype)), axis=1)

    def as_list(self) -> list[list[float]]:
        return [list(self.low), list(self.high)]


@dataclass(frozen=True)
class PointCloudConfig:
    """How raw back-projected points become the policy's cloud.

    ``fps`` is ``"kdline"`` (fpsample's bucket QuickFPS, fast, within 1% of exact coverage) or ``"exact"``.
    ``voxel_size`` (m) and ``outlier_neighbors``/``outlier_std`` enable open3d filters for dense, noisy real clouds.
    """

    num_points: int = 1024
    crop: CropBox | None = None
    use_rgb: bool = False
    fps: str = "kdline"
    voxel_size: float | None = None
    outlier_neighbors: int = 0
    outlier_std: float = 2.0

    def __post_init__(self) -> None:
        n = self.num_points
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n <= 0:
            raise InvalidPointCountError(f"num_points must be a positive integer (e.g. 512 or 1024), got {n!r}")
        if self.fps not in ("kdline", "exact"):
            raise ValueError(f"fps must be 'kdline' or 'exact', got {self.fps!r}")
        if self.voxel_size is not None and not (self.voxel_size > 0):
            raise ValueError(f"voxel_size must be positive metres, got {self.voxel_size!r}")
        if self.outlier_neighbors < 0 or not (self.outlier_std > 0):
            raise ValueError("outlier_neighbors must be >= 0 and outlier_std > 0")

    @property
    def channels(self) -> int:
        return 6 if self.use_rgb else 3

    def to_record(self) -> dict[str, Any]:
        """The settings as the dataset attribute ``point_cloud_processing`` (JSON), so that whatever processes a raw
        cloud later (deployment, evaluation, reprocessing) can repeat exactly what the recording did."""
        return {"frame": "world", "crop_box": self.crop.as_list() if self.crop else None, "voxel_size": self.voxel_size,
                "outlier_neighbors": int(self.outlier_neighbors), "outlier_std": float(self.outlier_std),
                "fps": self.fps, "num_points": int(self.num_points), "use_rgb": bool(self.use_rgb),
                "padding": "zeros"}

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> PointCloudConfig:
        """The inverse of `to_record`; refuses a record this version cannot reproduce."""
        if record.get("padding", "zeros") != "zeros" or record.get("frame", "world") != "world":
            raise ValueError(f"point_cloud_processing {dict(record)} uses a padding or frame this version of "
                             f"dp3-toolkit does not implement (zero padding in the world frame)")
        crop = record.get("crop_box")
        return cls(num_points=int(record["num_points"]),
                   crop=CropBox(tuple(crop[0]), tuple(crop[1])) if crop else None,
                   use_rgb=bool(record.get("use_rgb", False)), fps=str(record.get("fps", "kdline")),
                   voxel_size=record.get("voxel_size"), outlier_neighbors=int(record.get("outlier_neighbors", 0)),
                   outlier_std=float(record.get("outlier_std", 2.0)))


#: The dataset attribute that records how the stored clouds were made from raw points (`PointCloudConfig.to_record`).
PROCESSING_KEY = "point_cloud_processing"


def processing_from_attrs(attrs: Mapping[str, Any]) -> PointCloudConfig | None:
    """How a dataset's clouds were processed, from its attributes; None when it does not say (official DP3 stores).

    Stores written by dp3-toolkit before the attribute existed could only crop and sample (no command exposed the
    voxel or outlier filters), so their crop box and point count describe the processing completely.
    """
    record = attrs.get(PROCESSING_KEY)
    if record:
        return PointCloudConfig.from_record(record)
    if attrs.get("source_format") == "dp3-toolkit" and attrs.get("num_points"):
        crop = attrs.get("crop_box")
        return PointCloudConfig(num_points=int(attrs["num_points"]),
                                crop=CropBox(tuple(crop[0]), tuple(crop[1])) if crop else None,
                                use_rgb=int(attrs.get("point_channels") or 3) >= 6)
    return None


def farthest_point_indices(points: np.ndarray, k: int, method: str = "kdline") -> np.ndarray:
    """Indices of ``k`` farthest-point samples of ``points`` (M, 3), starting from index 0 (deterministic)."""
    m = len(points)
    if k >= m:
        return np.arange(m)
    import fpsample

    pts = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    if method == "exact":
        return np.asarray(fpsample.fps_sampling(pts, k, start_idx=0), dtype=np.int64)
    h = max(1, min(7, int(math.log2(max(m, 2))) - 4))
    return np.asarray(fpsample.bucket_fps_kdline_sampling(pts, k, h=h, start_idx=0), dtype=np.int64)


class PointCloudProcessor:
    """Applies a `PointCloudConfig` to raw points. Stateless apart from the config; cheap to call per frame."""

    def __init__(self, config: PointCloudConfig) -> None:
        self.config = config

    def __call__(self, points: np.ndarray, colors: np.ndarray | None = None) -> np.ndarray:
        """Process (M, 3) world points (and optional (M, 3) uint8 colours) into (N, C) float32."""
        cfg = self.config
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        keep = np.isfinite(pts).all(axis=1)
        if cfg.crop is not None:
            keep &= cfg.crop.mask(pts)
        pts = pts[keep]
        cols = None
        if cfg.use_rgb:
            if colors is None:
                raise ValueError("use_rgb=True needs colours: render the camera with rgb=True")
            cols = np.asarray(colors).reshape(-1, 3)[keep].astype(np.float32)
        if cfg.voxel_size is not None or cfg.outlier_neighbors > 0:
            pts, cols = _open3d_filter(pts, cols, cfg)
        idx = farthest_point_indices(pts, cfg.num_points, cfg.fps)
        out = np.zeros((cfg.num_points, cfg.channels), dtype=np.float32)
        out[: len(idx), :3] = pts[idx]
        if cols is not None:
            out[: len(idx), 3:] = cols[idx]
        return out


def _open3d_filter(pts: np.ndarray, cols: np.ndarray | None, cfg: PointCloudConfig):
    if len(pts) == 0:
        return pts, cols
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    if cols is not None:
        pc.colors = o3d.utility.Vector3dVector(cols.astype(np.float64) / 255.0)
    if cfg.voxel_size is not None:
        pc = pc.voxel_down_sample(cfg.voxel_size)
    if cfg.outlier_neighbors > 0 and len(pc.points) > cfg.outlier_neighbors:
        pc, _ = pc.remove_statistical_outlier(nb_neighbors=cfg.outlier_neighbors, std_ratio=cfg.outlier_std)
    out = np.asarray(pc.points, dtype=np.float32)
    out_cols = (np.asarray(pc.colors, dtype=np.float32) * 255.0) if cols is not None else None
    return out, out_cols


def backproject(
    depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, rays: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project z-depth (H, W) with OpenCV ``intrinsics`` and camera-to-world ``extrinsics`` into world points.

    Returns (H*W, 3) float32 points and a boolean mask of the finite, positive depths (other points are garbage).
    Standalone so that datasets can regenerate clouds from stored depth and camera metadata.
    """
    h, w = depth.shape
    if rays is None:
        k = np.asarray(intrinsics, dtype=np.float64)
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1)
    z = depth.reshape(-1).astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    cam = rays.reshape(-1, 3) * z[:, None]
    return rigid_transform(cam, np.asarray(extrinsics, dtype=np.float64)).astype(np.float32), valid


def rigid_transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``points @ R.T + t`` for (N, 3) points and a 4×4 ``T``, computed column by column: a BLAS matrix product
    of N×3 by 3×3 gains nothing from threads and, on a machine whose cores are busy (training beside recording),
    its threads waiting for each other made it 10× slower."""
    R, t = T[:3, :3], T[:3, 3]
    x, y, z = points[:, 0:1], points[:, 1:2], points[:, 2:3]
    return x * R[:, 0] + y * R[:, 1] + z * R[:, 2] + t
