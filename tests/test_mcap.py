"""MCAP: our collection log round trip, and ROS 2 bags (real CDR, generated here) imported into datasets."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import META, episode
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer
from ros2_msgs import header, msgdef

from dp3_toolkit import collect
from dp3_toolkit.dataset.mcap_import import McapImportError, TopicMap, import_dp3_log, import_ros2, read_dp3_log
from dp3_toolkit.dataset.mcap_log import SCHEMAS, McapLogger
from dp3_toolkit.dataset.pointcloud import CropBox
from dp3_toolkit.dataset.store import DatasetWriter, open_dataset
from dp3_toolkit.dataset.tools import export_mcap


def test_logger_writes_foxglove_schemas_and_round_trips(tmp_path):
    log = tmp_path / "session.mcap"
    eps = [episode(0, 8), episode(1, 5)]
    with McapLogger(log, {"robot": "gripper", "task": "lift", "control_hz": 10.0}) as m:
        t = 0.0
        for i, ep in enumerate(eps + [episode(2, 4)]):
            m.log_event(t, "start", i, seed=i)
            m.log_calibration(t, np.eye(3), 16, 12)
            for f in range(len(ep["state"])):
                m.log_depth(t, ep["depth"][f])
                m.log_rgb(t, ep["img"][f])
                m.log_point_cloud(t, ep["point_cloud"][f])
                m.log_joint_state(t, [f"j{k}" for k in range(9)], ep["joint_pos"][f], ep["joint_pos"][f] * 0)
                m.log_vector("/robot/state", t, [], ep["state"][f])
                m.log_vector("/robot/action", t, [], ep["action"][f])
                m.log_transform(t, "world", "camera", np.eye(4))
                m.log_hand_landmarks(t, np.zeros((21, 3)))
                t += 0.1
            m.log_event(t, "discard" if i == 2 else "save", i, seed=i, success=True)
    with open(log, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert {"foxglove.RawImage", "foxglove.PointCloud", "foxglove.FrameTransform"} <= set(schemas)
    assert set(schemas.values()) == {"jsonschema"} and set(schemas) <= set(SCHEMAS)
    assert {c.topic for c in summary.channels.values()} >= {"/camera/depth", "/camera/points", "/robot/action"}
    meta, got = read_dp3_log(log)
    assert meta["robot"] == "gripper" and len(got) == 2  # the discarded episode is not imported
    for ep, g in zip(eps, got):
        for k in ("point_cloud", "depth", "state", "action", "img", "joint_pos"):
            np.testing.assert_array_equal(g["frames"][k], ep[k])
    out = tmp_path / "from_log.zarr"
    assert import_dp3_log(log, out) == 2
    assert open_dataset(out).episode_info(1).seed == 1


def test_dataset_export_and_import_mcap_round_trip(tmp_path):
    src = tmp_path / "src.zarr"
    w = DatasetWriter.create(src, META)
    for s in range(3):
        w.add_episode(episode(s, 6 + s), seed=s, success=s != 1)
    export_mcap(src, tmp_path / "x.mcap")
    import_dp3_log(tmp_path / "x.mcap", tmp_path / "back.zarr")
    a, b = open_dataset(src), open_dataset(tmp_path / "back.zarr")
    assert b.n_episodes == 3 and [e.success for e in b.episodes()] == [True, False, True]
    for k in ("point_cloud", "depth", "img", "state", "action"):
        np.testing.assert_array_equal(a.load([k])[k], b.load([k])[k])
    np.testing.assert_allclose(b.episode(2)["timestamp"], np.arange(8) / 10.0)


def _sim_bag(path, steps=12, with_cloud=True):
    """A ROS 2 bag recorded from the simulated lift task: 16UC1 depth + CameraInfo at 30 Hz, PointCloud2 (camera
    frame), JointState at 100 Hz, the commanded action as Float64MultiArray at 10 Hz."""
    task = collect.make_task("lift", "gripper", collect.TaskConfig(camera=collect.CameraConfig(64, 48)))
    task.reset(seed=0)
    expert = task.make_expert()
    expert.reset()
    cam = task.camera
    k = cam.intrinsics
    ext = cam.extrinsics(task.data)
    names = list(task.robot.roles.arm_joints) + list(task.robot.roles.tool_joints)
    truth = []
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        s_img = w.register_msgdef("sensor_msgs/msg/Image", msgdef("sensor_msgs/Image"))
        s_info = w.register_msgdef("sensor_msgs/msg/CameraInfo", msgdef("sensor_msgs/CameraInfo"))
        s_pc = w.register_msgdef("sensor_msgs/msg/PointCloud2", msgdef("sensor_msgs/PointCloud2"))
        s_js = w.register_msgdef("sensor_msgs/msg/JointState", msgdef("sensor_msgs/JointState"))
        s_act = w.register_msgdef("std_msgs/msg/Float64MultiArray", msgdef("std_msgs/Float64MultiArray"))
        t0 = 1_700_000_000_000_000_000
        for step in range(steps):
            action = expert.act()
            base = t0 + step * 100_000_000
            w.write_message("/cmd", s_act, {"layout": {"dim": [], "data_offset": 0}, "data": action.tolist()},
                            log_time=base, publish_time=base)
            obs, *_ = task.step(action)
            truth.append({"state": obs["joint_pos"], "action": action, "depth": obs["depth"]})
            for sub in range(10):  # joint states at 100 Hz
                ts = base + sub * 10_000_000
                w.write_message("/joint_states", s_js, {"header": header(ts), "name": names,
                                                        "position": obs["joint_pos"].astype(float).tolist(),
                                                        "velocity": [], "effort": []}, log_time=ts, publish_time=ts)
            for sub in range(3):  # camera at 30 Hz
                ts = base + sub * 33_333_333
                mm = np.round(obs["depth"] * 1000).astype("<u2")
                w.write_message("/camera/depth/image_raw", s_img, {
                    "header": header(ts, "camera"), "height": mm.shape[0], "width": mm.shape[1],
                    "encoding": "16UC1", "is_bigendian": 0, "step": 2 * mm.shape[1],
                    "data": mm.tobytes()}, log_time=ts, publish_time=ts)
                w.write_message("/camera/depth/camera_info", s_info, {
                    "header": header(ts, "camera"), "height": 48, "width": 64, "distortion_model": "plumb_bob",
                    "d": [0.0] * 5, "k": k.reshape(-1).tolist(), "r": np.eye(3).reshape(-1).tolist(),
                    "p": np.c_[k, np.zeros(3)].reshape(-1).tolist(), "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}},
                    log_time=ts, publish_time=ts)
                if with_cloud:
                    pts, valid = cam.backproject(obs["depth"], ext)
                    cam_pts = ((pts[valid] - ext[:3, 3]) @ ext[:3, :3]).astype("<f4")
                    fields = [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate("xyz")]
                    w.write_message("/camera/points", s_pc, {
                        "header": header(ts, "camera"), "height": 1, "width": len(cam_pts), "fields": fields,
                        "is_bigendian": False, "point_step": 12, "row_step": 12 * len(cam_pts),
                        "data": cam_pts.tobytes(), "is_dense": True}, log_time=ts, publish_time=ts)
        w.finish()
    task.close()
    return truth, ext, task.crop


@pytest.mark.parametrize("with_cloud", [True, False])
def test_ros2_bag_import_resamples_to_the_control_rate(tmp_path, with_cloud):
    bag = tmp_path / "robot.mcap"
    truth, ext, crop = _sim_bag(bag, with_cloud=with_cloud)
    topics = {"depth": "/camera/depth/image_raw", "camera_info": "/camera/depth/camera_info",
              "joint_states": "/joint_states", "action": "/cmd"}
    if with_cloud:
        topics["point_cloud"] = "/camera/points"
    mapping = TopicMap(topics=topics, control_hz=10.0, num_points=256, crop=crop,
                       camera_extrinsics=ext.tolist(), robot="gripper", task="lift")
    out = tmp_path / "bag.zarr"
    assert import_ros2([bag, bag], out, mapping) == 2
    ds = open_dataset(out)
    ep = ds.episode(0)
    n = len(ep["action"])
    assert n == len(truth) - 1 or n == len(truth)  # the grid spans the overlap of all streams at 10 Hz
    np.testing.assert_allclose(ep["timestamp"], np.arange(n) / 10.0)
    # Zero-order hold at 10 Hz lines up with each control step's messages.
    for i in range(n):
        np.testing.assert_allclose(ep["action"][i], truth[i]["action"], atol=1e-6)
        np.testing.assert_allclose(ep["state"][i], truth[i]["state"], atol=1e-6)
        np.testing.assert_allclose(ep["depth"][i], np.round(truth[i]["depth"] * 1000) / 1000, atol=1e-6)
    assert ep["point_cloud"].shape == (n, 256, 3)
    real = ep["point_cloud"][-1][np.abs(ep["point_cloud"][-1]).sum(1) > 0]
    assert len(real) > 20 and (real[:, 2] > crop.low[2] - 1e-6).all()
    assert ds.attrs["state_names"][0] == "joint1" and len(ds.attrs["action_names"]) == 7
    assert np.array(ds.attrs["camera"]["intrinsics"]).shape == (3, 3)


def test_ros2_import_refuses_missing_topics_and_leaves_nothing(tmp_path):
    bag = tmp_path / "robot.mcap"
    _sim_bag(bag, steps=2, with_cloud=False)
    out = tmp_path / "none.zarr"
    mapping = TopicMap(topics={"depth": "/nope/depth", "camera_info": "/nope/info", "joint_states": "/nope/js",
                               "action": "/nope/cmd"})
    with pytest.raises(McapImportError, match="none of the mapped topics"):
        import_ros2([bag], out, mapping)
    assert not out.exists()
    mapping = TopicMap(topics={"depth": "/camera/depth/image_raw", "camera_info": "/camera/depth/camera_info",
                               "joint_states": "/joint_states", "action": "/missing"})
    with pytest.raises(McapImportError, match="no messages on '/missing' \\(field action\\)"):
        import_ros2([bag], out, mapping)
    assert not out.exists()
    with pytest.raises(McapImportError, match="unknown field"):
        TopicMap.from_pairs(["colour=/rgb"])
    with pytest.raises(McapImportError, match="FIELD=/topic"):
        TopicMap.from_pairs(["depth"])
    with pytest.raises(McapImportError, match="cannot open"):
        import_ros2([tmp_path / "missing.mcap"], out, mapping)


def test_topic_map_from_yaml_file(tmp_path):
    f = tmp_path / "map.yaml"
    f.write_text("topics:\n  depth: /d\n  camera_info: /i\n  joint_states: /js\n  action: /a\ncontrol_hz: 15\n"
                 "num_points: 512\ncrop: [[0, 0, 0], [1, 1, 1]]\njoints: [j1, j2]\n")
    m = TopicMap.from_file(f)
    assert m.control_hz == 15 and m.num_points == 512 and m.joints == ["j1", "j2"]
    assert m.crop == CropBox((0, 0, 0), (1, 1, 1)) and m.topics["action"] == "/a"
