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
(``cv2.aruco.CharucoDetector``, ``cv2.solvePnP``, ``cv2.calibrateHandEye``'s closed forms) and a joint
maximum-likelihood refinement in which each robot pose may move by the arm's stated error; the method is the one
whose leave-one-out solutions predict the left-out views best, and the same solutions give the result's
uncertainty (jackknife, mm and degrees). Both set-ups report two residuals: the board's reprojection error in each
view (pixels) and the hand–eye residual — how far each view's board pose, carried through the solved chain, lies
from the pose the views agree on (mm, degrees).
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


#: OpenCV's closed-form hand–eye solvers (``cv2.calibrateHandEye``), by the names `solve_hand_eye` takes.
CLOSED_FORMS: dict[str, int] = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
#: ``joint``: the closed form refined by the corners' reprojection error, the robot poses free to move within
#: their stated error (held exact when that error is 0); ``reprojection``: the refinement with the robot poses held
#: exact whatever the stated error; ``auto``: ``joint`` and the closed forms, the one whose leave-one-out solutions
#: predict the left-out views best. (``reprojection`` is not among auto's candidates: it fits the corners at the
#: cost of the camera's rotation, and left-out corners do not show that.)
METHODS: tuple[str, ...] = ("auto", "joint", "reprojection", *CLOSED_FORMS)
#: What a real arm's reported flange pose is typically off by (its repeatability and the model's error): the joint
#: solve lets each view's robot pose move by about this much. 0 and 0 trusts the robot exactly.
ROBOT_MM, ROBOT_DEG = 0.5, 0.02


@dataclass
class HandEyeResult:
    """The solved transform and the residuals. ``T`` is ``T_base_camera`` (eye-to-hand) or ``T_flange_camera``.

    ``held_out`` is each method's leave-one-out residual (px RMS of the left-out views' corners, predicted through
    the chain from their robot poses), ``uncertainty_mm``/``uncertainty_deg`` the jackknife standard error of ``T``
    from the same leave-one-out solves of the chosen ``method``."""

    setup: str
    T: np.ndarray
    T_fixed_board: np.ndarray  # the board in the flange (eye-to-hand) or in the base (eye-in-hand)
    reprojection_px: float  # RMS of the views' own board fits
    hand_eye_px: float  # RMS of the corners reprojected through the solved chain
    hand_eye_mm: float  # RMS translation residual of the board pose
    hand_eye_deg: float  # RMS rotation residual of the board pose
    n_poses: int
    method: str = "park"
    held_out: dict[str, float] = field(default_factory=dict)
    uncertainty_mm: float = float("nan")
    uncertainty_deg: float = float("nan")


def solve_hand_eye(setup: str, T_base_flange: list[np.ndarray], views: list[BoardView], K: np.ndarray,
                   dist: np.ndarray | None = None, min_poses: int = MIN_POSES, method: str = "auto",
                   robot_mm: float = ROBOT_MM, robot_deg: float = ROBOT_DEG) -> HandEyeResult:
    """Solve the hand–eye transform from paired robot poses and board views (one pair per pose).

    ``method`` is one of `METHODS`; ``auto`` solves with each of them on all views but one, for every view in
    turn, and keeps the method whose solutions predict the left-out views' corners best. ``robot_mm`` and
    ``robot_deg`` are how far the joint solve lets each reported robot pose move (see `ROBOT_MM`)."""
    if setup not in SETUPS:
        raise CalibrationError(f"unknown set-up {setup!r}; use one of {', '.join(SETUPS)}")
    if method not in METHODS:
        raise CalibrationError(f"unknown hand–eye method {method!r}; use one of {', '.join(METHODS)}")
    if robot_mm < 0 or robot_deg < 0 or (robot_mm == 0) != (robot_deg == 0):
        raise CalibrationError(f"the robot pose error must be two positive numbers or both 0 (trust the robot), got "
                               f"{robot_mm} mm and {robot_deg}°")
    if len(T_base_flange) != len(views):
        raise CalibrationError(f"{len(T_base_flange)} robot poses but {len(views)} board views; they must pair up")
    todo = motion_check(T_base_flange, min_poses)
    if todo:
        raise CalibrationError("not enough to calibrate: " + "; ".join(todo))
    A = [np.asarray(t, float) for t in T_base_flange]
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    solver = _Solver(setup, A, views, K, dist, robot_mm * 1e-3, math.radians(robot_deg))
    names = [m for m in METHODS if m not in ("auto", "reprojection")] if method == "auto" else [method]
    n = len(views)
    folds: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    held: dict[str, float] = {}
    for name in names:
        folds[name] = [solver.fit(name, [j for j in range(n) if j != i]) for i in range(n)]
        sq = [np.square(solver.residuals([i], X, Y)) for i, (X, Y) in enumerate(folds[name])]
        held[name] = float(np.sqrt(2.0 * np.mean(np.concatenate(sq))))
    chosen = min(held, key=held.__getitem__)
    X, Y = solver.fit(chosen, list(range(n)))
    B = [v.T_camera_board for v in views]
    Ys = [_fixed_board(setup, a, X, b) for a, b in zip(A, B)]
    dt = [np.linalg.norm(y[:3, 3] - Y[:3, 3]) for y in Ys]
    dr = [_angle_deg(y[:3, :3] @ Y[:3, :3].T) for y in Ys]
    sq = np.square(solver.residuals(list(range(n)), X, Y))
    Xs = [x for x, _ in folds[chosen]]
    Xm = _mean_transform(Xs)
    jack = (n - 1) / n
    return HandEyeResult(
        setup=setup, T=X, T_fixed_board=Y,
        reprojection_px=float(np.sqrt(np.mean([v.reprojection_px ** 2 for v in views]))),
        hand_eye_px=float(np.sqrt(2.0 * np.mean(sq))),
        hand_eye_mm=1e3 * float(np.sqrt(np.mean(np.square(dt)))),
        hand_eye_deg=float(np.sqrt(np.mean(np.square(dr)))),
        n_poses=n, method=chosen, held_out=held,
        uncertainty_mm=1e3 * math.sqrt(jack * sum(float(np.sum((x[:3, 3] - Xm[:3, 3]) ** 2)) for x in Xs)),
        uncertainty_deg=math.sqrt(jack * sum(_angle_deg(x[:3, :3] @ Xm[:3, :3].T) ** 2 for x in Xs)),
    )


def workspace_error_mm(uncertainty_mm: float, uncertainty_deg: float, reach_m: float) -> float:
    """How far a point ``reach_m`` from the camera may be misplaced by a calibration this uncertain (mm)."""
    return uncertainty_mm + 1e3 * reach_m * math.radians(uncertainty_deg)


class _Solver:
    """The hand–eye methods on a subset of the views: a closed form, or the joint refinement started from Park."""

    def __init__(self, setup: str, A: list[np.ndarray], views: list[BoardView], K: np.ndarray, dist: np.ndarray,
                 robot_m: float, robot_rad: float) -> None:
        self.setup, self.A, self.views, self.K, self.dist = setup, A, views, K, dist
        self.B = [v.T_camera_board for v in views]
        self.robot_m, self.robot_rad = robot_m, robot_rad
        # the corners' pixel noise per coordinate, from the views' own board fits (6 pose parameters each)
        dof = sum(2 * len(v.ids) - 6 for v in views)
        self.px = max(math.sqrt(sum(len(v.ids) * v.reprojection_px ** 2 for v in views) / dof), 0.02)

    def closed_form(self, name: str, idx: list[int]) -> tuple[np.ndarray, np.ndarray]:
        A = [self.A[i] for i in idx]
        B = [self.B[i] for i in idx]
        # OpenCV solves X = T_gripper_camera from gripper→base poses; eye-to-hand passes base→gripper instead and
        # gets T_base_camera.
        G = A if self.setup == "eye_in_hand" else [np.linalg.inv(a) for a in A]
        R, t = cv2.calibrateHandEye([g[:3, :3] for g in G], [g[:3, 3] for g in G], [b[:3, :3] for b in B],
                                    [b[:3, 3] for b in B], method=CLOSED_FORMS[name])
        X = _transform(_nearest_rotation(R), t.reshape(3))
        # the board pose each view implies in the frame it is fixed in; they should all agree
        return X, _mean_transform([_fixed_board(self.setup, a, X, b) for a, b in zip(A, B)])

    def fit(self, name: str, idx: list[int]) -> tuple[np.ndarray, np.ndarray]:
        if name not in ("joint", "reprojection"):
            return self.closed_form(name, idx)
        X, Y = self.closed_form("park", idx)
        return self.joint(idx, X, Y, free=name == "joint" and self.robot_m > 0)

    def residuals(self, idx: list[int], X: np.ndarray, Y: np.ndarray,
                  A: list[np.ndarray] | None = None) -> np.ndarray:
        """Pixel residuals (x and y of every corner of the views ``idx``) of the corners projected through the
        chain, from the reported robot poses or the corrected ones ``A`` (one per index)."""
        out = []
        for k, i in enumerate(idx):
            v = self.views[i]
            T = _camera_board(self.setup, self.A[i] if A is None else A[k], X, Y)
            proj, _ = cv2.projectPoints(v.object_points, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], self.K, self.dist)
            out.append((proj.reshape(-1, 2) - v.image_points).reshape(-1))
        return np.concatenate(out)

    def joint(self, idx: list[int], X: np.ndarray, Y: np.ndarray, free: bool) -> tuple[np.ndarray, np.ndarray]:
        """Maximum likelihood for X and the fixed board Y together with each view's robot pose: the corners'
        reprojection error in units of their pixel noise, plus each robot pose's correction in units of its stated
        error (a correction of the flange frame, ``A · exp(d)``). Not ``free``, only X and Y move: the classic
        refinement, best when the robot reports its pose exactly and otherwise apt to let a few tenths of a
        millimetre of robot error tilt the camera by tenths of a degree (rotation and translation of X trade off
        when the views span little depth)."""
        m = len(idx)
        n_par = 12 + (6 * m if free else 0)

        def unpack(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[np.ndarray] | None]:
            A = None
            if free:
                A = [self.A[i] @ _perturb(np.eye(4), p[12 + 6 * k: 18 + 6 * k]) for k, i in enumerate(idx)]
            return _perturb(X, p[:6]), _perturb(Y, p[6:12]), A

        def f(p: np.ndarray) -> np.ndarray:
            x, y, A = unpack(p)
            r = self.residuals(idx, x, y, A) / self.px
            if not free:
                return r
            d = p[12:].reshape(m, 2, 3)
            return np.concatenate([r, (d[:, 0] / self.robot_rad).reshape(-1), (d[:, 1] / self.robot_m).reshape(-1)])

        def jac(p: np.ndarray) -> np.ndarray:
            # forward differences, one column at a time for X and Y, and each robot-pose column for every view at
            # once (a view's correction moves only that view's corners and its own prior terms)
            f0 = f(p)
            J = np.zeros((f0.size, n_par))
            for c in range(12):
                q = p.copy()
                q[c] += step[c]
                J[:, c] = (f(q) - f0) / step[c]
            for c in range(6 * free):
                q = p.copy()
                q[12 + c::6] += step[12 + c]
                J[:, 12 + c::6] = ((f(q) - f0)[:, None] / step[12 + c]) * mask[c]
            return J

        scale = np.full(n_par, 1e-3)
        if free:
            scale[12:] = np.tile(np.r_[np.full(3, self.robot_rad), np.full(3, self.robot_m)], m)
            rows = [2 * len(self.views[i].ids) for i in idx]
            owner = np.concatenate([np.repeat(np.arange(m), rows), np.repeat(np.arange(m), 3),
                                    np.repeat(np.arange(m), 3)])
            kind = np.concatenate([np.full(sum(rows), -1), np.zeros(3 * m, int), np.ones(3 * m, int)])
            # mask[c][row, k]: row depends on view k's correction component c
            mask = []
            for c in range(6):
                prior = kind == (0 if c < 3 else 1)
                mask.append((owner[:, None] == np.arange(m)[None, :]) & ((kind[:, None] < 0) | prior[:, None]))
        step = scale * 1e-3
        sol = scipy.optimize.least_squares(f, np.zeros(n_par), jac=jac, method="lm", x_scale=scale)
        x, y, _ = unpack(sol.x)
        return x, y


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
    #: how it was solved: the method, each method's held-out residual (px), the robot pose error allowed
    solve: dict[str, Any] = field(default_factory=dict)
    #: the jackknife standard error of T (mm, degrees) and what it means at the workspace's far side
    uncertainty: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_result(cls, result: HandEyeResult, K: np.ndarray, dist: np.ndarray | None, width: int, height: int,
                    board: CharucoBoard, camera: dict[str, Any] | None = None, reach_m: float = 1.0,
                    tolerance_mm: float = 2.0, robot_mm: float = ROBOT_MM, robot_deg: float = ROBOT_DEG
                    ) -> Calibration:
        return cls(result.setup, result.T, np.asarray(K, float), np.zeros(5) if dist is None else np.asarray(dist),
                   int(width), int(height), board,
                   {"reprojection_px": result.reprojection_px, "hand_eye_px": result.hand_eye_px,
                    "hand_eye_mm": result.hand_eye_mm, "hand_eye_deg": result.hand_eye_deg},
                   result.n_poses, camera=dict(camera or {}),
                   solve={"method": result.method, "held_out_px": dict(result.held_out),
                          "robot_mm": float(robot_mm), "robot_deg": float(robot_deg)},
                   uncertainty={"mm": result.uncertainty_mm, "deg": result.uncertainty_deg,
                                "reach_m": float(reach_m), "tolerance_mm": float(tolerance_mm),
                                "workspace_mm": workspace_error_mm(result.uncertainty_mm, result.uncertainty_deg,
                                                                   reach_m)})

    def warning(self) -> str | None:
        """What to do when the calibration is less certain than the workspace needs; None when it is fine."""
        u = self.uncertainty
        if not u or not u["workspace_mm"] > u["tolerance_mm"]:
            return None
        return (f"the calibration is uncertain by {u['mm']:.2f} mm and {u['deg']:.3f}° (leave-one-out), up to "
                f"{u['workspace_mm']:.1f} mm at {u['reach_m']:g} m from the camera — more than the "
                f"{u['tolerance_mm']:g} mm asked for: add views (tilt the flange further, about more axes, spread the "
                f"board over the image and in depth), keep the board still and sharp, and check the robot's "
                f"reported pose (--robot-mm, --robot-deg)")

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
            "date": self.date, "camera": self.camera, "solve": self.solve, "uncertainty": self.uncertainty,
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
                      dict(doc.get("camera", {})), dict(doc.get("solve", {})),
                      {k: float(v) for k, v in doc.get("uncertainty", {}).items()})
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


def _perturb(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``T`` turned by the rotation vector ``d[:3]`` (in the frame T maps into) and moved by ``d[3:]``."""
    return _transform(cv2.Rodrigues(np.ascontiguousarray(d[:3]))[0] @ T[:3, :3], T[:3, 3] + d[3:])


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


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def _mean_transform(Ts: list[np.ndarray]) -> np.ndarray:
    """The chordal mean: mean translation, and the rotation nearest the mean rotation matrix."""
    U, _, Vt = np.linalg.svd(np.mean([t[:3, :3] for t in Ts], axis=0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return _transform(R, np.mean([t[:3, 3] for t in Ts], axis=0))
