"""`dp3-calibrate`: print a ChArUco board, calibrate the camera against the robot, write the calibration file.

    dp3-calibrate board --out board.png               # or board.pdf; print at 100 % and measure one square
    dp3-calibrate sim --setup eye-to-hand --out calib.json [--save-views DIR]
    dp3-calibrate solve DIR --setup eye-to-hand --out calib.json
    dp3-calibrate capture --robot franka:HOST --camera realsense --setup eye-to-hand --views DIR --out calib.json

``capture`` is the guided calibration on hardware: move the robot (hand guiding or the pendant) until the board is
in view, press Enter to record the view and the robot's pose, and the guide says what is still needed; ``s`` +
Enter solves once enough is there (``q`` stops; the views stay in DIR for ``solve``). With ``--robot sim`` the
simulated rig stands in for robot and camera, moving to its next pose at each Enter. ``sim`` runs the guided
calibration on the simulated workcell (robot poses, images, detection, solve) and prints
the error against the model's ground truth. ``solve`` calibrates from a folder of captured views: ``views.json``
(intrinsics and, per view, an image file and the robot's 4×4 ``T_base_flange`` in metres) beside the images —
the format ``sim --save-views`` writes and any capture script can produce.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from dp3_toolkit.collect.errors import CalibrationError, WorkcellError
from dp3_toolkit.collect.hardware.calibration import (
    METHODS,
    MIN_POSES,
    ROBOT_DEG,
    ROBOT_MM,
    BoardView,
    Calibration,
    CharucoBoard,
    detect_board,
    motion_check,
    pose_error,
    solve_hand_eye,
)

VIEWS_FILE = "views.json"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dp3-calibrate", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    def solve_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--method", choices=METHODS, default="auto",
                       help="hand–eye method: auto (default) keeps the one whose leave-one-out solutions predict the "
                            "left-out views best; joint: the closed form refined together with each robot pose; "
                            "or one of OpenCV's closed forms")
        p.add_argument("--robot-mm", type=float, default=None,
                       help=f"how far the robot's reported flange position may be off, mm (default {ROBOT_MM} for a "
                            f"real arm, 0 for the simulated one; solve: what views.json says, else {ROBOT_MM}; 0 "
                            f"with --robot-deg 0 trusts it exactly)")
        p.add_argument("--robot-deg", type=float, default=None,
                       help=f"how far its reported orientation may be off, degrees (default {ROBOT_DEG} for a real "
                            f"arm, 0 for the simulated one)")
        p.add_argument("--reach", type=float, default=1.0,
                       help="distance from the camera to the workspace's far side, m (default 1.0)")
        p.add_argument("--tolerance-mm", type=float, default=2.0,
                       help="warn when the calibration's uncertainty places a point at --reach off by more than "
                            "this (default 2 mm)")

    def board_args(p: argparse.ArgumentParser, default: CharucoBoard | None) -> None:
        """The board flags; with ``default=None`` they fall back to the board views.json names."""
        d = default or CharucoBoard()
        tail = "" if default else ", or the board views.json names"
        p.add_argument("--squares", default=None if default is None else f"{d.squares[0]}x{d.squares[1]}",
                       help=f"squares along x and y, e.g. 7x5 (default {d.squares[0]}x{d.squares[1]}{tail})")
        p.add_argument("--square-mm", type=float, default=None if default is None else d.square * 1e3,
                       help=f"square side in mm (default {d.square * 1e3:g}{tail})")
        p.add_argument("--marker-mm", type=float, default=None if default is None else d.marker * 1e3,
                       help=f"marker side in mm (default {d.marker * 1e3:g}{tail})")
        p.add_argument("--dictionary", default=None if default is None else d.dictionary,
                       help=f"ArUco dictionary (default {d.dictionary}{tail})")

    b = sub.add_parser("board", help="write a printable ChArUco board (PNG or PDF)")
    b.add_argument("--out", required=True, help="board.png or board.pdf")
    b.add_argument("--dpi", type=int, default=300, help="print resolution (default 300)")
    board_args(b, CharucoBoard())

    s = sub.add_parser("sim", help="guided calibration on the simulated workcell, checked against ground truth")
    s.add_argument("--setup", choices=("eye-to-hand", "eye-in-hand"), default="eye-to-hand")
    s.add_argument("--robot", default="gripper", choices=("gripper", "allegro"))
    s.add_argument("--poses", type=int, default=12, help=f"robot poses to visit (at least {MIN_POSES})")
    s.add_argument("--seed", type=int, default=0, help="seed of the pose sequence")
    s.add_argument("--tilt-deg", type=float, default=20.0, help="largest tilt of each pose (0: translations only)")
    s.add_argument("--width", type=int, default=640)
    s.add_argument("--height", type=int, default=480)
    s.add_argument("--out", required=True, help="calibration file to write (JSON)")
    s.add_argument("--save-views", metavar="DIR", help="also write the images and views.json (for `solve`)")
    solve_args(s)

    c = sub.add_parser("capture", help="guided calibration: record views from a robot and a camera, then solve")
    c.add_argument("--robot", required=True, help="franka:HOST, xarm:IP, ur:IP, or sim (the simulated rig)")
    c.add_argument("--camera", default="realsense", help="realsense[:SERIAL] (colour stream on), or sim with --robot sim")
    c.add_argument("--setup", choices=("eye-to-hand", "eye-in-hand"), default="eye-to-hand")
    c.add_argument("--views", required=True, metavar="DIR", help="folder for the recorded images and views.json")
    c.add_argument("--out", required=True, help="calibration file to write (JSON)")
    c.add_argument("--seed", type=int, default=0, help="sim: seed of the rig's pose sequence")
    board_args(c, CharucoBoard())
    solve_args(c)

    v = sub.add_parser("solve", help="calibrate from a folder of captured views (views.json + images)")
    v.add_argument("views", help=f"folder holding {VIEWS_FILE} and the images it names")
    v.add_argument("--setup", choices=("eye-to-hand", "eye-in-hand"), required=True)
    v.add_argument("--out", required=True, help="calibration file to write (JSON)")
    board_args(v, None)
    solve_args(v)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return {"board": _board, "sim": _sim, "solve": _solve, "capture": _capture}[args.command](args)
    except (CalibrationError, WorkcellError) as exc:
        print(f"dp3-calibrate: error: {exc}", file=sys.stderr)
        return 1


def _parse_board(args: argparse.Namespace, fallback: CharucoBoard | None = None) -> CharucoBoard:
    d = fallback or CharucoBoard()
    squares = d.squares
    if args.squares is not None:
        try:
            squares = tuple(int(n) for n in args.squares.lower().split("x"))
            assert len(squares) == 2
        except (ValueError, AssertionError):
            raise CalibrationError(f"--squares must look like 7x5, got {args.squares!r}") from None
    return CharucoBoard(squares, d.square if args.square_mm is None else args.square_mm / 1e3,
                        d.marker if args.marker_mm is None else args.marker_mm / 1e3,
                        d.dictionary if args.dictionary is None else args.dictionary)


def _board(args: argparse.Namespace) -> int:
    board = _parse_board(args)
    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".pdf"):
        raise CalibrationError(f"--out must end in .png or .pdf, got {out.name!r}")
    if args.dpi < 72:
        raise CalibrationError(f"--dpi must be at least 72, got {args.dpi}")
    px = max(1, round(board.square / 0.0254 * args.dpi))  # pixels per square at the print resolution
    margin = px // 2
    img = board.image(px_per_square=px, margin=margin)
    from PIL import Image

    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(out, resolution=float(args.dpi)) if out.suffix.lower() == ".pdf" else \
        Image.fromarray(img).save(out, dpi=(args.dpi, args.dpi))
    w, h = board.size
    print(f"wrote {out}: {board.squares[0]}×{board.squares[1]} squares of {board.square * 1e3:g} mm, markers "
          f"{board.marker * 1e3:g} mm, {board.dictionary}; {w * 1e3:.0f}×{h * 1e3:.0f} mm plus a "
          f"{margin / args.dpi * 25.4:.0f} mm margin at {args.dpi} dpi.")
    print("Print at 100 % (no 'fit to page'), measure one square, and pass what you measured to the calibration: "
          f"--squares {board.squares[0]}x{board.squares[1]} --square-mm {board.square * 1e3:g} --marker-mm "
          f"{board.marker * 1e3:g} --dictionary {board.dictionary}")
    return 0


def _sim(args: argparse.Namespace) -> int:
    from dp3_toolkit.collect.sim.calibration_rig import SimCalibrationRig

    setup = args.setup.replace("-", "_")
    if args.poses < 1:
        raise CalibrationError(f"--poses must be positive, got {args.poses}")
    rig = SimCalibrationRig(setup, robot=args.robot, width=args.width, height=args.height)
    try:
        K = rig.intrinsics
        poses, views, saved = [], [], []
        save = Path(args.save_views) if args.save_views else None
        if save is not None:
            save.mkdir(parents=True, exist_ok=True)
        for i, (pos, rot) in enumerate(rig.poses(args.poses, seed=args.seed, tilt_deg=args.tilt_deg)):
            T = rig.move(pos, rot)
            image = rig.render()
            view = detect_board(rig.board, image, K)
            if save is not None:
                name = f"{i:03d}.png"
                cv2.imwrite(str(save / name), image[:, :, ::-1])
                saved.append({"image": name, "T_base_flange": T.tolist()})
            _report(i, view, poses + ([T] if view is not None else []))
            if view is not None:
                poses.append(T)
                views.append(view)
        if save is not None:
            (save / VIEWS_FILE).write_text(json.dumps({
                "setup": setup, "board": rig.board.to_dict(),
                "intrinsics": {"K": K.tolist(), "distortion": [0.0] * 5, "width": rig.width, "height": rig.height},
                "robot_error": _robot_error(args, exact=True), "views": saved}, indent=1) + "\n")
        if not views:
            raise CalibrationError(_never_detected(args.poses))
        error = _robot_error(args, exact=True)  # the simulated arm is placed exactly where it reports
        result = _solve_views(args, setup, poses, views, K, None, error)
        cal = _calibration(args, result, K, None, rig.width, rig.height, rig.board,
                           {"source": "mujoco", "name": rig.camera_name, "robot": args.robot}, error)
        truth = rig.ground_truth()
    finally:
        rig.close()
    _summary(cal, Path(args.out))
    mm, deg = pose_error(cal.T, truth)
    print(f"against the simulator's ground truth: {mm:.2f} mm, {deg:.3f}°")
    return 0


def _solve(args: argparse.Namespace) -> int:
    folder = Path(args.views)
    path = folder / VIEWS_FILE
    try:
        doc = json.loads(path.read_text())
        intr = doc["intrinsics"]
        K = np.asarray(intr["K"], float)
        dist = np.asarray(intr.get("distortion", [0.0] * 5), float)
        items = [(folder / v["image"], np.asarray(v["T_base_flange"], float)) for v in doc["views"]]
    except FileNotFoundError:
        raise CalibrationError(f"{path} does not exist: a views folder holds {VIEWS_FILE} and the images it "
                               f"names (dp3-calibrate sim --save-views writes one)") from None
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{path} cannot be read as a views file ({exc!r}); it needs 'intrinsics' "
                               f"(K, distortion, width, height) and 'views' (image, T_base_flange)") from None
    fallback = CharucoBoard.from_dict(doc["board"]) if "board" in doc else None
    board = _parse_board(args, fallback)
    setup = args.setup.replace("-", "_")
    poses, views = [], []
    for i, (image_path, T) in enumerate(items):
        image = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise CalibrationError(f"view {i}: cannot read image {image_path}")
        if T.shape != (4, 4):
            raise CalibrationError(f"view {i}: T_base_flange must be 4×4, got shape {T.shape}")
        view = detect_board(board, image, K, dist)
        _report(i, view, poses + ([T] if view is not None else []))
        if view is not None:
            poses.append(T)
            views.append(view)
    if not views:
        raise CalibrationError(_never_detected(len(items)))
    stored = doc.get("robot_error")
    try:
        stored = None if stored is None else (float(stored["mm"]), float(stored["deg"]))
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{path}: 'robot_error' must be {{\"mm\": …, \"deg\": …}}, got {stored!r}") from None
    error = _robot_error(args, exact=False, stored=stored)
    result = _solve_views(args, setup, poses, views, K, dist, error)
    cal = _calibration(args, result, K, dist, int(intr["width"]), int(intr["height"]), board,
                       {"source": str(folder)}, error)
    _summary(cal, Path(args.out))
    return 0


def _capture(args: argparse.Namespace) -> int:
    from dp3_toolkit.collect.hardware.cameras import open_camera

    setup = args.setup.replace("-", "_")
    rig = None
    if args.robot == "sim":
        from dp3_toolkit.collect.sim.calibration_rig import SimCalibrationRig

        rig = SimCalibrationRig(setup)
        board, operator = rig.board, iter(rig.poses(1000, seed=args.seed))
        robot, camera = _RigRobot(rig), _RigCamera(rig)
    else:
        if args.camera == "sim":
            raise CalibrationError("--camera sim is the simulated rig's camera; it needs --robot sim")
        from dp3_toolkit.collect.connect import open_robot

        board, operator = _parse_board(args), None
        robot = open_robot(args.robot)
        try:
            camera = open_camera(args.camera)
        except Exception:
            robot.close()
            raise
    error = _robot_error(args, exact=rig is not None)
    folder = Path(args.views)
    folder.mkdir(parents=True, exist_ok=True)
    poses, views, saved = [], [], []
    K = dist = None
    size = (0, 0)
    print("Move the robot until the whole board is in view, then press Enter to record the view; 's' + Enter "
          "solves, 'q' + Enter stops.", flush=True)
    try:
        for line in sys.stdin:
            cmd = line.strip().lower()
            if cmd in ("q", "quit"):
                raise CalibrationError(f"stopped with {len(views)} usable views; they are in {folder} "
                                       f"(dp3-calibrate solve {folder} --setup {args.setup} --out FILE)")
            if cmd in ("s", "solve"):
                if not views:
                    print("no usable view yet", flush=True)
                    continue
                try:
                    result = _solve_views(args, setup, poses, views, K, dist, error)
                except CalibrationError as exc:
                    print(f"not yet: {exc}", flush=True)
                    continue
                info = camera.info if hasattr(camera, "info") else {}
                cal = _calibration(args, result, K, dist, size[0], size[1], board, dict(info), error)
                _summary(cal, Path(args.out))
                if rig is not None:
                    mm, deg = pose_error(cal.T, rig.ground_truth())
                    print(f"against the simulator's ground truth: {mm:.2f} mm, {deg:.3f}°")
                return 0
            if operator is not None:
                rig.move(*next(operator))  # the simulated operator moves the arm
            frame = camera.read()
            T = robot.state().tcp_matrix
            if frame is None or frame.color is None:
                raise CalibrationError(f"camera {args.camera} gives no colour image on its depth grid: calibration "
                                       f"detects the board in colour (record colour, alignment on)")
            K, size = np.asarray(frame.intrinsics, float), (frame.color.shape[1], frame.color.shape[0])
            dist = _colour_distortion(camera)
            i = len(saved)
            name = f"{i:03d}.png"
            cv2.imwrite(str(folder / name), np.ascontiguousarray(frame.color[:, :, ::-1]))
            saved.append({"image": name, "T_base_flange": T.tolist()})
            (folder / VIEWS_FILE).write_text(json.dumps({
                "setup": setup, "board": board.to_dict(),
                "intrinsics": {"K": K.tolist(), "distortion": dist.tolist(), "width": size[0], "height": size[1]},
                "robot_error": error, "views": saved}, indent=1) + "\n")
            view = detect_board(board, frame.color, K, dist)
            _report(i, view, poses + ([T] if view is not None else []))
            if view is not None:
                poses.append(T)
                views.append(view)
        raise CalibrationError(f"input ended before 's' solved the calibration; the {len(saved)} views are in "
                               f"{folder} (dp3-calibrate solve {folder} --setup {args.setup} --out FILE)")
    finally:
        camera.close()
        robot.close()


def _colour_distortion(camera) -> np.ndarray:
    """The colour stream's OpenCV distortion coefficients when the device states Brown–Conrady ones, else zeros."""
    c = (getattr(camera, "info", {}) or {}).get("color_intrinsics") or {}
    if c.get("model") == "brown_conrady":
        return np.asarray(c.get("coeffs", [0.0] * 5), float)
    return np.zeros(5)


class _RigRobot:
    """The simulated rig as the robot a capture reads (the simulated operator moves it)."""

    def __init__(self, rig) -> None:
        self.rig = rig

    def state(self):
        from dp3_toolkit.collect.hardware.robot_io import RobotState

        T = self.rig.flange_pose()
        return RobotState(0.0, np.zeros(0), T[:3, 3], T[:3, :3], np.zeros(0))

    def close(self) -> None:
        self.rig.close()


class _RigCamera:
    """The simulated rig's camera as a capture source: colour and depth on one grid."""

    info = {"kind": "mujoco-rig"}

    def __init__(self, rig) -> None:
        self.rig = rig

    def read(self):
        from dp3_toolkit.collect.hardware.camera_source import CameraFrame

        r = self.rig
        return CameraFrame(r.camera.render_depth(r.data), r.intrinsics, 0.0, r.render(), None)

    def close(self) -> None:
        pass


def _robot_error(args: argparse.Namespace, exact: bool, stored: tuple[float, float] | None = None
                 ) -> dict[str, float]:
    """How far the robot's reported pose may be off: the flags, else what the views say, else the default."""
    mm, deg = stored or ((0.0, 0.0) if exact else (ROBOT_MM, ROBOT_DEG))
    return {"mm": float(mm if args.robot_mm is None else args.robot_mm),
            "deg": float(deg if args.robot_deg is None else args.robot_deg)}


def _solve_views(args: argparse.Namespace, setup: str, poses: list[np.ndarray], views: list[BoardView],
                 K: np.ndarray, dist: np.ndarray | None, error: dict[str, float]):
    if args.reach <= 0 or args.tolerance_mm <= 0:
        raise CalibrationError(f"--reach and --tolerance-mm must be positive, got {args.reach} and "
                               f"{args.tolerance_mm}")
    return solve_hand_eye(setup, poses, views, K, dist, method=args.method, robot_mm=error["mm"],
                          robot_deg=error["deg"])


def _calibration(args: argparse.Namespace, result, K: np.ndarray, dist: np.ndarray | None, width: int, height: int,
                 board: CharucoBoard, camera: dict, error: dict[str, float]) -> Calibration:
    return Calibration.from_result(result, K, dist, width, height, board, camera, reach_m=args.reach,
                                   tolerance_mm=args.tolerance_mm, robot_mm=error["mm"], robot_deg=error["deg"])


def _report(i: int, view: BoardView | None, poses: list[np.ndarray]) -> None:
    if view is None:
        print(f"pose {i}: board not found — keep the whole board in view, lit, not edge-on")
        return
    todo = motion_check(poses)
    print(f"pose {i}: {len(view.ids)} corners, board fit {view.reprojection_px:.2f} px — "
          + ("enough poses and motion" if not todo else "still needed: " + "; ".join(todo)))


def _never_detected(n: int) -> str:
    return (f"the board was not found in any of the {n} images: check that --squares, --square-mm, --marker-mm "
            f"and --dictionary match the printed board (dp3-calibrate board prints them) and that it is in view, "
            f"lit and in focus")


def _summary(cal: Calibration, out: Path) -> None:
    r = cal.residuals
    cal.save(out)
    what = "camera in the robot base (T_base_camera)" if cal.setup == "eye_to_hand" else \
        "camera on the flange (T_flange_camera)"
    print(f"{cal.n_poses} poses; board fit {r['reprojection_px']:.3f} px RMS; hand–eye residual "
          f"{r['hand_eye_px']:.3f} px, {r['hand_eye_mm']:.2f} mm, {r['hand_eye_deg']:.3f}° RMS")
    held = ", ".join(f"{m} {px:.3f}" for m, px in sorted(cal.solve["held_out_px"].items(), key=lambda kv: kv[1]))
    u = cal.uncertainty
    print(f"method {cal.solve['method']}, the robot's pose taken as good to {cal.solve['robot_mm']:g} mm and "
          f"{cal.solve['robot_deg']:g}° (left-out views predicted to, px RMS: {held})")
    print(f"uncertainty (leave-one-out): {u['mm']:.2f} mm, {u['deg']:.3f}° — up to {u['workspace_mm']:.1f} mm at "
          f"{u['reach_m']:g} m from the camera")
    print(f"wrote {out}: {what}, position {np.round(cal.T[:3, 3], 4).tolist()} m")
    warning = cal.warning()
    if warning:
        print(f"dp3-calibrate: warning: {warning}", file=sys.stderr)
