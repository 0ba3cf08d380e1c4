"""dp3-deploy and the robot loop: on the caller-stepped simulated robot the loop plans exactly the actions dp3-eval
does on the same scene (same clouds, same states, same chunks); the command records rollouts that dp3-view can
browse and reports per-stage latency and rate; a robot whose tool does not match the checkpoint, a real robot
without a real camera, a camera without calibration or with other intrinsics are refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dp3_toolkit.collect.hardware.calibration import Calibration, CharucoBoard
from dp3_toolkit.collect.recording import EpisodeBuffer
from dp3_toolkit.collect.sim import SimRobot
from dp3_toolkit.collect.sim.tasks import TaskConfig
from dp3_toolkit.dataset.store import open_dataset
from dp3_toolkit.policy.deploy import Policy
from dp3_toolkit.policy.errors import DeploymentError
from dp3_toolkit.policy.evaluate import make_eval_task, rollout
from dp3_toolkit.policy.robot_loop import RobotRunner

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def checkpoint(lift_run):
    return lift_run[1]


def test_robot_loop_plans_what_dp3_eval_plans(checkpoint):
    policy = Policy.load(checkpoint, device="cpu")
    seed = 1004
    task = make_eval_task(policy.meta)
    buf = EpisodeBuffer()
    ok, n = rollout(policy, task, seed, record=buf)
    expected = buf.arrays()
    robot = SimRobot.from_task(make_eval_task(policy.meta), seed=seed)
    runner = RobotRunner(policy, robot, robot.camera(), robot.task.home_rotation, tick=robot.tick)
    out = runner.run_episode(robot.task.max_steps, done=robot.task.is_success, record=True, seed=seed)
    assert (out.steps, out.success) == (n, ok)
    for key in ("action", "state", "point_cloud", "plan", "plan_index", "joint_pos"):
        np.testing.assert_array_equal(out.frames[key], expected[key], err_msg=key)
    assert set(out.timing.stages) == {"sensor", "cloud", "network", "command"}
    assert len(out.timing.stages["network"]) == n and len(out.timing.periods) == n - 1
    robot.close()
    task.close()


def test_dp3_deploy_records_rollouts_and_timing(checkpoint, tmp_path):
    rec, js = tmp_path / "rollouts.zarr", tmp_path / "deploy.json"
    p = subprocess.run([str(BIN / "dp3-deploy"), str(checkpoint), "--robot", "sim", "--episodes", "2", "--seed", "1000",
                        "--max-steps", "12", "--record", str(rec), "--json", str(js), "--device", "cpu"],
                       capture_output=True, text=True, timeout=300, check=False)
    assert p.returncode == 0, p.stderr
    assert "rollout 1 (seed 1001)" in p.stdout and "network" in p.stdout and "Hz" in p.stdout
    ds = open_dataset(rec)
    assert ds.n_episodes == 2 and [e.seed for e in ds.episodes()] == [1000, 1001]
    assert {"plan", "plan_index", "point_cloud", "depth", "joint_pos"} <= set(ds.keys)
    assert ds.attrs["recorded_by"] == "dp3-deploy" and len(ds.attrs["deploy_timing"]) == 2
    r = json.loads(js.read_text())
    assert r["episodes"] == 2 and all(x["steps"] == 12 and x["rate_hz"] > 0 for x in r["rollouts"])
    # The recorded rollouts replay in their task: dp3-eval's rollouts and these share one layout.
    assert ds.attrs["state_names"] == Policy.load(checkpoint, device="cpu").state_names


def test_deploy_refusals(checkpoint, tmp_path, capsys):
    policy = Policy.load(checkpoint, device="cpu")
    hand = SimRobot("allegro", config=TaskConfig())
    with pytest.raises(DeploymentError, match="reports 16 tool value"):
        RobotRunner(policy, hand, hand.camera(), hand.task.home_rotation, tick=hand.tick)
    hand.close()

    from dp3_toolkit.policy.deploy_cli import main

    def refused(*args, message):  # in this process; the kill test below checks the console script exits 1
        assert main([str(checkpoint), *map(str, args), "--device", "cpu"]) == 1
        err = capsys.readouterr().err
        assert message in err and err.count("error:") == 1, err

    refused("--robot", "ur:127.0.0.1", message="a real robot needs a real camera")
    refused("--robot", "sim", "--camera", "realsense-file:/nowhere.db3", message="needs --calibration FILE")
    # A camera whose intrinsics are not the training data's: the recording's 64×48 stream against the sim's 84×84.
    from dp3_toolkit.collect.hardware.realsense import StreamIntrinsics
    from test_collect_camera import COLOR, make_recording

    rec = make_recording(tmp_path, 5)
    cal = Calibration("eye_to_hand", np.eye(4), StreamIntrinsics.from_rs(COLOR).K, np.zeros(5), 64, 48,
                      CharucoBoard(), {"hand_eye_mm": 0.1}, 10).save(tmp_path / "c.json")
    refused("--robot", "sim", "--camera", f"realsense-file:{rec}", "--calibration", cal,
            message="differ from the training data's")
    refused("--robot", "sim", "--record", tmp_path / "c.json", message="already exists")
    refused("--threads", "0", message="--threads must be positive")


@pytest.mark.parametrize("keep", [False, True])
def test_killing_the_robot_process_mid_rollout_stops_deploy_cleanly(checkpoint, tmp_path, keep):
    """dp3-deploy --realtime drives the workcell in its own process; killed during the second rollout, the loop
    stops with one clear error, the first rollout is recorded and the cut one is kept only when asked."""
    import os
    import signal
    import time

    rec = tmp_path / "r.zarr"
    cmd = [str(BIN / "dp3-deploy"), str(checkpoint), "--robot", "sim", "--realtime", "--episodes", "3",
           "--max-steps", "30", "--record", str(rec), "--device", "cpu", *(["--keep-partial"] if keep else [])]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pid = None
    for line in proc.stdout:
        if line.startswith("robot: "):
            pid = int(line.split("process ")[1].rstrip(")\n"))
        if line.startswith("rollout 0 "):
            assert "Hz" in line
            time.sleep(1.5)  # well into the second rollout (30 steps at 10 Hz: about step 15)
            os.kill(pid, signal.SIGKILL)
            break
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    errors = [ln for ln in err.splitlines() if ln.startswith("dp3-deploy: error:")]
    assert len(errors) == 1 and "is gone" in errors[0] and "the rollout stopped after" in errors[0]
    ds = open_dataset(rec)
    assert ds.n_episodes == (2 if keep else 1)
    infos = list(ds.episodes())
    assert infos[0].length == 30 and infos[0].seed == 0
    if keep:
        assert 0 < infos[1].length < 30 and not infos[1].success and infos[1].seed == 1


@pytest.mark.skipif(not __import__("cdp").CHROMIUM, reason="chromium is not installed")
def test_operator_stop_from_the_browser_view(checkpoint):
    """The deploy view shows the policy's cloud and plan; its STOP button, clicked in Chromium, ends the rollout."""
    import threading
    import time

    from cdp import Browser

    from dp3_toolkit.policy.deploy_view import DeployView
    from dp3_toolkit.policy.robot_loop import RolloutInterrupted

    policy = Policy.load(checkpoint, device="cpu")
    robot = SimRobot.from_task(make_eval_task(policy.meta), seed=1000, realtime=True)
    runner = RobotRunner(policy, robot, robot.camera(), robot.task.home_rotation)
    view = DeployView(runner, robot, port=0, crop=policy.meta.get("crop_box"))
    runner.on_step = lambda info: view.update({**info, "rollout": 0})
    clicked: dict = {}
    browser = Browser()

    def operator():  # the rollout renders in this (the GL) thread; the operator clicks from another
        while view.steps < 5:
            time.sleep(0.05)
        clicked["cloud"], clicked["status"] = view.cloud.count, view.status.content
        clicked["ok"] = browser.evaluate(
            "(() => { const b = [...document.querySelectorAll('button')].find(b => b.textContent.trim() === 'STOP');"
            " if (b) b.click(); return !!b; })()")

    try:
        browser.open(view.url, wait=60, until="STOP")
        threading.Thread(target=operator, daemon=True).start()
        with pytest.raises(RolloutInterrupted, match="stopped by the operator") as info:
            runner.run_episode(300, seed=0)
        assert clicked["ok"] and clicked["cloud"] > 20 and "step" in clicked["status"]
        assert 5 <= info.value.partial.steps < 300
        q_hold, _ = robot.targets
        time.sleep(0.3)
        np.testing.assert_allclose(robot.targets[0], q_hold)  # holding: no new targets after the stop
    finally:
        browser.close()
        view.close()
        robot.close()


def test_operator_stop_from_the_terminal(checkpoint):
    """Esc in dp3-deploy's terminal (a pseudo-terminal here) stops the rollout with one clear error."""
    import os
    import pty
    import select
    import time

    master, slave = pty.openpty()
    proc = subprocess.Popen([str(BIN / "dp3-deploy"), str(checkpoint), "--robot", "sim", "--realtime", "--no-browser",
                             "--episodes", "1", "--max-steps", "400", "--device", "cpu"],
                            stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    out = b""
    end = time.time() + 120
    sent = None
    while time.time() < end and proc.poll() is None:
        if select.select([master], [], [], 0.05)[0]:
            try:
                out += os.read(master, 65536)
            except OSError:
                break
        if sent is None and b"robot: " in out:
            sent = time.time() + 3.0  # let the rollout run for a while
        if sent is not None and time.time() > sent:
            os.write(master, b"\x1b")
            sent = float("inf")
    rc = proc.wait(timeout=30)
    os.close(master)
    text = out.decode(errors="replace")
    assert rc == 1 and "stopped by the operator" in text, text[-2000:]
