"""Camera-to-robot calibration with a ChArUco board: the board, its pose in one image, the hand–eye solve, the file.

Frames and names (every transform is a 4×4 ``T_a_b`` that maps points in frame b to frame a):
- ``base``: the robot base frame (the world of the simulated workcell);
- ``flange``: the frame whose pose the robot reports (``T_base_flange``, the TCP pose here) — whatever is mounted
  on the arm (the board, or the camera) must be rigid to it;
- ``camera``: the OpenCV camera frame (x right, y down, z forward), as in ``DepthCamera.extrinsics``;
- ``board``: the ChArUco board's frame (origin at its outer corner, x along the squares, z out of the print).

Two set-ups: **eye-to-hand** (the camera is fixed, the board is on the flange) solves ``T_base_camera``;
**eye-in-hand** (the camera is on the flange, the board lies fixed in the workspace) solves ``T_flange_camera``,
and the camera's pose at any moment is ``T_base_flange · T_flange_camera``. Both go through OpenCV
(``cv2.aruco.CharucoDetector``, ``cv2.solvePnP``, ``cv2.calibrateHandEye`` with Park–Martin), and both report two
residuals: the board's reprojection error in each view (pixels) and the hand–eye residual — how far each view's
board pose, carried through the solved chain, lies from the pose the views agree on (mm, degrees).
"""

from __future__ import annotations

import datetime
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import scipy.optimize
from dp3_toolkit.collect.errors import CalibrationError

Setup = Literal["eye_to_hand", "eye_in_hand"]
SETUPS: tuple[str, ...] = ("eye_to_hand", "eye_in_hand")
#: The fewest views `solve_hand_eye` accepts: the solve needs 3, a calibration one can trust needs more.
MIN_POSES = 10
#: The motion must rotate the flange by at least this much between some two views, about two different axes.
MIN_ROTATION_DEG = 15.0
#: A view needs this many board corners to give a pose.
MIN_CORNERS = 6
FILE_VERSION = 1


@dataclass(frozen=True)
class CharucoBoard:
    """A ChArUco board: ``squares`` (along x, along y), square and marker side in metres, ArUco dictionary name."""

    squares: tuple[int, int] = (7, 5)
    square: float = 0.04
    marker: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        sx, sy = (int(v) for v in self.squares)
        object.__setattr__(self, "squares", (sx, sy))
        if sx < 3 or sy < 3:
            raise CalibrationError(f"a ChArUco board needs at least 3×3 squares, got {sx}×{sy}")
        if not 0 < self.marker < self.square:
            raise CalibrationError(f"the marker side ({self.marker} m) must be positive and smaller than the square "
                                   f"side ({self.square} m)")
        if not hasattr(cv2.aruco, self.dictionary):
            raise CalibrationError(f"unknown ArUco dictionary {self.dictionary!r}; use one of OpenCV's names, e.g. "
                                   f"DICT_4X4_50, DICT_5X5_100, DICT_6X6_250")
        n_markers = (sx * sy) // 2
        size = int(self.dictionary.split("_")[-1])
        if n_markers > size:
            raise CalibrationError(f"a {sx}×{sy} board has {n_markers} markers; {self.dictionary} has only {size}")

    @property
    def size(self) -> tuple[float, float]:
        """The printed board's width and height in metres (without margin)."""
        return self.squares[0] * self.square, self.squares[1] * self.square

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square, self.marker, d)

    def image(self, px_per_square: int = 200, margin: int = 0) -> np.ndarray:
        """The board as a uint8 grayscale image, ``px_per_square`` pixels per square, ``margin`` white pixels."""
        w, h = (n * px_per_square + 2 * margin for n in self.squares)
        return self.cv_board().generateImage((w, h), marginSize=margin)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["squares"] = list(self.squares)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CharucoBoard:
        return cls(tuple(d["squares"]), float(d["square"]), float(d["marker"]), str(d["dictionary"]))


@dataclass
class BoardView:
    """The board as one image saw it: detected corners and the board's pose in the camera (``T_camera_board``)."""

    ids: np.ndarray  # (N,) corner ids
    image_points: np.ndarray  # (N, 2) pixels
    object_points: np.ndarray  # (N, 3) board frame, metres
    T_camera_board: np.ndarray  # (4, 4)
    reprojection_px: float  # RMS over the corners


def detect_board(board: CharucoBoard, image: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None
                 ) -> BoardView | None:
    """The board's pose in ``image`` (RGB or grayscale), or None when fewer than `MIN_CORNERS` corners are seen."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    cb = board.cv_board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(gray)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    ids = ids.reshape(-1)
    obj = cb.getChessboardCorners()[ids].astype(np.float64)
    img = corners.reshape(-1, 2).astype(np.float64)
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return BoardView(ids, img, obj, _transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3)), rms)


def motion_check(T_base_flange: list[np.ndarray], min_poses: int = MIN_POSES) -> list[str]:
    """What the views still lack, as instructions for the operator; an empty list when they suffice."""
    todo = []
    if len(T_base_flange) < min_poses:
        todo.append(f"{min_poses - len(T_base_flange)} more pose(s) with the board in view "
                    f"({len(T_base_flange)} of {min_poses})")
    if len(T_base_flange) < 2:
        return todo
    rots = [np.asarray(t)[:3, :3] for t in T_base_flange]
    best, axes = 0.0, []
    for i in range(len(rots)):
        for j in range(i + 1, len(rots)):
            rv = cv2.Rodrigues(rots[i].T @ rots[j])[0].reshape(3)
            angle = math.degrees(float(np.linalg.norm(rv)))
            best = max(best, angle)
            if angle > 5.0:
                axes.append(rv / np.linalg.norm(rv))
    if best < MIN_ROTATION_DEG:
        todo.append(f"rotate the flange: the largest rotation between two poses is {best:.1f}°; tilt it by at least "
                    f"{MIN_ROTATION_DEG:.0f}° about two different axes (a pure translation cannot be calibrated)")
    elif axes:
        s = np.linalg.svd(np.asarray(axes), compute_uv=False)
        if len(s) < 2 or s[1] < 0.3 * s[0]:
            todo.append("rotate about a second axis: every rotation so far turns about nearly the same axis")
    return todo


@dataclass
class HandEyeResult:
    """The solved transform and the residuals. ``T`` is ``T_base_camera`` (eye-to-hand) or ``T_flange_camera``."""

    setup: str
    T: np.ndarray
    T_fixed_board: np.ndarray  # the board in the flange (eye-to-hand) or in the base (eye-in-hand)
    reprojection_px: float  # RMS of the views' own board fits
    hand_eye_px: float  # RMS of the corners reprojected through the solved chain
    hand_eye_mm: float  # RMS translation residual of the board pose
    hand_eye_deg: float  # RMS rotation residual of the board pose
    n_poses: int


def solve_hand_eye(setup: str, T_base_flange: list[np.ndarray], views: list[BoardView], K: np.ndarray,
                   dist: np.ndarray | None = None, min_poses: int = MIN_POSES) -> HandEyeResult:
    """Solve the hand–eye transform from paired robot poses and board views (one pair per pose)."""
    if setup not in SETUPS:
        raise CalibrationError(f"unknown set-up {setup!r}; use one of {', '.join(SETUPS)}")
    if len(T_base_flange) != len(views):
        raise CalibrationError(f"{len(T_base_flange)} robot poses but {len(views)} board views; they must pair up")
    todo = motion_check(T_base_flange, min_poses)
    if todo:
        raise CalibrationError("not enough to calibrate: " + "; ".join(todo))
    A = [np.asarray(t, float) for t in T_base_flange]
    B = [v.T_camera_board for v in views]
    # OpenCV solves X = T_gripper_camera from gripper→base poses; eye-to-hand passes base→gripper instead and
    # gets T_base_camera.
    G = A if setup == "eye_in_hand" else [np.linalg.inv(a) for a in A]
    R, t = cv2.calibrateHandEye([g[:3, :3] for g in G], [g[:3, 3] for g in G], [b[:3, :3] for b in B],
                                [b[:3, 3] for b in B], method=cv2.CALIB_HAND_EYE_PARK)
    X = _transform(R, t.reshape(3))
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    # The board pose each view implies in the frame it is fixed in; they should all agree.
    Y = _mean_transform([_fixed_board(setup, a, X, b) for a, b in zip(A, B)])
    X, Y = _refine(setup, A, views, X, Y, K, dist)
    Ys = [_fixed_board(setup, a, X, b) for a, b in zip(A, B)]
    dt = [np.linalg.norm(y[:3, 3] - Y[:3, 3]) for y in Ys]
    dr = [_angle_deg(y[:3, :3] @ Y[:3, :3].T) for y in Ys]
    sq = np.square(_chain_residuals(setup, A, views, X, Y, K, dist))
    return HandEyeResult(
        setup=setup, T=X, T_fixed_board=Y,
        reprojection_px=float(np.sqrt(np.mean([v.reprojection_px ** 2 for v in views]))),
        hand_eye_px=float(np.sqrt(2.0 * np.mean(sq))),
        hand_eye_mm=1e3 * float(np.sqrt(np.mean(np.square(dt)))),
        hand_eye_deg=float(np.sqrt(np.mean(np.square(dr)))),
        n_poses=len(views),
    )


@dataclass
class Calibration:
    """A calibration file's content: where the camera is, how it projects, with which board and how well."""

    setup: str
    T: np.ndarray  # T_base_camera (eye-to-hand) or T_flange_camera (eye-in-hand)
    intrinsics: np.ndarray  # 3×3 K
    distortion: np.ndarray  # OpenCV coefficients
    width: int
    height: int
    board: CharucoBoard
    residuals: dict[str, float]
    n_poses: int
    date: str = field(default_factory=lambda: datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"))
    camera: dict[str, Any] = field(default_factory=dict)  # the source's description (serial, model, ...)

    @classmethod
    def from_result(cls, result: HandEyeResult, K: np.ndarray, dist: np.ndarray | None, width: int, height: int,
                    board: CharucoBoard, camera: dict[str, Any] | None = None) -> Calibration:
        return cls(result.setup, result.T, np.asarray(K, float), np.zeros(5) if dist is None else np.asarray(dist),
                   int(width), int(height), board,
                   {"reprojection_px": result.reprojection_px, "hand_eye_px": result.hand_eye_px,
                    "hand_eye_mm": result.hand_eye_mm, "hand_eye_deg": result.hand_eye_deg},
                   result.n_poses, camera=dict(camera or {}))

    def camera_to_base(self, T_base_flange: np.ndarray | None = None) -> np.ndarray:
        """The camera's pose in the base frame (``T_base_camera``); eye-in-hand needs the current flange pose."""
        if self.setup == "eye_to_hand":
            return self.T.copy()
        if T_base_flange is None:
            raise CalibrationError("an eye-in-hand calibration gives the camera pose only with the flange pose")
        return np.asarray(T_base_flange, float) @ self.T

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        key = "T_base_camera" if self.setup == "eye_to_hand" else "T_flange_camera"
        doc = {
            "version": FILE_VERSION, "setup": self.setup, key: self.T.tolist(),
            "intrinsics": {"K": self.intrinsics.tolist(), "distortion": self.distortion.tolist(),
                           "width": self.width, "height": self.height},
            "board": self.board.to_dict(), "residuals": self.residuals, "n_poses": self.n_poses,
            "date": self.date, "camera": self.camera,
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError:
            raise CalibrationError(f"calibration file {path} does not exist; make one with dp3-calibrate") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"calibration file {path} cannot be read as JSON: {exc}") from None
        try:
            if doc.get("version") != FILE_VERSION:
                raise CalibrationError(f"calibration file {path} has version {doc.get('version')!r}; this "
                                       f"dp3-toolkit reads version {FILE_VERSION}")
            setup = doc["setup"]
            if setup not in SETUPS:
                raise CalibrationError(f"calibration file {path}: unknown setup {setup!r}")
            T = np.asarray(doc["T_base_camera" if setup == "eye_to_hand" else "T_flange_camera"], float)
            intr = doc["intrinsics"]
            cal = cls(setup, T, np.asarray(intr["K"], float), np.asarray(intr["distortion"], float),
                      int(intr["width"]), int(intr["height"]), CharucoBoard.from_dict(doc["board"]),
                      {k: float(v) for k, v in doc["residuals"].items()}, int(doc["n_poses"]), str(doc["date"]),
                      dict(doc.get("camera", {})))
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"calibration file {path} lacks or garbles field {exc}; re-run dp3-calibrate"
                                   ) from None
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]) or not _is_rotation(T[:3, :3]):
            raise CalibrationError(f"calibration file {path}: the transform is not a rigid 4×4 transform")
        if cal.intrinsics.shape != (3, 3):
            raise CalibrationError(f"calibration file {path}: intrinsics K must be 3×3")
        return cal


def _fixed_board(setup: str, A: np.ndarray, X: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The board's pose in the frame it is fixed in, as one view implies it: in the flange (eye-to-hand,
    ``A⁻¹·X·B``) or in the base (eye-in-hand, ``A·X·B``)."""
    return np.linalg.inv(A) @ X @ B if setup == "eye_to_hand" else A @ X @ B


def _camera_board(setup: str, A: np.ndarray, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """The board's pose in the camera that the chain predicts for robot pose ``A`` (the inverse of _fixed_board)."""
    return np.linalg.inv(X) @ (A @ Y if setup == "eye_to_hand" else np.linalg.inv(A) @ Y)


def _chain_residuals(setup: str, A: list[np.ndarray], views: list[BoardView], X: np.ndarray, Y: np.ndarray,
                     K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixel residuals (x and y of every corner of every view) of the corners projected through the chain."""
    out = []
    for a, v in zip(A, views):
        T = _camera_board(setup, a, X, Y)
        proj, _ = cv2.projectPoints(v.object_points, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)
        out.append((proj.reshape(-1, 2) - v.image_points).reshape(-1))
    return np.concatenate(out)


def _refine(setup: str, A: list[np.ndarray], views: list[BoardView], X: np.ndarray, Y: np.ndarray, K: np.ndarray,
            dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Refine the closed-form solution: X and the fixed board pose Y together, by Levenberg–Marquardt on the
    corners' reprojection error through the chain (the closed form weighs every view's pose equally, however
    far or oblique the board was)."""

    def perturb(T: np.ndarray, d: np.ndarray) -> np.ndarray:
        return _transform(cv2.Rodrigues(d[:3])[0] @ T[:3, :3], T[:3, 3] + d[3:])

    def f(p: np.ndarray) -> np.ndarray:
        return _chain_residuals(setup, A, views, perturb(X, p[:6]), perturb(Y, p[6:]), K, dist)

    sol = scipy.optimize.least_squares(f, np.zeros(12), method="lm", x_scale=np.full(12, 1e-3))
    return perturb(X, sol.x[:6]), perturb(Y, sol.x[6:])


def pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Translation (mm) and rotation (degrees) between two transforms."""
    return 1e3 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])), _angle_deg(T[:3, :3] @ T_true[:3, :3].T)


def _transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0)


def _mean_transform(Ts: list[np.ndarray]) -> np.ndarray:
    """The chordal mean: mean translation, and the rotation nearest the mean rotation matrix."""
    U, _, Vt = np.linalg.svd(np.mean([t[:3, :3] for t in Ts], axis=0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return _transform(R, np.mean([t[:3, 3] for t in Ts], axis=0))
