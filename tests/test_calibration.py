"""Camera-to-robot calibration: both set-ups recover the simulator's ground truth from rendered ChArUco views,
degenerate motions and too few poses are refused with what to do, the printed board has the size it claims and
is what the detector expects, `dp3-calibrate sim --save-views` → `solve` gives the same file, bad files and
boards give one clear error, and with a real arm's pose error (synthetic views) the solve is at least as accurate as
OpenCV's closed forms, reports its uncertainty and warns when the workspace needs more."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dp3_toolkit.collect.errors import CalibrationError
from dp3_toolkit.collect.hardware.calibration import (
    Calibration,
    CharucoBoard,
    detect_board,
    motion_check,
    pose_error,
    solve_hand_eye,
)
from dp3_toolkit.collect.rotations import rotvec_to_matrix
from dp3_toolkit.collect.sim.calibration_rig import SimCalibrationRig

CALIBRATE = str(Path(sys.executable).parent / "dp3-calibrate")


def run(*args):
    return subprocess.run([CALIBRATE, *map(str, args)], capture_output=True, text=True, timeout=300, check=False)


def capture(rig: SimCalibrationRig, n: int, seed: int = 0, tilt_deg: float = 20.0):
    poses, views = [], []
    for pos, rot in rig.poses(n, seed=seed, tilt_deg=tilt_deg):
        T = rig.move(pos, rot)
        view = detect_board(rig.board, rig.render(), rig.intrinsics)
        assert view is not None, "the rig's poses keep the board in view"
        poses.append(T)
        views.append(view)
    return poses, views


@pytest.mark.parametrize("setup", ["eye_to_hand", "eye_in_hand"])
def test_calibration_recovers_the_simulated_camera(setup):
    """12 rendered views: the solved transform is within 2 mm and 0.2° of the model's, and the residuals say so."""
    rig = SimCalibrationRig(setup)
    try:
        poses, views = capture(rig, 12, seed=3)
        result = solve_hand_eye(setup, poses, views, rig.intrinsics)
        truth = rig.ground_truth()
    finally:
        rig.close()
    mm, deg = pose_error(result.T, truth)
    assert mm < 2.0 and deg < 0.2, (mm, deg)
    assert result.n_poses == 12
    assert result.reprojection_px < 0.5 and result.hand_eye_px < 0.5
    assert result.hand_eye_mm < 1.0 and result.hand_eye_deg < 0.3
    # Moving the camera in the model moves the answer: the test compares against the model, not a constant.
    assert pose_error(result.T, np.eye(4))[0] > 50.0


def test_too_few_poses_and_degenerate_motion_are_refused():
    rig = SimCalibrationRig("eye_to_hand")
    try:
        poses, views = capture(rig, 5, seed=1)
        with pytest.raises(CalibrationError, match=r"5 more pose\(s\) with the board in view \(5 of 10\)"):
            solve_hand_eye("eye_to_hand", poses, views, rig.intrinsics)
        poses, views = capture(rig, 12, seed=1, tilt_deg=0.0)  # translations only
        with pytest.raises(CalibrationError, match="rotate the flange.*pure translation cannot be calibrated"):
            solve_hand_eye("eye_to_hand", poses, views, rig.intrinsics)
        with pytest.raises(CalibrationError, match="12 robot poses but 11 board views"):
            solve_hand_eye("eye_to_hand", poses, views[:-1], rig.intrinsics)
    finally:
        rig.close()
    # Rotations about one axis only (every pose turned about the tool's z): the guide asks for a second axis.
    one_axis = []
    for i in range(12):
        T = np.eye(4)
        T[:3, :3] = rotvec_to_matrix(np.array([0.0, 0.0, np.radians(5.0 * i)]))
        T[:3, 3] = [0.5, 0.01 * i, 0.2]
        one_axis.append(T)
    assert motion_check(one_axis) == [
        "rotate about a second axis: every rotation so far turns about nearly the same axis"]
    assert motion_check(one_axis[:3])[0] == "7 more pose(s) with the board in view (3 of 10)"


def test_sim_views_solve_to_the_same_file_and_a_wrong_board_is_one_error(tmp_path):
    out, views = tmp_path / "calib.json", tmp_path / "views"
    p = run("sim", "--setup", "eye-in-hand", "--poses", "11", "--out", out, "--save-views", views)
    assert p.returncode == 0, p.stderr
    assert "enough poses and motion" in p.stdout
    m = re.search(r"ground truth: ([\d.]+) mm, ([\d.]+)°", p.stdout)
    assert m and float(m[1]) < 2.0 and float(m[2]) < 0.2, p.stdout
    sim = Calibration.load(out)
    assert sim.setup == "eye_in_hand" and sim.n_poses == 11 and (sim.width, sim.height) == (640, 480)
    assert len(json.loads((views / "views.json").read_text())["views"]) == 11

    again = tmp_path / "again.json"
    p = run("solve", views, "--setup", "eye-in-hand", "--out", again)
    assert p.returncode == 0, p.stderr
    solved = Calibration.load(again)
    np.testing.assert_allclose(solved.T, sim.T, atol=1e-6)  # the PNGs are lossless: the same detections
    assert solved.board == sim.board
    flange = np.eye(4)
    flange[:3, 3] = [0.4, 0.1, 0.3]
    np.testing.assert_allclose(solved.camera_to_base(flange), flange @ solved.T)
    with pytest.raises(CalibrationError, match="eye-in-hand calibration gives the camera pose only with the flange"):
        solved.camera_to_base()

    wrong = tmp_path / "wrong.json"
    p = run("solve", views, "--setup", "eye-in-hand", "--out", wrong, "--dictionary", "DICT_5X5_100")
    assert p.returncode == 1 and not wrong.exists()
    error = [ln for ln in p.stderr.splitlines() if ln.startswith("dp3-calibrate: error:")]
    assert len(error) == 1 and "not found in any of the 11 images" in error[0] and "--dictionary" in error[0]
    p = run("solve", tmp_path / "nowhere", "--setup", "eye-to-hand", "--out", wrong)
    assert p.returncode == 1 and "views.json" in p.stderr and "does not exist" in p.stderr


@pytest.mark.parametrize("suffix", [".png", ".pdf"])
def test_printable_board_has_its_stated_size(tmp_path, suffix):
    out = tmp_path / f"board{suffix}"
    p = run("board", "--out", out, "--squares", "6x4", "--square-mm", "30", "--marker-mm", "22", "--dpi", "200")
    assert p.returncode == 0, p.stderr
    assert "--squares 6x4 --square-mm 30 --marker-mm 22 --dictionary DICT_5X5_100" in p.stdout
    px = round(0.030 / 0.0254 * 200)  # pixels per square
    width_px, height_px = 6 * px + px, 4 * px + px  # half a square of margin on each side
    if suffix == ".png":
        from PIL import Image

        im = Image.open(out)
        assert im.size == (width_px, height_px)
        assert im.info["dpi"] == pytest.approx((200, 200), abs=0.01)
    else:
        box = re.search(rb"/MediaBox \[ ?0 0 ([\d.]+) ([\d.]+) ?\]", out.read_bytes())
        assert box, "the PDF states its page size"
        assert float(box[1]) == pytest.approx(width_px / 200 * 72, abs=0.5)  # points
        assert float(box[2]) == pytest.approx(height_px / 200 * 72, abs=0.5)


def test_board_image_is_the_geometry_the_detector_assumes():
    """Seen straight on, the generated image gives the pose a pinhole camera at the matching distance would."""
    board = CharucoBoard((6, 4), 0.03, 0.022, "DICT_5X5_100")
    px, margin, f = 100, 50, 800.0
    image = board.image(px_per_square=px, margin=margin)
    K = np.array([[f, 0.0, 0.0], [0.0, f, 0.0], [0.0, 0.0, 1.0]])
    view = detect_board(board, image, K)
    assert view is not None and len(view.ids) == 5 * 3  # every interior corner
    # px pixels per square = f · square / z  →  the board lies at z = f · square / px, facing the camera, and its
    # origin (outer corner) sits at the margin.
    z = f * board.square / px
    np.testing.assert_allclose(view.T_camera_board[:3, 3], [margin * z / f, margin * z / f, z], atol=2e-4)
    facing = np.eye(4)
    facing[:3, 3] = view.T_camera_board[:3, 3]
    assert pose_error(view.T_camera_board, facing)[1] < 0.2  # board axes along the image's x, y and depth
    assert view.reprojection_px < 0.3


def test_bad_boards_and_files_are_refused(tmp_path):
    with pytest.raises(CalibrationError, match="smaller than the square"):
        CharucoBoard((7, 5), 0.03, 0.04)
    with pytest.raises(CalibrationError, match="unknown ArUco dictionary 'DICT_9X9'"):
        CharucoBoard(dictionary="DICT_9X9")
    with pytest.raises(CalibrationError, match="has 60 markers; DICT_4X4_50 has only 50"):
        CharucoBoard((11, 11), dictionary="DICT_4X4_50")
    p = run("board", "--out", tmp_path / "b.png", "--squares", "seven")
    assert p.returncode == 1 and "--squares must look like 7x5" in p.stderr

    path = tmp_path / "calib.json"
    with pytest.raises(CalibrationError, match="does not exist; make one with dp3-calibrate"):
        Calibration.load(path)
    path.write_text("{not json")
    with pytest.raises(CalibrationError, match="cannot be read as JSON"):
        Calibration.load(path)
    good = Calibration("eye_to_hand", np.eye(4), np.eye(3), np.zeros(5), 640, 480, CharucoBoard(), {"x": 1.0}, 10)
    good.save(path)
    assert Calibration.load(path).T.tolist() == np.eye(4).tolist()
    doc = json.loads(path.read_text())
    doc["T_base_camera"][0][0] = 2.0
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="not a rigid 4×4 transform"):
        Calibration.load(path)
    del doc["intrinsics"]
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="lacks or garbles field 'intrinsics'"):
        Calibration.load(path)


def test_guided_capture_records_views_from_a_robot_and_a_camera(tmp_path):
    """`capture` reads the robot's pose and the camera's colour frame at each Enter, says what is missing, and
    solves on 's' once the views suffice; with --robot sim the rig stands in for both."""
    views, out = tmp_path / "views", tmp_path / "cap.json"
    p = subprocess.run([CALIBRATE, "capture", "--robot", "sim", "--camera", "sim", "--views", str(views), "--out",
                        str(out)], input="\n" * 4 + "s\n" + "\n" * 8 + "s\n", capture_output=True, text=True,
                       timeout=300, check=False)
    assert p.returncode == 0, p.stderr
    assert "not yet: not enough to calibrate: 6 more pose(s)" in p.stdout
    m = re.search(r"ground truth: ([\d.]+) mm, ([\d.]+)°", p.stdout)
    assert m and float(m[1]) < 2.0 and float(m[2]) < 0.2
    assert Calibration.load(out).n_poses == 12
    assert len(json.loads((views / "views.json").read_text())["views"]) == 12  # written as they were taken
    again = run("solve", views, "--setup", "eye-to-hand", "--out", tmp_path / "again.json")
    assert again.returncode == 0
    np.testing.assert_allclose(Calibration.load(tmp_path / "again.json").T, Calibration.load(out).T, atol=1e-6)
    # Stopping early keeps the views and says how to go on; real hardware that is absent is one clear error.
    p = subprocess.run([CALIBRATE, "capture", "--robot", "sim", "--camera", "sim", "--views", str(tmp_path / "v2"),
                        "--out", str(tmp_path / "x.json")], input="\n\nq\n", capture_output=True, text=True,
                       timeout=300, check=False)
    assert p.returncode == 1 and "stopped with 2 usable views" in p.stderr and not (tmp_path / "x.json").exists()
    p = run("capture", "--robot", "xarm:127.0.0.1", "--camera", "realsense", "--views", tmp_path / "v3", "--out",
            tmp_path / "y.json")
    assert p.returncode == 1 and "cannot reach the xArm" in p.stderr


@pytest.mark.parametrize("setup", ["eye_to_hand", "eye_in_hand"])
def test_with_an_imperfect_robot_the_solve_beats_opencvs_closed_forms(setup):
    """Robot poses off by 0.5 mm and 0.02° per view (a real arm): over three view sets, the chosen solution is at
    least as accurate as the best of OpenCV's closed forms in rotation and in translation, and the refinement that
    trusts the robot exactly (what this solve did before) is worse in rotation; `bench/calibration_accuracy.py` has
    the same over ten sets."""
    from dp3_toolkit.collect.hardware.calibration import CLOSED_FORMS
    from dp3_toolkit.collect.sim.board_views import board_views

    err: dict[str, list] = {m: [] for m in [*CLOSED_FORMS, "trusted", "auto"]}
    unc = []
    for seed in range(3):
        vs = board_views(setup, 15, seed=seed)
        res = solve_hand_eye(setup, vs.T_base_flange, vs.views, vs.K)
        assert set(res.held_out) == {"joint", *CLOSED_FORMS}
        assert res.method == min(res.held_out, key=res.held_out.get)  # chosen by the left-out views
        err["auto"].append(pose_error(res.T, vs.T_true))
        unc.append((res.uncertainty_mm, res.uncertainty_deg))
        for m in CLOSED_FORMS:
            one = solve_hand_eye(setup, vs.T_base_flange, vs.views, vs.K, method=m)
            assert set(one.held_out) == {m} and one.method == m
            err[m].append(pose_error(one.T, vs.T_true))
        trusted = solve_hand_eye(setup, vs.T_base_flange, vs.views, vs.K, method="reprojection")
        err["trusted"].append(pose_error(trusted.T, vs.T_true))
    mean = {m: np.mean(e, axis=0) for m, e in err.items()}
    assert mean["auto"][0] <= min(mean[m][0] for m in CLOSED_FORMS), mean
    assert mean["auto"][1] <= min(mean[m][1] for m in CLOSED_FORMS), mean
    assert mean["trusted"][1] > mean["auto"][1], mean
    # the reported uncertainty (jackknife) is of the size of the actual error
    ratio = np.mean(unc, axis=0) / mean["auto"]
    assert np.all((ratio > 1 / 3) & (ratio < 3)), ratio


def test_the_file_carries_method_and_uncertainty_and_warns_when_the_workspace_needs_more(tmp_path):
    """`dp3-calibrate solve` on rendered views: the file names the method, each method's held-out residual and the
    uncertainty; a robot far worse than stated (3 mm, 0.3°) gives a warning that says what to do."""
    import cv2
    from dp3_toolkit.collect.sim.board_views import ViewNoise, board_views

    for name, noise in [("good", ViewNoise()), ("bad", ViewNoise(robot_mm=3.0, robot_deg=0.3))]:
        vs = board_views("eye_to_hand", 12, seed=4, noise=noise, keep_images=True)
        folder = tmp_path / name
        folder.mkdir()
        for i, image in enumerate(vs.images):
            cv2.imwrite(str(folder / f"{i:03d}.png"), image)
        (folder / "views.json").write_text(json.dumps({
            "board": vs.board.to_dict(),
            "intrinsics": {"K": vs.K.tolist(), "distortion": [0.0] * 5, "width": vs.width, "height": vs.height},
            "views": [{"image": f"{i:03d}.png", "T_base_flange": T.tolist()} for i, T in enumerate(vs.T_base_flange)]}))
        r = run("solve", folder, "--setup", "eye-to-hand", "--out", tmp_path / f"{name}.json", "--reach", "1.2")
        assert r.returncode == 0, r.stderr
        cal = Calibration.load(tmp_path / f"{name}.json")
        assert cal.solve["method"] in cal.solve["held_out_px"] and len(cal.solve["held_out_px"]) == 6
        assert cal.uncertainty["reach_m"] == 1.2 and cal.uncertainty["workspace_mm"] > cal.uncertainty["mm"] > 0
        assert f"method {cal.solve['method']}" in r.stdout and "uncertainty (leave-one-out)" in r.stdout
        mm, deg = pose_error(cal.T, vs.T_true)
        if name == "good":
            assert "warning" not in r.stderr and mm < 2.0 and deg < 0.15
        else:
            assert cal.warning() is not None and "warning: the calibration is uncertain by" in r.stderr
            assert "add views" in r.stderr
    r = run("solve", tmp_path / "good", "--setup", "eye-to-hand", "--out", tmp_path / "x.json", "--robot-mm", "0")
    assert r.returncode == 1 and "both 0" in r.stderr and not (tmp_path / "x.json").exists()
