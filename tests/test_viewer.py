"""dp3-view: the real server on a real recorded dataset (server-side scene and GUI state, hotkeys), a headless
Chromium screenshot with pixel checks, official-layout datasets, and bad input."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_store import _official_store

from dp3_toolkit.dataset.store import DatasetWriter
from dp3_toolkit.viewer.cli import ViewerError, serve

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("view") / "lift.zarr"
    r = subprocess.run([str(BIN / "dp3-collect"), "--source", "scripted", "--episodes", "2", "--out", str(out),
                        "--no-mcap", "--rgb"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _nodes(server):
    return set(server.scene._handle_from_node_name)


def test_server_side_scene_and_navigation(recorded):
    server, viewer, url = serve(str(recorded), port=_port())
    try:
        nodes = _nodes(server)
        assert {"/cloud", "/crop_box", "/camera"} <= nodes
        assert any(n.startswith("/robot/body") for n in nodes)  # the robot, drawn from its MuJoCo model
        assert viewer.ds.n_episodes == 2 and len(viewer.labels) == 2
        assert viewer.labels[0].startswith("0 · ") and "ok" in viewer.labels[0]
        n0 = viewer.cloud.count
        assert n0 > 20 and viewer.cloud.handle.points.shape == (n0, 3)
        pts = viewer.ds.episode(0)["point_cloud"][0]
        assert n0 == int((np.abs(pts).sum(1) > 0).sum())  # padding is not drawn
        # slider moves the frame, and the robot follows the recorded joints
        hand_before = np.array(viewer.robot_view.frames[max(viewer.robot_view.frames)].position)
        viewer.frame_slider.value = 20
        viewer.show_frame(int(viewer.frame_slider.value))
        assert viewer.frame_index == 20 and "frame 21/" in viewer.info_md.content
        hand_after = np.array(viewer.robot_view.frames[max(viewer.robot_view.frames)].position)
        assert np.linalg.norm(hand_after - hand_before) > 0.02
        viewer.step_frame(1)
        assert viewer.frame_index == 21 and viewer.frame_slider.value == 21
        viewer.step_episode(1)
        assert viewer.episode_index == 1 and viewer.frame_index == 0 and viewer.episode_dd.value == viewer.labels[1]
        handle, names = viewer.plots["action"]
        assert len(names) == 7 and len(handle.data) == 1 + 7 + 1 and len(handle.data[0]) == viewer.length
        # the time axis is the episode's seconds (frame k at k / control_hz), not a calendar date
        np.testing.assert_allclose(handle.data[0], np.arange(viewer.length) / 10.0, atol=1e-9)
        assert handle.scales["x"]["time"] is False and handle.axes[0]["label"] == "time (s)"
        viewer.toggle_play()
        time.sleep(0.5)
        assert viewer.frame_index > 0  # playback advances
        viewer.toggle_play()
        assert viewer.depth_img.image.shape == (84, 84, 3) and viewer.rgb_img.image.shape == (84, 84, 3)
    finally:
        viewer.stop()
        server.stop()


@pytest.mark.skipif(not __import__("cdp").CHROMIUM, reason="chromium is not installed")
def test_page_renders_cloud_and_panel_in_headless_chromium(recorded, tmp_path):
    from cdp import Browser

    server, viewer, url = serve(str(recorded), port=_port())
    browser = Browser()
    try:
        viewer.point_size.value = 0.02
        viewer.show_robot.value = False
        viewer._set_visibility()
        browser.open(url, wait=60, until="Keys")
        for _ in range(3):
            browser.key("N")
            time.sleep(0.3)
        time.sleep(1.0)
        assert viewer.frame_index == 3  # browser hotkeys reached the server
        browser.key("K")
        time.sleep(1.0)
        assert viewer.episode_index == 1
        shot = browser.screenshot()
        from PIL import Image

        Image.fromarray(shot).save(tmp_path / "viewer.png")
        h, w, _ = shot.shape
        canvas, panel = shot[:, : int(w * 0.7)], shot[:, int(w * 0.75):]
        # the cloud: height-coloured points (dark purple to yellow) drawn on the WebGL canvas
        r, g, b = (canvas[..., i].astype(int) for i in range(3))
        purple = (b > r + 20) & (b > g + 20) & (r > 40)
        assert purple.sum() > 30, purple.sum()
        # the GUI panel is populated: plenty of non-white pixels (text, slider, plots, depth image)
        assert (panel.min(axis=2) < 200).mean() > 0.05
    finally:
        browser.close()
        viewer.stop()
        server.stop()


def test_policy_plans_are_drawn_beside_the_recorded_actions(recorded, tmp_path):
    """--policy CHECKPOINT: the chunk planned at the current frame (from the same observation window deployment
    builds) in 3-D and in the action plot; a rollout recorded by dp3-eval --record shows its executed chunks."""
    from dp3_toolkit.dataset.store import open_dataset
    from dp3_toolkit.policy.deploy import Policy
    from dp3_toolkit.policy.train import TrainConfig, train

    train(str(recorded), tmp_path / "run", cfg=TrainConfig(target_steps=2, batch_size=16, eval_episodes=0,
                                                         device="cpu"), progress=False)
    ckpt = tmp_path / "run" / "latest.pt"
    server, viewer, url = serve(str(recorded), port=_port(), policy=str(ckpt))
    try:
        assert {"/plan/planned", "/plan/recorded"} <= _nodes(server)
        viewer.show_frame(5)
        ep = open_dataset(recorded).episode(0)
        ref = Policy.load(ckpt, device="cpu")
        ref.reset()
        ref.seed(0)
        for s in (4, 5):
            ref.observe({"point_cloud": ep["point_cloud"][s], "agent_pos": ep["state"][s]})
        ref.plan()
        np.testing.assert_allclose(viewer.last_plan, ref.last_plan, atol=1e-6)  # the window of frames 4 and 5
        np.testing.assert_allclose(viewer.plan_path.points[:, 0], ref.last_plan[:-1, :3], atol=1e-6)
        np.testing.assert_allclose(viewer.recorded_path.points[:, 0], ep["action"][4:7, :3], atol=1e-6)
        handle, names = viewer.plots["action"]
        planned = np.asarray(handle.data[1 + len(names) + 1])  # "planned ee_x"
        assert np.isnan(planned[:4]).all() and not np.isnan(planned[4:8]).any() and np.isnan(planned[8:]).all()
        np.testing.assert_allclose(planned[4:8], ref.last_plan[:, 0], atol=1e-6)
    finally:
        viewer.stop()
        server.stop()
    with pytest.raises(ViewerError, match="--policy"):
        serve(str(_official(tmp_path)), port=_port(), policy=str(ckpt))
    # a recorded rollout: the chunk in effect at each frame comes from data/plan
    rec = tmp_path / "rollouts.zarr"
    r = subprocess.run([str(BIN / "dp3-eval"), str(ckpt), "--episodes", "1", "--record", str(rec), "--device", "cpu"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    ds = open_dataset(rec)
    assert ds.n_episodes == 1 and ds.episode_info(0).source == "policy" and ds.episode_info(0).seed == 0
    plans, index = ds.episode(0)["plan"], ds.episode(0)["plan_index"]
    assert index[:7].tolist() == [0, 1, 2, 0, 1, 2, 0] and plans.shape[1:] == (4, 7)
    assert (plans[1] == plans[0]).all() and not (plans[3] == plans[0]).all()  # one chunk per Ta = 3 steps
    # the executed action of step k is entry To − 1 + plan_index of the chunk in effect
    acts = ds.episode(0)["action"]
    np.testing.assert_allclose(acts[:6], plans[np.arange(6), 1 + index[:6]], atol=1e-6)
    server, viewer, url = serve(str(rec), port=_port())
    try:
        viewer.show_frame(4)  # planned at frame 3: values for frames 2..5
        np.testing.assert_allclose(viewer.last_plan, plans[3], atol=1e-6)
        handle, names = viewer.plots["action"]
        planned = np.asarray(handle.data[1 + len(names) + 1])
        assert not np.isnan(planned[2:6]).any() and np.isnan(planned[6:]).all()
    finally:
        viewer.stop()
        server.stop()


def test_official_layout_dataset_opens_with_defaults(tmp_path):
    path = tmp_path / "realdex.zarr"
    _official_store(path, with_img=True)
    server, viewer, url = serve(str(path), port=_port())
    try:
        assert viewer.robot_view is None and viewer.crop_box is None and viewer.frustum is None
        assert viewer.cloud.count == 1024 and "rgb" in viewer.color.options
        viewer.color.value = "rgb"
        viewer._set_color()
        assert viewer.cloud.handle.colors.shape == (1024, 3)
        assert len(viewer.plots["state"][1]) == 22
    finally:
        viewer.stop()
        server.stop()


def test_bad_input(tmp_path):
    view = str(BIN / "dp3-view")
    r = subprocess.run([view, str(tmp_path / "missing.zarr")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no such file or directory" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "plain").mkdir()
    r = subprocess.run([view, str(tmp_path / "plain")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "not a" in r.stderr
    empty = tmp_path / "empty.zarr"
    DatasetWriter.create(empty, {"robot": "gripper"})
    r = subprocess.run([view, str(empty)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "has no episodes" in r.stderr
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ViewerError, match=f"port {port} on 127.0.0.1 is in use"):
            serve(str(_official(tmp_path)), port=port)


def _official(tmp_path):
    path = tmp_path / "o.zarr"
    _official_store(path, with_img=False)
    return path


def test_crop_box_is_edited_over_the_uncropped_depth_and_written_to_a_copy(recorded):
    from dp3_toolkit.dataset.store import open_dataset

    server, viewer, _ = serve(str(recorded), port=_port())
    try:
        assert viewer.can_edit_crop and len(viewer.crop_inputs) == 6
        before = np.array(viewer.crop_box.points)
        viewer.show_raw.value = True
        viewer._show_raw()
        n_raw = len(viewer.raw_cloud.points)
        assert viewer.raw_cloud.visible and n_raw > 3 * viewer.cloud.count  # table and floor too, not only the crop
        inside = int(viewer.crop_md.content.split(", ")[1].split()[0])
        viewer.set_crop(1, 2, 0.03)  # lower the top face to 3 cm: the cube's upper half is cut away
        assert not np.allclose(np.array(viewer.crop_box.points), before)
        assert np.isclose(np.array(viewer.crop_box.points)[..., 2].max(), 0.03)
        assert int(viewer.crop_md.content.split(", ")[1].split()[0]) < inside
        out = viewer.write_crop()
        assert out.endswith("lift.crop1.zarr") and "wrote" in viewer.crop_md.content
        new, old = open_dataset(out), open_dataset(recorded)
        assert new.attrs["crop_box"][1][2] == 0.03 and old.attrs["crop_box"][1][2] != 0.03  # the original unchanged
        pts = new.episode(0)["point_cloud"][0]
        real = pts[np.abs(pts).sum(1) > 0]
        assert len(real) > 10 and real[:, 2].max() <= 0.03 + 1e-6
        np.testing.assert_array_equal(new.episode(0)["action"], old.episode(0)["action"])
        assert viewer.write_crop().endswith("lift.crop2.zarr")  # never overwrites
    finally:
        viewer.stop()
        server.stop()
