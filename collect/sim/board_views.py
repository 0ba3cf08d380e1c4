"""Synthetic ChArUco calibration views with known truth and a real arm's imperfections.

`board_views` places a camera and a board (eye-to-hand: the board on the flange, the camera fixed; eye-in-hand: the
camera on the flange, the board on the table), draws random views of the board, and renders each one by warping
the printable board image with the view's homography into a ``width × height`` image, then blurs it and adds pixel
noise; the corners come from the same detector a real image goes through (`detect_board`). The robot poses handed
to the solver carry an error of their own (``robot_mm`` and ``robot_deg`` per view, in random directions), as a
real arm's reported flange pose does. No MuJoCo: the views are exact projections of the board plane, so the only
errors are the ones stated here, and a set of 15 views takes well under a second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from dp3_toolkit.collect.errors import CalibrationError
from dp3_toolkit.collect.hardware.calibration import SETUPS, BoardView, CharucoBoard, detect_board
from dp3_toolkit.collect.rotations import rotvec_to_matrix
from dp3_toolkit.collect.sim.calibration_rig import HAND_BOARD, TABLE_BOARD

#: Half a turn about x: the board's print faces the flange's (or the base's) −z.
FLIP = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class ViewNoise:
    """What makes the views imperfect: image noise (grey levels, 0–255), blur (pixels), the robot pose's error."""

    pixel_sigma: float = 3.0
    blur_sigma: float = 0.8
    robot_mm: float = 0.5
    robot_deg: float = 0.02


@dataclass
class ViewSet:
    """Views of one random set-up: the solver's inputs (``T_base_flange`` as reported, ``views``, ``K``) and the
    truth (``T_true``: ``T_base_camera`` eye-to-hand or ``T_flange_camera`` eye-in-hand)."""

    setup: str
    board: CharucoBoard
    K: np.ndarray
    width: int
    height: int
    T_base_flange: list[np.ndarray]
    views: list[BoardView]
    T_true: np.ndarray
    T_fixed_board_true: np.ndarray  # the board in the flange (eye-to-hand) or in the base (eye-in-hand)
    T_base_flange_true: list[np.ndarray]
    images: list[np.ndarray]


def board_views(setup: str, n_views: int = 15, seed: int = 0, noise: ViewNoise | None = None, width: int = 1280,
                height: int = 720, keep_images: bool = False, max_tries: int = 20) -> ViewSet:
    """``n_views`` detected views of a random set-up (seeded), each with the board fully inside the image."""
    if setup not in SETUPS:
        raise CalibrationError(f"unknown set-up {setup!r}; use one of {', '.join(SETUPS)}")
    noise = noise or ViewNoise()
    rng = np.random.default_rng(seed)
    board = HAND_BOARD if setup == "eye_to_hand" else TABLE_BOARD
    f = 0.71 * width  # a RealSense D435's colour camera: ~70° horizontal field of view
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    bw, bh = board.size
    centre = _pose(np.eye(3), [bw / 2, bh / 2, 0.0])  # the board's centre in its own frame
    if setup == "eye_to_hand":
        # the camera 0.9–1.1 m in front of the robot, looking down at the workspace; the board 5 cm out of the
        # flange along the tool axis, turned by a random amount about it
        eye = np.array([1.0 + rng.uniform(0.0, 0.1), rng.uniform(-0.1, 0.1), 0.55 + rng.uniform(0.0, 0.1)])
        X = _look_at(eye, np.array([0.45, 0.0, 0.2]) + rng.uniform(-0.03, 0.03, 3))
        Y = _pose(rotvec_to_matrix(np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)])) @ FLIP,
                  rng.uniform(-0.01, 0.01, 3) + [0.0, 0.0, 0.05]) @ np.linalg.inv(centre)
        distance = (0.5, 0.8)
    else:
        # the camera 6 cm off the flange, looking along the tool axis with a small random tilt; the board on the table
        X = _pose(rotvec_to_matrix(rng.normal(0.0, 0.05, 3)) @ rotvec_to_matrix(np.array([0.0, 0.0, rng.uniform(
            -math.pi, math.pi)])), rng.uniform(-0.01, 0.01, 3) + [0.06, 0.0, 0.02])
        Y = _pose(rotvec_to_matrix(np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)])) @ FLIP,
                  [0.5 + rng.uniform(-0.05, 0.05), rng.uniform(-0.1, 0.1), 0.0]) @ np.linalg.inv(centre)
        distance = (0.3, 0.55)
    source, to_board = _board_texture(board)
    poses, true_poses, views, images = [], [], [], []
    tries = 0
    while len(views) < n_views:
        tries += 1
        if tries > max_tries * n_views:
            raise CalibrationError(f"only {len(views)} of {n_views} synthetic views showed the board")
        # the board's pose in the camera: its centre on a random ray inside the middle of the image, at a random
        # distance, facing the camera (the detector sees the print with the board's z along the camera's), tilted
        # up to 35° and turned up to ±40° in its plane
        ray = np.linalg.solve(K, [rng.uniform(0.3, 0.7) * width, rng.uniform(0.3, 0.7) * height, 1.0])
        at = ray / ray[2] * rng.uniform(*distance)
        axis = rng.normal(size=2)
        tilt = rotvec_to_matrix(np.r_[axis / np.linalg.norm(axis) * math.radians(rng.uniform(5.0, 35.0)), 0.0])
        spin = rotvec_to_matrix(np.array([0.0, 0.0, math.radians(rng.uniform(-40.0, 40.0))]))
        T_cam_board = _pose(tilt @ spin, at) @ np.linalg.inv(centre)
        if setup == "eye_to_hand":
            A = X @ T_cam_board @ np.linalg.inv(Y)  # T_base_flange = T_base_camera · T_camera_board · T_board_flange
        else:
            A = Y @ np.linalg.inv(T_cam_board) @ np.linalg.inv(X)
        image = _render(source, to_board, K, T_cam_board, width, height, noise, rng)
        view = detect_board(board, image, K)
        if view is None or len(view.ids) < (board.squares[0] - 1) * (board.squares[1] - 1):
            continue
        true_poses.append(A)
        poses.append(A @ _pose(rotvec_to_matrix(_random_direction(rng) * math.radians(noise.robot_deg)),
                               _random_direction(rng) * noise.robot_mm * 1e-3))
        views.append(view)
        if keep_images:
            images.append(image)
    return ViewSet(setup, board, K, width, height, poses, views, X, Y, true_poses, images)


def _board_texture(board: CharucoBoard, px: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """The printable board with a white margin of half a square, and the map from its pixels to board metres."""
    margin = px // 2
    image = board.image(px_per_square=px, margin=margin)
    s = board.square / px
    # pixel centre (u, v) covers [u - 0.5, u + 0.5]; the board's origin is at the margin's inner edge
    to_board = np.array([[s, 0.0, (0.5 - margin) * s], [0.0, s, (0.5 - margin) * s], [0.0, 0.0, 1.0]])
    return image, to_board


def _render(source: np.ndarray, to_board: np.ndarray, K: np.ndarray, T_cam_board: np.ndarray, width: int,
            height: int, noise: ViewNoise, rng: np.random.Generator) -> np.ndarray:
    """The board seen from ``T_cam_board`` on a mid-grey background, blurred and noisy (uint8 grayscale)."""
    H = K @ T_cam_board[:3][:, [0, 1, 3]] @ to_board  # source pixel → image pixel (the board plane is z = 0)
    board = cv2.warpPerspective(source.astype(np.float32), H, (width, height), flags=cv2.INTER_LINEAR,
                                borderValue=-1e3)
    inside = board >= 0
    image = np.where(inside, board, 110.0 + 20.0 * rng.random((height, width))).astype(np.float32)
    if noise.blur_sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), noise.blur_sigma)
    image += rng.normal(0.0, noise.pixel_sigma, image.shape).astype(np.float32)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``T_base_camera`` of an OpenCV camera at ``eye`` looking at ``target``, image x roughly along base −y."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return _pose(np.column_stack([x, np.cross(z, x), z]), eye)


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t, float)
    return T
