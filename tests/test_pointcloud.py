"""Crop box, farthest point sampling, zero padding and the open3d filters, at their edges."""

from __future__ import annotations

import numpy as np
import pytest

from dp3_toolkit.dataset.errors import InvalidCropError, InvalidPointCountError
from dp3_toolkit.dataset.pointcloud import CropBox, PointCloudConfig, PointCloudProcessor, farthest_point_indices

BOX = CropBox((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))


def _cloud(n, seed=0):
    return np.random.default_rng(seed).uniform(-0.5, 1.5, (n, 3)).astype(np.float32)


def test_crop_keeps_only_points_inside():
    pts = _cloud(5000)
    out = PointCloudProcessor(PointCloudConfig(num_points=256, crop=BOX))(pts)
    assert out.shape == (256, 3) and out.dtype == np.float32
    assert ((out >= 0) & (out <= 1)).all()


def test_everything_cropped_gives_all_zeros():
    pts = _cloud(1000) + 10.0
    out = PointCloudProcessor(PointCloudConfig(num_points=128, crop=BOX))(pts)
    assert out.shape == (128, 3) and not out.any()


def test_empty_input_gives_all_zeros():
    out = PointCloudProcessor(PointCloudConfig(num_points=64))(np.zeros((0, 3)))
    assert out.shape == (64, 3) and not out.any()


def test_fewer_points_than_n_are_kept_and_zero_padded():
    pts = np.random.default_rng(1).uniform(0.1, 0.9, (100, 3)).astype(np.float32)
    out = PointCloudProcessor(PointCloudConfig(num_points=1024, crop=BOX))(pts)
    assert out.shape == (1024, 3)
    np.testing.assert_array_equal(out[:100], pts)
    assert not out[100:].any()


def test_n_equal_to_input_keeps_every_point():
    pts = np.random.default_rng(2).uniform(0.1, 0.9, (512, 3)).astype(np.float32)
    out = PointCloudProcessor(PointCloudConfig(num_points=512))(pts)
    assert sorted(map(tuple, out)) == sorted(map(tuple, pts))


@pytest.mark.parametrize("method", ["kdline", "exact"])
def test_fps_is_deterministic_distinct_and_covers(method):
    pts = np.random.default_rng(3).uniform(0, 1, (4000, 3)).astype(np.float32)
    a = farthest_point_indices(pts, 512, method)
    b = farthest_point_indices(pts, 512, method)
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a)) == 512
    # Coverage: the farthest input point from the sample set; random sampling does far worse (~0.2).
    sel = pts[a]
    d = np.min(np.linalg.norm(pts[:, None, :] - sel[None, :, :], axis=2), axis=1)
    assert d.max() < 0.14


def test_nan_points_are_dropped():
    pts = np.random.default_rng(4).uniform(0.1, 0.9, (300, 3)).astype(np.float32)
    pts[::3] = np.nan
    out = PointCloudProcessor(PointCloudConfig(num_points=512))(pts)
    assert np.isfinite(out).all()
    assert (np.abs(out).sum(axis=1) > 0).sum() == 200


def test_rgb_channels_follow_their_points():
    pts = np.random.default_rng(5).uniform(0.1, 0.9, (2000, 3)).astype(np.float32)
    colors = (pts * 255).astype(np.uint8)
    out = PointCloudProcessor(PointCloudConfig(num_points=256, use_rgb=True))(pts, colors)
    assert out.shape == (256, 6)
    np.testing.assert_allclose(out[:, 3:], np.floor(out[:, :3] * 255), atol=1.0)


def test_voxel_and_outlier_filters_for_dense_noisy_clouds():
    rng = np.random.default_rng(6)
    plane = np.c_[rng.uniform(0, 1, (20000, 2)), rng.normal(0.5, 0.001, 20000)].astype(np.float32)
    outliers = np.array([[0.5, 0.5, 0.95], [0.2, 0.8, 0.05]], dtype=np.float32)
    pts = np.vstack([plane, outliers])
    out = PointCloudProcessor(
        PointCloudConfig(num_points=2048, crop=BOX, voxel_size=0.02, outlier_neighbors=16, outlier_std=2.0)
    )(pts)
    kept = out[np.abs(out).sum(axis=1) > 0]
    assert 1500 < len(kept) < 2048 + 1  # the 2 cm voxel grid leaves ~2500 cells, FPS then takes 2048 or fewer
    assert np.abs(kept[:, 2] - 0.5).max() < 0.05  # both outliers removed


@pytest.mark.parametrize("n", [0, -1, 1.5, True])
def test_bad_point_counts_are_refused(n):
    with pytest.raises(InvalidPointCountError, match="positive integer"):
        PointCloudConfig(num_points=n)


@pytest.mark.parametrize(
    ("low", "high", "msg"),
    [
        ((0, 0, 0), (1, 1, 0), "not on z"),
        ((1, 0, 0), (0, 1, 1), "not on x"),
        ((0, 0), (1, 1), "3 values"),
        ((0, 0, float("nan")), (1, 1, 1), "finite"),
    ],
)
def test_impossible_crop_boxes_are_refused(low, high, msg):
    with pytest.raises(InvalidCropError, match=msg):
        CropBox(low, high)
