"""Several depth cameras, one cloud: the workcell's front and side cameras fused into ``point_cloud`` (each camera's
points in the base frame, processed together once), recorded with every camera's depth and pose, trained on and
evaluated with the same cameras (a task with other cameras is refused); `CameraRig` matches frames by timestamp,
catches a lagging camera up and refuses frames that stay too far apart."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dp3_toolkit.collect.errors import CameraSourceError, WorkcellError
from dp3_toolkit.collect.hardware.camera_rig import CameraRig
from dp3_toolkit.collect.hardware.camera_source import CameraFrame, CameraSource, fused_cloud
from dp3_toolkit.collect.sim.tasks import make_task
from dp3_toolkit.collect.sim.tasks.base import TaskConfig

BIN = Path(sys.executable).parent


def test_the_workcell_cameras_fuse_into_one_processed_cloud():
    task = make_task("drill", "allegro", TaskConfig(cameras=("front", "side"), num_points=512))
    try:
        obs, _ = task.reset(seed=3)
        assert obs["depth"].shape == obs["depth_side"].shape == (84, 84)
        assert obs["point_cloud"].shape == (512, 3)
        # the same cloud from the cameras' own frames through the fusion every real camera goes through
        frames = [CameraFrame(obs[k], c.intrinsics, 0.0, extrinsics=c.extrinsics(task.data))
                  for k, c in zip(("depth", "depth_side"), task.cameras)]
        np.testing.assert_array_equal(fused_cloud(frames, task.pointcloud), obs["point_cloud"])
        # the side camera sees what the front one does not: fused, more of the cloud is on the objects' left sides
        front = fused_cloud(frames[:1], task.pointcloud)
        assert not np.array_equal(front, obs["point_cloud"])
        meta = task.metadata()
        assert [c["name"] for c in meta["cameras"]] == ["front", "side"]
        assert meta["cameras"][1]["depth_key"] == "depth_side" and meta["camera"]["name"] == "front"
        assert not np.allclose(meta["cameras"][0]["extrinsics"], meta["cameras"][1]["extrinsics"])
    finally:
        task.close()
    with pytest.raises(WorkcellError, match="distinct names of the workcell's cameras"):
        TaskConfig(cameras=("front", "top"))
    with pytest.raises(WorkcellError, match="distinct names"):
        TaskConfig(cameras=("front", "front"))


def test_two_cameras_recorded_trained_and_evaluated_together(tmp_path):
    from dp3_toolkit.dataset.store import open_dataset
    from dp3_toolkit.dataset.tools import validate
    from dp3_toolkit.policy.cli import train_main
    from dp3_toolkit.policy.deploy import Policy
    from dp3_toolkit.policy.errors import DeploymentError
    from dp3_toolkit.policy.evaluate import check_task, make_eval_task

    out = tmp_path / "two.zarr"
    r = subprocess.run([str(BIN / "dp3-collect"), "--robot", "allegro", "--task", "drill", "--source", "scripted",
                        "--episodes", "1", "--num-points", "256", "--camera", "sim", "--camera", "sim:side", "--out",
                        str(out), "--no-mcap"], capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    ds = open_dataset(out)
    assert {"depth", "depth_side", "point_cloud"} <= set(ds.keys) and validate(out) == []
    assert ds.data["depth_side"].shape == ds.data["depth"].shape
    assert [c["name"] for c in ds.attrs["cameras"]] == ["front", "side"]
    assert "depth_side" in ds.attrs["observation_keys"]

    # the viewer: both cameras' frusta, and each camera's points alone beside the fused cloud
    import socket

    from dp3_toolkit.viewer.cli import serve

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server, viewer, _url = serve(str(out), port=port)
    try:
        assert {"/camera", "/camera_side"} <= set(server.scene._handle_from_node_name)
        assert tuple(viewer.points_dd.options) == ("fused", "front", "side")
        viewer.show_frame(5)
        fused = viewer.cloud.handle.points.copy()
        np.testing.assert_allclose(fused, ds.episode(0)["point_cloud"][5][: len(fused)])
        viewer.points_dd.value = "side"
        viewer.show_frame(5)
        side = viewer.cloud.handle.points.copy()
        assert not np.array_equal(side, fused)
        np.testing.assert_allclose(side, viewer.camera_cloud("side", 5)[: len(side)])
    finally:
        viewer.stop()
        server.stop()

    run = tmp_path / "run"
    assert train_main([str(out), "--out", str(run), "--steps", "2", "--batch-size", "8", "--eval-episodes", "0"]) == 0
    policy = Policy.load(run / "latest.pt", device="cpu")
    task = make_eval_task(policy.meta)
    try:
        assert [c.camera_name for c in task.cameras] == ["front", "side"]
        check_task(policy, task)
        obs, _ = task.reset(seed=1000)
        assert policy.step(obs).shape == (len(task.action_names),)  # the fused cloud is what the policy takes
    finally:
        task.close()
    # deployed on the in-process workcell: the same two cameras, matched by the rig, recorded with both depths
    from dp3_toolkit.policy.deploy_cli import main as deploy_main

    rec = tmp_path / "rollouts.zarr"
    assert deploy_main([str(run / "latest.pt"), "--robot", "sim", "--episodes", "1", "--max-steps", "3", "--record",
                        str(rec), "--no-browser", "--device", "cpu"]) == 0
    got = open_dataset(rec)
    assert {"depth", "depth_side", "camera_skew"} <= set(got.keys) and got.n_frames == 3
    assert [c["name"] for c in got.attrs["cameras"]] == ["front", "side"]
    assert float(np.max(got.load(["camera_skew"])["camera_skew"])) == 0.0  # rendered at the same instant
    one = make_task("drill", "allegro", TaskConfig(num_points=256, crop=task.crop))
    try:
        with pytest.raises(DeploymentError, match="fuses the clouds of camera.s. front; the training data fused "
                                                  "front, side"):
            check_task(policy, one)
    finally:
        one.close()


@pytest.mark.parametrize("cameras, message", [
    (["sim", "realsense"], "cannot be fused with a real one"),
    (["realsense:1", "realsense:2"], "several real cameras are fused through the robot interface"),
    (["sim", "sim:top"], "the workcell's cameras are sim:front, sim:side"),
])
def test_camera_combinations_that_cannot_be_recorded_are_one_error(tmp_path, cameras, message):
    out = tmp_path / "x.zarr"
    args = [a for c in cameras for a in ("--camera", c)]
    r = subprocess.run([str(BIN / "dp3-collect"), "--robot", "gripper", "--source", "scripted", "--episodes", "1",
                        *args, "--out", str(out)], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 1 and message in r.stderr and not out.exists(), r.stderr
    assert len([ln for ln in r.stderr.splitlines() if ln.startswith("dp3-collect: error:")]) == 1


class _Replay(CameraSource):
    """Frames at given timestamps (rendered depth), as a recording plays them back."""

    def __init__(self, depth: np.ndarray, K: np.ndarray, times: list[float]) -> None:
        self.info = {"kind": "replay"}
        self.frames = [CameraFrame(depth, K, t, index=i) for i, t in enumerate(times)]

    def _read(self):
        return self.frames.pop(0) if self.frames else None


def test_the_rig_matches_frames_by_timestamp_and_refuses_cameras_that_drift_apart():
    task = make_task("lift", "gripper", TaskConfig(cameras=("front", "side")))
    try:
        obs, _ = task.reset(seed=0)
        K = task.camera.intrinsics
    finally:
        task.close()
    d = obs["depth"]
    # in step: every read pairs the frames taken together
    rig = CameraRig([_Replay(d, K, [0.0, 0.1, 0.2]), _Replay(d, K, [0.01, 0.11, 0.21])], ["a", "b"])
    got = [rig.read() for _ in range(3)]
    assert [g.skew for g in got] == pytest.approx([0.01] * 3)
    assert rig.read() is None  # the recordings ended
    # b started 0.2 s late: a is read forward until its frame is within 50 ms of b's
    rig = CameraRig([_Replay(d, K, [0.0, 0.1, 0.2, 0.3]), _Replay(d, K, [0.21, 0.31])], ["a", "b"])
    first = rig.read()
    assert [f.timestamp for f in first.frames] == [0.2, 0.21] and first.skew == pytest.approx(0.01)
    assert [f.timestamp for f in rig.read().frames] == [0.3, 0.31]
    # b runs at a fifth of a's rate, 0.1 s behind: never within the limit, and the error says by how much
    rig = CameraRig([_Replay(d, K, [0.1 * i for i in range(100)]), _Replay(d, K, [0.5 * i + 0.05 for i in range(4)])],
                    ["front", "wrist"], max_skew=0.02, max_catch_up=5)
    with pytest.raises(CameraSourceError, match=r"stay \d+ ms apart after 5 reads .*front .*wrist .*limit is 20 ms"):
        rig.read()
    with pytest.raises(CameraSourceError, match="one name per camera"):
        CameraRig([_Replay(d, K, [0.0])], ["a", "b"])


def test_two_real_camera_recordings_fused_through_the_robot_interface(tmp_path, capsys):
    """Two RealSense recordings (written by pyrealsense2), each placed by its own calibration, beside the workcell
    behind the robot interface: the cloud is both cameras' points processed once, both depths are kept with the
    skew, and the metadata holds both cameras; dp3-collect refuses a second camera without its calibration."""
    from dp3_toolkit.collect.hardware.calibration import Calibration
    from dp3_toolkit.collect.hardware.cameras import open_camera
    from dp3_toolkit.collect.hardware.realsense import StreamIntrinsics
    from dp3_toolkit.collect.hardware.robot_io import SafeRobot, SafetyLimits
    from dp3_toolkit.collect.robot_task import RobotTask
    from dp3_toolkit.collect.sim import SimRobot
    from test_collect_camera import COLOR, calibration, camera_to_base, make_recording

    recs, cals, poses = [], [], [camera_to_base(), camera_to_base()]
    poses[1][:3, 3] += [0.0, 0.25, 0.05]  # the second camera 25 cm to the side
    for i in range(2):
        (tmp_path / str(i)).mkdir()
        recs.append(make_recording(tmp_path / str(i), 12))
        path = calibration(tmp_path / str(i), StreamIntrinsics.from_rs(COLOR).K)
        cal = Calibration.load(path)
        cal.T = poses[i]
        cals.append(cal.save(path))
    sources = [open_camera(f"realsense-file:{r}", p) for r, p in zip(recs, poses)]
    task = make_task("lift", "gripper", TaskConfig(render=False))
    robot = SafeRobot(SimRobot.from_task(task), SafetyLimits(workspace=(task.crop.low, task.crop.high), period=0.1))
    loaded = [Calibration.load(c) for c in cals]
    rt = RobotTask("lift", robot, sources, crop=task.crop, num_points=128, robot_name="gripper",
                   extrinsics=[None, None], camera_spec=[f"realsense-file:{r}" for r in recs], calibration=loaded,
                   calibration_path=[str(c) for c in cals])
    try:
        obs = rt.observe()
        assert obs["depth"].shape == obs["depth_cam1"].shape and obs["point_cloud"].shape == (128, 3)
        assert 0.0 <= float(obs["camera_skew"]) <= 0.05
        with open_camera(f"realsense-file:{recs[0]}", poses[0]) as a, open_camera(f"realsense-file:{recs[1]}",
                                                                                 poses[1]) as b:
            np.testing.assert_array_equal(fused_cloud([a.read(), b.read()], rt.pointcloud), obs["point_cloud"])
        meta = rt.metadata()
        assert [c["name"] for c in meta["cameras"]] == ["cam0", "cam1"]
        assert [c["depth_key"] for c in meta["cameras"]] == ["depth", "depth_cam1"]
        np.testing.assert_allclose(meta["cameras"][1]["extrinsics"], poses[1])
        assert meta["cameras"][1]["device"] == "realsense:123456789012"
    finally:
        rt.close()
        task.close()
    from test_collect import refused_here

    out = tmp_path / "x.zarr"
    assert "2 real cameras need 2 --calibration files" in refused_here(
        capsys, "--robot", "sim", "--camera", f"realsense-file:{recs[0]}", "--camera", f"realsense-file:{recs[1]}",
        "--calibration", str(cals[0]), "--out", str(out))
    assert not out.exists()


def test_a_policy_trained_on_two_real_cameras_is_deployed_with_both(tmp_path, capsys):
    """Two RealSense recordings (two serials), each placed by its own calibration: a demonstration recorded from a
    SpaceMouse stream through the robot interface, a policy trained on it, and dp3-deploy with both cameras again —
    each frame's cloud is both cameras' points processed once, both depths and the skew are recorded with the
    cameras that watched; one camera, a missing calibration, the cameras swapped or the workcell's simulated camera
    in their place are refused."""
    from device_helpers import COMPACT, button_report, device_to_raw, spacemouse_reports
    from dp3_toolkit.collect.hardware.calibration import Calibration
    from dp3_toolkit.collect.hardware.cameras import open_camera
    from dp3_toolkit.collect.hardware.device_stream import write_stream
    from dp3_toolkit.collect.hardware.realsense import StreamIntrinsics
    from dp3_toolkit.dataset.pointcloud import PointCloudProcessor, processing_from_attrs
    from dp3_toolkit.dataset.store import open_dataset
    from test_collect_camera import COLOR, calibration, camera_to_base, make_recording

    serials, poses, recs, cals = ["111111111111", "222222222222"], [camera_to_base(), camera_to_base()], [], []
    poses[1][:3, 3] += [0.0, 0.25, 0.05]
    for i in range(2):
        (tmp_path / str(i)).mkdir()
        recs.append(make_recording(tmp_path / str(i), 130, serial=serials[i]))
        path = calibration(tmp_path / str(i), StreamIntrinsics.from_rs(COLOR).K)
        cal = Calibration.load(path)
        cal.T = poses[i]
        cals.append(str(cal.save(path)))
    cams = [a for r, c in zip(recs, cals) for a in ("--camera", f"realsense-file:{r}")]
    calib = [a for c in cals for a in ("--calibration", c)]
    entries: list = [(0.0, button_report({"right"})), (0.05, button_report(set()))]  # start
    for k in range(120):
        entries += [(0.2 + 0.01 * k, r) for r in spacemouse_reports(device_to_raw([0, 0.5, 0, 0, 0, 0]))]
    entries += [(1.5, r) for r in spacemouse_reports(np.zeros(6))]
    entries += [(2.0, button_report({"right"})), (2.05, button_report(set()))]  # save
    stream = write_stream(tmp_path / "demo.jsonl", COMPACT, entries)
    demo = tmp_path / "demo.zarr"
    r = subprocess.run([str(BIN / "dp3-collect"), "--robot", "sim:gripper", "--source", "spacemouse", "--device",
                        f"file:{stream}", *cams, *calib, "--num-points", "128", "--keep-failures", "--no-browser",
                        "--no-mcap", "--out", str(demo)], capture_output=True, text=True, timeout=300,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stdout + r.stderr
    ds = open_dataset(demo)
    assert [c["device"] for c in ds.attrs["cameras"]] == [f"realsense:{s}" for s in serials]
    run = tmp_path / "run"
    from dp3_toolkit.policy.cli import train_main
    from dp3_toolkit.policy.deploy_cli import main as deploy_main

    # training and deployment in this process (test_train and test_deploy run their console scripts)
    assert train_main([str(demo), "--out", str(run), "--steps", "2", "--batch-size", "8", "--eval-episodes", "0",
                       "--device", "cpu"]) == 0
    out = tmp_path / "rollouts.zarr"
    assert deploy_main([str(run / "latest.pt"), "--robot", "sim", "--episodes", "1", "--max-steps", "6",
                        "--no-browser", "--device", "cpu", *cams, *calib, "--record", str(out)]) == 0, \
        capsys.readouterr().err
    capsys.readouterr()
    got = open_dataset(out)
    ep = got.episode(0)
    assert len(ep["action"]) == 6 and ep["depth_cam1"].shape == ep["depth"].shape and (ep["camera_skew"] <= 0.05).all()
    assert [c["device"] for c in got.attrs["cameras"]] == [f"realsense:{s}" for s in serials]
    assert [c["depth_key"] for c in got.attrs["cameras"]] == ["depth", "depth_cam1"]
    np.testing.assert_allclose(got.attrs["cameras"][1]["extrinsics"], poses[1])
    proc = PointCloudProcessor(processing_from_attrs(ds.attrs))
    with open_camera(f"realsense-file:{recs[0]}", poses[0]) as a, open_camera(f"realsense-file:{recs[1]}",
                                                                             poses[1]) as b:
        for i in range(6):
            fa, fb = a.read(), b.read()
            np.testing.assert_array_equal(ep["depth_cam1"][i], fb.depth)
            np.testing.assert_array_equal(ep["point_cloud"][i], fused_cloud([fa, fb], proc))
    # what the policy was not trained on is refused before the robot moves, one error each
    for args, message in (((*cams[:2], "--calibration", cals[0]), "trained on the fused clouds of 2 camera(s)"),
                          ((*cams, "--calibration", cals[0]), "needs 2 --calibration files"),
                          ((*cams[2:], *cams[:2], *calib[2:], *calib[:2]), "another order than the training data's"),
                          ((), "trained on the real camera(s) realsense:111111111111, realsense:222222222222")):
        assert deploy_main([str(run / "latest.pt"), "--robot", "sim", "--no-browser", "--device", "cpu",
                            *args]) == 1
        err = capsys.readouterr().err
        assert message in err and err.count("error:") == 1, err
