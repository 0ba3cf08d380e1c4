"""dp3-collect end to end: scripted source (serial and parallel), resume and its refusals, kill -9, terminal keys
through a pseudo-terminal, browser hotkeys through headless Chromium, and bad input."""

from __future__ import annotations

import os
import pty
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dp3_toolkit.collect.teleop import HeldKeys
from dp3_toolkit.collect.terminal import decode
from dp3_toolkit.dataset.mcap_import import read_dp3_log
from dp3_toolkit.dataset.store import open_dataset
from dp3_toolkit.dataset.tools import validate

BIN = Path(sys.executable).parent
COLLECT = str(BIN / "dp3-collect")


def run(*args, timeout=300):
    return subprocess.run([COLLECT, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def refused_here(capsys, *args: str) -> str:
    """dp3-collect's entry point in this interpreter (no start-up of a new one) on input it must refuse: exit
    status 1 and one error line, which it returns."""
    from dp3_toolkit.collect.cli import main

    capsys.readouterr()
    assert main(list(args)) == 1, args
    err = capsys.readouterr().err
    assert err.count("dp3-collect: error:") == 1, (args, err)
    return err


def test_scripted_collection_end_to_end(tmp_path):
    out = tmp_path / "lift.zarr"
    r = run("--robot", "gripper", "--source", "scripted", "--episodes", "3", "--scenes", "sequential", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "saved 3 episodes" in r.stdout
    assert validate(out) == []
    ds = open_dataset(out)
    assert ds.n_episodes == 3 and all(e.success and e.source == "scripted" for e in ds.episodes())
    assert [e.seed for e in ds.episodes()] == [0, 1, 2]
    assert ds.attrs["robot"] == "gripper" and ds.attrs["task"] == "lift" and ds.attrs["num_points"] == 1024
    assert ds.data["point_cloud"].shape[1:] == (1024, 3) and ds.data["depth"].shape[1:] == (84, 84)
    assert ds.data["state"].shape[1] == 7 and len(ds.attrs["action_names"]) == 7
    assert np.array(ds.attrs["camera"]["intrinsics"]).shape == (3, 3) and "mujoco" in ds.attrs["software"]
    np.testing.assert_allclose(ds.episode(0)["timestamp"][:3], [0.0, 0.1, 0.2])
    # the raw session log beside the dataset holds the same frames
    (log,) = tmp_path.glob("lift.*.mcap")
    meta, episodes = read_dp3_log(log)
    assert len(episodes) == 3 and meta["task"] == "lift"
    np.testing.assert_array_equal(episodes[1]["frames"]["action"], ds.episode(1)["action"])
    # resume: appends, seeds continue
    r = run("--robot", "gripper", "--source", "scripted", "--episodes", "1", "--scenes", "sequential", "--out",
            str(out), "--no-mcap")
    assert r.returncode == 0, r.stderr
    ds = open_dataset(out)
    assert ds.n_episodes == 4 and ds.episode_info(3).seed == 3


def test_parallel_workers_write_the_same_dataset(tmp_path):
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    assert run("--source", "scripted", "--episodes", "3", "--out", str(a), "--no-mcap").returncode == 0
    r = run("--source", "scripted", "--episodes", "3", "--workers", "2", "--out", str(b), "--no-mcap")
    assert r.returncode == 0, r.stderr
    da, db = open_dataset(a), open_dataset(b)
    assert da.keys == db.keys and "timestamp" in da.keys
    for k in da.keys:  # timestamps too: they are control steps × period, not wall-clock time
        np.testing.assert_array_equal(da.load([k])[k], db.load([k])[k])


def test_noise_injected_demonstrations_record_the_experts_own_actions():
    """--expert-noise: the robot executes the expert's action plus a smooth TCP offset; the frame keeps the action
    the expert chose in the state it saw, so the data holds states off the expert's path and the way back."""
    from dp3_toolkit.collect.scripted import run_expert_episode
    from dp3_toolkit.collect.sim.tasks import make_task
    from dp3_toolkit.collect.sim.tasks.base import TaskConfig

    task = make_task("lift", "gripper", TaskConfig(render=False))
    clean = run_expert_episode(task, 3)
    noisy = run_expert_episode(task, 3, noise=0.01)
    again = run_expert_episode(task, 3, noise=0.01)
    for k in noisy.frames:  # reproducible from the seed
        np.testing.assert_array_equal(noisy.frames[k], again.frames[k])
    assert noisy.success
    n = min(len(clean.frames["action"]), len(noisy.frames["action"]))
    # the measured TCP leaves the expert's path (the executed offsets accumulate in the state) ...
    dev = np.linalg.norm(noisy.frames["state"][:n, :3] - clean.frames["state"][:n, :3], axis=1)
    assert 0.003 < dev[5:20].mean() < 0.03
    # ... and each recorded action is the expert's command in that state, not the executed one: replaying the
    # recorded actions from the same start without noise retraces the clean path
    task.reset(seed=3)
    for a in noisy.frames["action"][:10]:
        obs, *_ = task.step(a)
    replay = obs["agent_pos"][:3]
    assert np.linalg.norm(replay - clean.frames["state"][10, :3]) < np.linalg.norm(
        noisy.frames["state"][10, :3] - clean.frames["state"][10, :3])
    task.close()


def test_scripted_demonstrations_until_the_expert_is_done():
    """--scripted-until done records the expert's whole motion (it keeps lifting past the success threshold) and
    still marks the episode successful; 'success' stops at the instant the detector fires."""
    from dp3_toolkit.collect.scripted import run_expert_episode
    from dp3_toolkit.collect.sim.tasks import make_task
    from dp3_toolkit.collect.sim.tasks.base import TaskConfig

    short = make_task("lift", "gripper", TaskConfig(render=False, terminate_on_success=True))
    full = make_task("lift", "gripper", TaskConfig(render=False, terminate_on_success=False))
    a, b = run_expert_episode(short, 4), run_expert_episode(full, 4)
    assert a.success and b.success
    n = len(a.frames["action"])
    assert len(b.frames["action"]) > n + 5
    np.testing.assert_array_equal(a.frames["action"], b.frames["action"][:n])  # the same demonstration, longer
    assert b.frames["state"][-1, 2] > a.frames["state"][-1, 2] + 0.03  # it went on lifting
    short.close(), full.close()


def test_covering_scenes_spread_over_the_randomization(tmp_path):
    """--scenes cover: the chosen seeds' placements cover the task's randomization better than consecutive seeds
    (a new random scene lies closer, on average, to one of them), and the dataset records those seeds."""
    from dp3_toolkit.collect.scripted import covering_seeds
    from dp3_toolkit.collect.sim.tasks import make_task
    from dp3_toolkit.collect.sim.tasks.base import TaskConfig

    task = make_task("hand_lift", "allegro", TaskConfig(render=False))
    order = covering_seeds(task, 0, 10)
    assert sorted(order) == list(range(200))  # every candidate, the best-spread first
    pool = np.array([task.scene_vector(s) for s in range(2000, 2400)])  # new scenes, as an evaluation draws them
    assert pool.shape[1] == 2 and pool.min() >= 0 and pool.max() <= 1  # can x and y, within their ranges

    def gap(seeds):  # mean distance from a new scene to the nearest chosen one
        chosen = np.array([task.scene_vector(s) for s in seeds])
        return np.linalg.norm(pool[:, None] - chosen[None], axis=2).min(1).mean()

    for base in (0, 100000, 200000):
        assert gap(covering_seeds(task, base, 10)[:10]) < 0.9 * gap(range(base, base + 10)), base
    task.close()
    out = tmp_path / "cover.zarr"
    r = run("--source", "scripted", "--episodes", "3", "--out", str(out), "--no-mcap")  # cover is the default
    assert r.returncode == 0, r.stderr
    lift = make_task("lift", "gripper", TaskConfig(render=False))
    first = covering_seeds(lift, 0, 3)[:3]
    assert [e.seed for e in open_dataset(out).episodes()] == first
    # resume: the new episodes cover the range among themselves, from seeds after every seed already used
    r = run("--source", "scripted", "--episodes", "2", "--out", str(out), "--no-mcap")
    assert r.returncode == 0, r.stderr
    assert [e.seed for e in open_dataset(out).episodes()][3:] == covering_seeds(lift, max(first) + 1, 2)[:2]
    lift.close()


def test_spread_scenes_reach_the_ends_of_every_range(tmp_path):
    """--scenes spread: the chosen placements reach within 0.15 of both ends of every randomization range (the
    k-medoids of --scenes cover leave 0.18–0.25 uncovered on these pools) and cover new scenes almost as closely;
    the dataset records those seeds."""
    from dp3_toolkit.collect.scripted import covering_seeds, spread_seeds
    from dp3_toolkit.collect.sim.tasks import make_task
    from dp3_toolkit.collect.sim.tasks.base import TaskConfig

    for name, robot in (("lift", "gripper"), ("pour", "gripper")):
        task = make_task(name, robot, TaskConfig(render=False))
        new = np.array([task.scene_vector(s) for s in range(5000, 5400)])
        for base in (0, 200000):
            order = spread_seeds(task, base, 10)
            assert sorted(order) == list(range(base, base + 200))
            got = {}
            for how, seeds in (("cover", covering_seeds(task, base, 10)[:10]), ("spread", order[:10])):
                f = np.array([task.scene_vector(s) for s in seeds])
                got[how] = (np.maximum(f.min(0), 1 - f.max(0)).max(),  # the widest uncovered end of any range
                            np.linalg.norm(new[:, None] - f[None], axis=2).min(1).mean())
            assert got["spread"][0] <= 0.15 < got["cover"][0], (name, base, got)
            assert got["spread"][1] < 1.15 * got["cover"][1], (name, base, got)
        task.close()
    out = tmp_path / "spread.zarr"
    r = run("--source", "scripted", "--episodes", "2", "--scenes", "spread", "--out", str(out), "--no-mcap")
    assert r.returncode == 0, r.stderr
    lift = make_task("lift", "gripper", TaskConfig(render=False))
    assert [e.seed for e in open_dataset(out).episodes()] == spread_seeds(lift, 0, 2)[:2]
    lift.close()


def test_resume_with_another_robot_or_task_is_refused(tmp_path):
    out = tmp_path / "lift.zarr"
    assert run("--source", "scripted", "--episodes", "1", "--out", str(out), "--no-mcap").returncode == 0
    before = open_dataset(out).load()
    r = run("--robot", "allegro", "--source", "scripted", "--episodes", "1", "--out", str(out), "--no-mcap")
    assert r.returncode == 1
    assert "its robot is 'gripper' but the new data's is 'allegro'" in r.stderr and "Traceback" not in r.stderr
    r = run("--task", "pour", "--source", "scripted", "--episodes", "1", "--out", str(out), "--no-mcap")
    assert r.returncode == 1 and "its task is 'lift' but the new data's is 'pour'" in r.stderr
    after = open_dataset(out)
    assert after.n_episodes == 1
    for k, v in after.load().items():
        np.testing.assert_array_equal(v, before[k])


def test_kill_9_during_collection_then_resume(tmp_path):
    out = tmp_path / "pour.zarr"
    proc = subprocess.Popen([COLLECT, "--task", "pour", "--source", "scripted", "--episodes", "50", "--scenes",
                             "sequential", "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    n = 0
    while time.time() < deadline and n < 2:
        time.sleep(0.5)
        if (out / "meta" / "episode_ends" / ".zarray").exists():
            try:
                n = open_dataset(out).n_episodes
            except Exception:
                n = 0
    time.sleep(0.7)  # into the next episode
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ds = open_dataset(out)
    saved = ds.n_episodes
    assert saved >= 2
    assert all("corrupt" not in p and "NaN" not in p for p in validate(out))
    r = run("--task", "pour", "--source", "scripted", "--episodes", "1", "--scenes", "sequential", "--out", str(out),
            "--no-mcap")
    assert r.returncode == 0, r.stderr
    ds = open_dataset(out)
    assert ds.n_episodes == saved + 1 and validate(out) == []
    assert ds.episode_info(saved).seed == saved  # seeds continue after the last saved episode


def test_allegro_scripted_drill(tmp_path):
    out = tmp_path / "drill.zarr"
    r = run("--robot", "allegro", "--task", "drill", "--source", "scripted", "--episodes", "1", "--out", str(out),
            "--no-mcap", "--num-points", "512")
    assert r.returncode == 0, r.stderr
    ds = open_dataset(out)
    assert ds.data["state"].shape[1] == 22 and ds.data["point_cloud"].shape[1] == 512


def test_bad_input_gives_one_clear_error(tmp_path, capsys):
    cases = [
        (["--robot", "ur5"], "unknown robot 'ur5'"),
        (["--task", "stack"], "unknown task 'stack'"),
        (["--robot", "gripper", "--task", "drill"], "task 'drill' is for robot allegro, not 'gripper'"),
        (["--source", "scripted", "--episodes", "0"], "--episodes must be positive"),
        (["--source", "scripted", "--num-points", "0"], "positive integer"),
        (["--source", "scripted", "--width", "0"], "camera width must be a positive integer"),
    ]
    for args, msg in cases:
        assert msg in refused_here(capsys, *args, "--out", str(tmp_path / "x.zarr")), args
    hand_cases = [
        (["--robot", "allegro", "--hand-source", "kinect:0"], "unknown hand source 'kinect:0'"),
        (["--robot", "allegro", "--hand-source", f"file:{tmp_path / 'none.npz'}"], "does not exist"),
        (["--robot", "allegro", "--source", "scripted", "--hand-source", "webcam:0"], "needs --source hand"),
    ]
    for args, msg in hand_cases:
        assert msg in refused_here(capsys, *args, "--no-browser", "--out", str(tmp_path / "y.zarr")), args
        assert not (tmp_path / "y.zarr").exists()  # refused before anything was created
    (tmp_path / "notzarr").mkdir()
    (tmp_path / "notzarr" / "file.txt").write_text("hello")
    r = run("--source", "scripted", "--episodes", "1", "--out", str(tmp_path / "notzarr"))  # the console script
    assert r.returncode == 1 and "not a zarr dataset" in r.stderr and "Traceback" not in r.stderr
    assert (tmp_path / "notzarr" / "file.txt").read_text() == "hello"


def test_terminal_key_decoding_and_hold_semantics():
    assert decode(b"i\x1b[A\x1bOBj \r\x03\x1bq") == ["i", "up", "down", "j", "space", "enter", "ctrl-c", "esc", "q"]
    h = HeldKeys()
    assert h.press("i", now=0.0) is True  # first press: one step
    assert h.held(now=0.01) == set()
    assert h.press("i", now=0.5) is False  # auto-repeat after the OS delay
    assert h.held(now=0.55) == {"i"}
    assert h.press("i", now=0.53) is False
    assert h.held(now=0.6) == {"i"}
    assert h.held(now=0.8) == set()  # released: stops within 0.15 s


def _pty_session(args, script, settle=8.0):
    master, slave = pty.openpty()
    proc = subprocess.Popen([COLLECT, *args], stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    out = b""

    def pump(seconds):
        nonlocal out
        end = time.time() + seconds
        while time.time() < end:
            if select.select([master], [], [], 0.02)[0]:
                try:
                    out += os.read(master, 65536)
                except OSError:
                    return
    pump(settle)
    for item in script:
        if isinstance(item, float):
            pump(item)
        else:
            os.write(master, item)
    pump(1.0)
    rc = proc.wait(timeout=30)
    pump(0.2)
    os.close(master)
    return rc, out.decode(errors="replace")


def test_keyboard_teleop_through_a_pseudo_terminal(tmp_path):
    out = tmp_path / "teleop.zarr"
    hold_i = [b"i", 0.04] * 25  # holding I: the terminal repeats it
    script = [b"b", 0.3, *hold_i, 0.5, b"u", 0.3, b"\r", 1.0, b"b", 0.3, b"x", 0.3, b"\x1b"]
    rc, text = _pty_session(["--no-browser", "--keep-failures", "--out", str(out), "--no-mcap"], script)
    assert rc == 0, text
    assert "saved episode 0" in text and "saved 1 episodes" in text
    ds = open_dataset(out)
    assert ds.n_episodes == 1 and ds.episode_info(0).source == "keyboard" and not ds.episode_info(0).success
    state = ds.episode(0)["state"]
    dx = state[-1, 0] - state[0, 0]
    assert 0.06 < dx < 0.2  # ~1 s of holding at 0.1 m/s
    assert abs(state[-1, 1] - state[0, 1]) < 0.01
    assert state[-1, 2] - state[0, 2] > 0.005  # the single U tap moved up one step


def test_failed_teleop_episode_is_dropped_without_keep_failures(tmp_path):
    out = tmp_path / "drop.zarr"
    rc, text = _pty_session(["--no-browser", "--out", str(out), "--no-mcap"],
                            [b"b", 0.5, b"\r", 0.5, b"q"])
    assert rc == 0, text
    assert "failed the task's check: dropped" in text
    assert open_dataset(out).n_episodes == 0


@pytest.mark.skipif(not __import__("cdp").CHROMIUM, reason="chromium is not installed")
def test_browser_hotkeys_and_buttons_through_headless_chromium(tmp_path):
    from cdp import Browser

    out = tmp_path / "browser.zarr"
    proc = subprocess.Popen([COLLECT, "--keep-failures", "--out", str(out), "--no-mcap", "--port", "8231",
                             "--episodes", "1"], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    url = None
    for line in proc.stdout:
        if "browser view:" in line:
            url = line.split()[-1]
            break
    assert url
    browser = Browser(640, 400)  # a small window: SwiftShader draws every frame on the CPU
    try:
        browser.open(url, wait=60, until="Keys")
        shot = browser.screenshot()
        assert shot.std() > 5  # the page rendered something
        browser.key("B")
        time.sleep(0.5)
        for _ in range(12):
            browser.key("J")  # +y, repeated like a held key
            time.sleep(0.05)
        time.sleep(0.8)
        browser.key("enter")
        stdout, _ = proc.communicate(timeout=30)
    finally:
        browser.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stdout
    state = open_dataset(out).episode(0)["state"]
    assert state[-1, 1] - state[0, 1] > 0.04


def _landmark_file(path: Path, frames: int = 60) -> np.ndarray:
    """A synthetic operator: fingers closing smoothly, the wrist moving 6 cm toward the camera. Returns the poses."""
    from dp3_toolkit.collect.sim.robots.allegro import hand_xml
    from dp3_toolkit.retarget import HandRetargeter, save_landmarks
    from tests.hand_helpers import frames_from_poses

    hand = HandRetargeter(hand_xml())
    s = np.linspace(0, 1, frames)[:, None]
    open_q = np.clip(np.array([0.0, 0.1, 0.1, 0.1] * 3 + [0.6, 0.2, 0.2, 0.2]), hand.lower, hand.upper)
    closed_q = np.clip(np.array([0.0, 0.9, 0.8, 0.6] * 3 + [1.2, 0.6, 0.6, 0.5]), hand.lower, hand.upper)
    poses = open_q + s * (closed_q - open_q)
    wrist = np.array([[0.0, 0.0, 0.6]]) - s * np.array([[0.0, 0.0, 0.06]])
    save_landmarks(path, frames_from_poses(hand, poses, wrist_path=wrist))
    return poses


def test_hand_source_from_a_landmark_file_drives_the_allegro(tmp_path):
    poses = _landmark_file(tmp_path / "hand.npz")
    datasets = []
    for k in range(2):  # a recorded source is deterministic
        out = tmp_path / f"hand{k}.zarr"
        r = run("--robot", "allegro", "--hand-source", f"file:{tmp_path / 'hand.npz'}", "--no-browser",
                "--keep-failures", "--retarget", "vector", "--out", str(out))
        assert r.returncode == 0, r.stderr
        assert "retargeted 60 hand frames" in r.stdout
        assert validate(str(out)) == []
        datasets.append(open_dataset(out))
    ds = datasets[0]
    assert ds.n_episodes == 1 and ds.episodes()[0].source == "hand"
    arrays = ds.load(["action", "state"])
    a, st = arrays["action"], arrays["state"]
    assert 18 <= len(a) <= 21  # 2 s of source at 10 Hz
    np.testing.assert_array_equal(a, datasets[1].load(["action"])["action"])
    assert st[-1, 0] - st[0, 0] == pytest.approx(0.06, abs=0.01)  # the wrist's 6 cm toward the camera: forward
    assert np.abs(st[-1, 1:3] - st[0, 1:3]).max() < 0.01
    # the hand's joints follow the operator's fingers (the targets up to the filter's lag; measured ones within
    # what gravity and the position servos allow)
    assert np.abs(a[-1, 6:] - poses[-1]).mean() < 0.1
    assert np.abs(st[-1, 6:] - poses[-1]).mean() < 0.2


def test_hand_source_drives_a_gripper_wrist_to_tcp(tmp_path):
    """A gripper follows the wrist (no finger retargeting) and records the gripper layout."""
    _landmark_file(tmp_path / "hand.npz", frames=30)
    out = tmp_path / "g.zarr"
    r = run("--robot", "gripper", "--hand-source", f"file:{tmp_path / 'hand.npz'}", "--no-browser",
            "--keep-failures", "--out", str(out), "--no-mcap", "--num-points", "256")
    assert r.returncode == 0, r.stderr
    assert "retargeted 30 hand frames" in r.stdout
    ds = open_dataset(out)
    assert ds.n_episodes == 1 and ds.episodes()[0].source == "hand"
    a = ds.load(["action"])["action"]
    assert a.shape[1] == 7
    assert 0.02 < np.linalg.norm(a[-1, :3] - a[0, :3]) < 0.08  # the wrist moved 6 cm


def test_hand_driver_live_path_clutch_and_browser_status(tmp_path):
    """A live source (read on a thread) through LiveCollector with its browser view: status, clutch, holding."""
    from dp3_toolkit.collect.hand_teleop import HandDriver
    from dp3_toolkit.collect.live import LiveCollector
    from dp3_toolkit.collect.recording import dataset_metadata
    from dp3_toolkit.collect.sim.tasks import make_task
    from dp3_toolkit.collect.sim.tasks.base import TaskConfig
    from dp3_toolkit.dataset.store import DatasetWriter
    from dp3_toolkit.retarget import LandmarkFile

    _landmark_file(tmp_path / "hand.npz", frames=30)
    source = LandmarkFile(tmp_path / "hand.npz")
    source.live = True  # exercise the live path: frames are consumed as they arrive
    task = make_task("hand_lift", "allegro", TaskConfig(num_points=256))
    driver = HandDriver(task, source)
    writer = DatasetWriter.create(tmp_path / "live.zarr", dataset_metadata(task))
    lc = LiveCollector(task, writer, None, source="hand", port=0, driver=driver, out=lambda _m: None)
    try:
        assert not lc.autostart
        deadline = time.time() + 10
        while driver.frames_used < 30 and time.time() < deadline:
            lc.tick()
        assert driver.frames_used == 30 and driver.tracked
        assert "hand tracked" in lc.status_md.content and "clutch engaged" in lc.status_md.content
        lc.key("space")  # clutch released: the robot holds
        lc.tick()
        assert not driver.engaged and "clutch released" in lc.status_md.content
        before = lc.target.position.copy()
        lc.key("i")  # keyboard motion keys do nothing with a hand source
        lc.key("i")
        np.testing.assert_array_equal(lc.target.position, before)
        assert not lc.held.held()
    finally:
        lc.server.stop()
        driver.close()


def test_a_voxel_grid_is_recorded_in_the_processing_and_repeated_from_it(tmp_path):
    """--voxel-size puts a voxel grid between the crop and FPS: the dataset's processing record holds it, the stored
    clouds are that processing of the stored depth (dp3-dataset reprocess with the record gives them back), and the
    evaluation task rebuilt from the record (what dp3-eval and dp3-deploy run) voxelizes the same way."""
    from dp3_toolkit.dataset.cli import main as dataset_main
    from dp3_toolkit.dataset.pointcloud import processing_from_attrs
    from dp3_toolkit.policy.evaluate import make_eval_task

    out = tmp_path / "vox.zarr"
    r = run("--robot", "gripper", "--source", "scripted", "--episodes", "1", "--num-points", "256", "--voxel-size",
            "0.01", "--width", "128", "--height", "128", "--out", str(out), "--no-mcap")
    assert r.returncode == 0, r.stderr
    ds = open_dataset(out)
    proc = processing_from_attrs(ds.attrs)
    assert proc.voxel_size == 0.01 and proc.num_points == 256
    clouds = ds.data["point_cloud"][:]
    filled = (np.abs(clouds).sum(-1) > 0).sum(-1)
    assert filled.min() > 20 and filled.min() < 256  # 1 cm cells: fewer points than the 128×128 pixels gave
    re = tmp_path / "re.zarr"
    assert dataset_main(["reprocess", str(out), "-o", str(re)]) == 0
    np.testing.assert_array_equal(open_dataset(re).data["point_cloud"][:], clouds)
    task = make_eval_task(ds.attrs)
    assert task.pointcloud.config == proc
    task.close()
    bad = tmp_path / "bad.zarr"
    r = run("--robot", "gripper", "--source", "scripted", "--episodes", "1", "--voxel-size", "0", "--out", str(bad),
            "--no-mcap")
    assert r.returncode == 1 and "voxel_size must be positive" in r.stderr and not bad.exists()
