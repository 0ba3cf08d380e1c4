"""The synthetic calibration views: exact board geometry through the real detector, and robot poses off by exactly
the stated error."""

from __future__ import annotations

import numpy as np
import pytest
from dp3_toolkit.collect.errors import CalibrationError
from dp3_toolkit.collect.hardware.calibration import pose_error
from dp3_toolkit.collect.sim.board_views import ViewNoise, board_views


@pytest.mark.parametrize("setup", ["eye_to_hand", "eye_in_hand"])
def test_views_show_the_board_where_the_truth_puts_it(setup):
    vs = board_views(setup, 6, seed=3, noise=ViewNoise(robot_mm=0.5, robot_deg=0.02), keep_images=True)
    assert len(vs.views) == len(vs.T_base_flange) == len(vs.images) == 6
    assert vs.images[0].shape == (720, 1280) and vs.images[0].dtype == np.uint8
    X, Y = vs.T_true, vs.T_fixed_board_true
    for A, A_rep, v in zip(vs.T_base_flange_true, vs.T_base_flange, vs.views):
        # the board's pose in the camera by the chain, against what the detector found in the rendered image
        truth = np.linalg.inv(X) @ (A @ Y if setup == "eye_to_hand" else np.linalg.inv(A) @ Y)
        mm, deg = pose_error(v.T_camera_board, truth)
        assert mm < 3.0 and deg < 0.6, (mm, deg)
        assert 0.02 < v.reprojection_px < 0.6  # blur and noise: not exact, not broken
        assert len(v.ids) == (vs.board.squares[0] - 1) * (vs.board.squares[1] - 1)
        # the reported robot pose is off by the stated error, in the flange frame
        d = np.linalg.inv(A) @ A_rep
        assert np.linalg.norm(d[:3, 3]) == pytest.approx(0.5e-3, rel=1e-6)
        assert pose_error(d, np.eye(4))[1] == pytest.approx(0.02, rel=1e-3)


def test_views_are_seeded_and_the_setup_is_checked():
    a, b = board_views("eye_in_hand", 2, seed=5), board_views("eye_in_hand", 2, seed=5)
    np.testing.assert_array_equal(a.views[1].image_points, b.views[1].image_points)
    np.testing.assert_array_equal(a.T_base_flange[1], b.T_base_flange[1])
    assert not np.allclose(board_views("eye_in_hand", 1, seed=6).T_true, a.T_true)
    with pytest.raises(CalibrationError, match="unknown set-up"):
        board_views("eye_on_table", 2)
