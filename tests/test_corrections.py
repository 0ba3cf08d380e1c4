"""Corrections: taking over from a running policy and handing back (bumpless, the policy's history restarted),
recorded as a per-frame ``intervention`` array that dp3-dataset counts, dp3-view shows, the official loader still
reads, and dp3-train learns from (all windows, or the human ones only)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import OFFICIAL_LOADER, ZARR2

from dp3_toolkit.collect.sim import SimRobot
from dp3_toolkit.collect.takeover import ExpertOperator, InterventionRule, KeyboardOperator
from dp3_toolkit.dataset import interventions
from dp3_toolkit.dataset.store import open_dataset
from dp3_toolkit.policy.deploy import Policy
from dp3_toolkit.policy.evaluate import make_eval_task
from dp3_toolkit.policy.robot_loop import RobotRunner

BIN = Path(sys.executable).parent


@pytest.fixture
def make_runner():
    """A policy on the simulated robot with an operator; each robot is closed at teardown, in this thread. Left to
    the garbage collector, its renderers may be finalized on another thread (a later test's viser server), where
    their EGL context cannot be made current (EGL_BAD_ACCESS, reported by pytest as an unraisable exception)."""
    robots: list[SimRobot] = []

    def make(checkpoint, operator_for, seed=1000):
        policy = Policy.load(checkpoint, device="cpu")
        task = make_eval_task(policy.meta)
        robot = SimRobot.from_task(task, seed=seed)
        robots.append(robot)
        op = operator_for(task, robot)
        runner = RobotRunner(policy, robot, robot.camera(), task.home_rotation, tick=robot.tick, operator=op)
        switches: list[tuple[int, str]] = []
        runner.on_switch = lambda step, who: switches.append((step, who))
        return runner, task, robot, op, switches

    yield make
    for robot in robots:
        robot.close()


def test_the_expert_takes_over_a_failing_policy_bumplessly_and_finishes(lift_run, make_runner):
    """A 3-step policy does not lift the cube; the stand-in operator steps in by its rule, starts where the robot
    is, and (with the step budget restarted) completes the task; every frame says who produced its action."""
    runner, task, robot, op, switches = make_runner(
        lift_run[1], lambda task, robot: ExpertOperator(task, InterventionRule(stall=0.5)))
    robot.reset(1000)
    out = runner.run_episode(task.max_steps, done=task.is_success, record=True, seed=1000)
    assert out.success and out.takeovers == 1 and switches == [(switches[0][0], "human")]
    k = switches[0][0]
    flags = out.frames["intervention"]
    assert flags.dtype == np.uint8 and not flags[:k].any() and flags[k:].all() and out.human_steps == len(flags) - k
    assert op.reason  # it says why it stepped in
    # bumpless: the first operator action starts at the TCP the robot reported at that step
    jump = np.linalg.norm(out.frames["action"][k, :3] - out.frames["state"][k, :3])
    assert jump < 0.02, jump
    assert out.steps > task.max_steps - (task.max_steps - k)  # the operator had a full budget after the takeover


def test_keyboard_takeover_and_hand_back_restart_the_policy_history(lift_run, make_runner):
    holder = {}

    def make(task, robot):
        op = KeyboardOperator(tool_open=robot.tool_high, tool_closed=robot.tool_low)
        holder["op"] = op
        return op

    runner, task, robot, op, switches = make_runner(lift_run[1], make)
    seen = []

    def on_step(info):
        s = info["step"]
        if s in (1, 5):  # Enter: take over after step 1, hand back after step 5
            op.key("enter")
        if s == 2:
            op.key("u")  # one nudge up while the operator drives
        seen.append((s, info["driver"], [h["agent_pos"].copy() for h in runner.policy.history]))

    from dp3_toolkit.policy.deploy_view import DeployView

    view = DeployView(runner, robot, port=0, crop=runner.policy.meta.get("crop_box"))  # the browser view
    shown = []

    def step_and_view(info):
        on_step(info)
        view.update({**info, "rollout": 0})
        shown.append(view.driver_md.content)

    runner.on_step = step_and_view
    robot.reset(1000)
    try:
        assert view.takeover_button is not None and "driving: policy" in view.driver_md.content
        out = runner.run_episode(10, done=task.is_success, record=True, seed=1000)
    finally:
        view.close()
    assert switches == [(2, "human"), (6, "policy")]
    assert "driving: human** (keyboard)" in shown[3] and "driving: the policy" in shown[7]
    # the takeover at step 2 restarted the 10-step budget: the rollout ran to step 11
    np.testing.assert_array_equal(out.frames["intervention"], [0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    # bumpless start, then the nudge: the target rose by one keyboard step (1 cm)
    first = out.frames["action"][2]
    np.testing.assert_allclose(first[:3], out.frames["state"][2, :3], atol=1e-4)
    assert out.frames["action"][3, 2] - first[2] == pytest.approx(0.01, abs=1e-6)
    # on hand-back the history starts again from that step's observation, repeated To times
    step6 = next(h for s, who, h in seen if s == 6)
    assert len(step6) == 2 and np.array_equal(step6[0], step6[1])
    step5 = next(h for s, who, h in seen if s == 5)
    assert not np.array_equal(step5[0], step5[1])


@pytest.fixture(scope="module")
def corrections(lift_run, tmp_path_factory):
    """Two corrected rollouts recorded by dp3-deploy with the expert standing in for the operator: a round of
    --until-corrected 2 out of at most 4 rollouts, which stops once two needed the operator."""
    out = tmp_path_factory.mktemp("corr") / "corrections.zarr"
    r = subprocess.run([str(BIN / "dp3-deploy"), str(lift_run[1]), "--robot", "sim", "--episodes", "4", "--seed",
                        "1000", "--takeover", "expert", "--intervene-stall", "0.5", "--record", str(out),
                        "--until-corrected", "2", "--no-browser"], capture_output=True, text=True, timeout=300,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "the operator takes over" in r.stdout and "takeovers: 2 in 2 of 2 rollouts" in r.stdout, r.stdout
    assert "2 corrected rollouts after 2 rollouts" in r.stdout, r.stdout
    return out


def test_corrections_are_counted_shown_and_read_by_the_official_loader(corrections):
    ds = open_dataset(corrections)
    assert [e.source for e in ds.episodes()] == ["policy-corrected"] * 2
    summary = interventions.summary(ds)
    assert summary["episodes_with_takeovers"] == 2 and summary["takeovers"] == 2
    info = subprocess.run([str(BIN / "dp3-dataset"), "info", str(corrections)], capture_output=True, text=True)
    assert info.returncode == 0 and "takeovers: 2 in 2 of 2 episodes" in info.stdout, info.stdout
    stats = json.loads(subprocess.run([str(BIN / "dp3-dataset"), "stats", str(corrections)], capture_output=True,
                                      text=True).stdout)
    assert stats["interventions"]["human_frames"] == summary["human_frames"] > 0
    # the viewer: the timeline strip and the segments; who drove the frame shown
    import viser

    from dp3_toolkit.viewer.app import DatasetViewer

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        app = DatasetViewer(ds, server)
        (a, b), = summary["per_episode"][0]["segments"]
        assert f"frames {a}–{b - 1}" in app.takeover_md.content and "█" in app.takeover_md.content
        assert "takeover(s)" in app.labels[0]
        app.show_frame(a)
        assert "driven by the operator" in app.info_md.content
        app.show_frame(0)
        assert "driven by the policy" in app.info_md.content
    finally:
        server.stop()
    if not ZARR2.exists():
        pytest.skip(".venv-zarr2 (zarr 2.12 + numcodecs 0.11) is made by .ci/setup.sh --test")
    keys = ["state", "action", "point_cloud"]
    r = subprocess.run([str(ZARR2), "-c", OFFICIAL_LOADER, str(corrections), ",".join(keys)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["n_episodes"] == 2


def test_dp3_train_on_demos_and_corrections_all_or_human_windows(lift_demos, corrections, tmp_path):
    from dp3_toolkit.policy.cli import train_main

    runs = {}
    for mode in ("all", "human"):  # in this process: the console script trains in test_train
        run = tmp_path / mode
        assert train_main([str(lift_demos), str(corrections), "--out", str(run), "--steps", "2", "--batch-size", "16",
                           "--eval-episodes", "0", "--train-on", mode]) == 0
        runs[mode] = json.loads((run / "config.json").read_text())
    a, h = runs["all"]["train"], runs["human"]["train"]
    assert a["train_on"] == "all" and h["train_on"] == "human"
    assert a["windows"] == a["windows_available"] == h["windows_available"] > h["windows"]
    assert runs["all"]["dataset"]["datasets"] == [str(lift_demos), str(corrections)]
    # the human windows are those of the demos plus the takeovers' (every action in them the operator's)
    demos, corr = open_dataset(lift_demos), open_dataset(corrections)
    windows_in_demos = demos.n_frames + demos.n_episodes * (-4 + 1 + 2 + 1)
    takeover_windows = sum(max(0, (b - a) + (2 if b == L else 0) - 3)
                           for ep, L in zip(interventions.summary(corr)["per_episode"], corr.episode_lengths)
                           for a, b in ep["segments"])
    assert h["windows"] == windows_in_demos + takeover_windows
    assert h["human_frames"] == demos.n_frames + interventions.summary(corr)["human_frames"]


def test_refusals(lift_run, lift_demos, corrections, tmp_path, capsys):
    """Each refusal is one error and a non-zero exit before anything is written (run in this process: the
    subprocess path of these commands is tested elsewhere)."""
    import shutil

    import zarr

    from dp3_toolkit.policy.cli import train_main
    from dp3_toolkit.policy.deploy_cli import main as deploy_main

    def refused(main, args, message):
        assert main(list(map(str, args))) == 1
        err = capsys.readouterr().err
        assert message in err and err.count("error:") == 1, err

    # rollouts the policy drove throughout hold no human window
    plain = tmp_path / "plain.zarr"
    shutil.copytree(corrections, plain)
    zarr.open_group(str(plain), mode="r+")["data"][interventions.KEY][:] = 0
    refused(train_main, [plain, "--out", tmp_path / "x", "--steps", "1", "--eval-episodes", "0", "--train-on", "human",
                         "--batch-size", "16"], "no window of H frames was produced by a human")
    assert not (tmp_path / "x" / "latest.pt").exists()
    # a dataset of another layout (its state channels named otherwise) is refused with what differs
    other = tmp_path / "renamed.zarr"
    shutil.copytree(lift_demos, other)
    root = zarr.open_group(str(other), mode="r+")
    root.attrs["state_names"] = ["s" + n for n in root.attrs["state_names"]]
    refused(train_main, [lift_demos, other, "--out", tmp_path / "y", "--eval-episodes", "0"], "another layout")
    assert not (tmp_path / "y" / "latest.pt").exists()
    # a round asks for more corrections than the rollouts give: said, and what there is is recorded. In 20 steps
    # the expert cannot lift the cube: by default it foresees that and gives up (no correction is recorded) ...
    short = tmp_path / "short.zarr"
    args = [lift_run[1], "--robot", "sim", "--episodes", "1", "--seed", "1000", "--max-steps", "20", "--takeover",
            "expert", "--intervene-stall", "0.5", "--until-corrected", "2", "--no-browser"]
    assert deploy_main(list(map(str, args + ["--record", short]))) == 0
    out = capsys.readouterr().out
    assert "0 takeover(s), 0 operator steps; the operator gave up (" in out, out
    assert "takeovers: 0 in 0 of 1 rollouts; 0 operator steps of 20; the operator gave up on 1" in out, out
    assert "only 0 of the 2 corrected rollouts asked for in 1 rollouts" in out, out
    ep = open_dataset(short).episodes()
    assert len(ep) == 1 and ep[0].source == "policy-deploy" and not ep[0].success
    # ... while --intervene-always steps in regardless, and the failed correction is said and marked failed
    always = tmp_path / "always.zarr"
    r = subprocess.run([str(BIN / "dp3-deploy"), *map(str, args), "--intervene-always", "--record", str(always)],
                       capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert r.returncode == 0 and "only 1 of the 2 corrected rollouts asked for in 1 rollouts" in r.stdout, r.stdout
    assert "1 corrected rollout(s) failed" in r.stdout, r.stdout
    ep = open_dataset(always).episodes()
    assert len(ep) == 1 and ep[0].source == "policy-corrected" and not ep[0].success
    from dp3_toolkit.dataset.cli import main as dataset_main

    assert interventions.summary(open_dataset(always))["failed_corrections"] == [0]
    assert interventions.summary(open_dataset(corrections))["failed_corrections"] == []
    assert dataset_main(["info", str(always)]) == 0
    assert f"failed corrections (marked unsuccessful): episodes 0 — `dp3-dataset delete {always} 0 --yes`" in \
        capsys.readouterr().out
    # counting corrections needs someone who corrects
    refused(deploy_main, [lift_run[1], "--until-corrected", "2", "--no-browser"], "give --takeover too")
    # a rule that cannot be met is refused before anything runs
    refused(deploy_main, [lift_run[1], "--robot", "sim", "--takeover", "expert", "--intervene-stuck", "-1",
                          "--no-browser"], "0 turns that rule off")
    # the expert reads the task in this process: not beside the real-time robot process
    refused(deploy_main, [lift_run[1], "--robot", "sim", "--realtime", "--takeover", "expert", "--no-browser"],
            "without --realtime")
