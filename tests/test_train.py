"""dp3-train / dp3-eval / the deployment API on a small recorded dataset: run folder contents, resume after
kill -9 at the same step, refusals, torchrun DDP with two CPU processes, ONNX export."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from dp3_toolkit.dataset.store import DatasetWriter, open_dataset
from dp3_toolkit.policy.checkpoint import load_checkpoint
from dp3_toolkit.policy.deploy import Policy
from dp3_toolkit.policy.errors import TrainingError
from dp3_toolkit.policy.train import TrainConfig, train

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]
FAST = ["--batch-size", "16", "--eval-episodes", "0", "--threads", "1"]


@pytest.fixture(scope="module")
def lift(lift_demos):
    """Two recorded lift demos with 128 points (shared by the session; tests copy it before changing it)."""
    return lift_demos


def _train(*args, timeout=600):
    return subprocess.run([str(BIN / "dp3-train"), *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "DP3_PROGRESS": "0"})


def _train_here(capsys, *args: str) -> tuple[int, str]:
    """dp3-train's entry point in this interpreter (no start-up of a new one): its exit code and what it wrote to
    stderr. Its --threads setting is undone afterwards."""
    from dp3_toolkit.policy.cli import train_main

    threads = torch.get_num_threads()
    capsys.readouterr()
    try:
        rc = train_main(list(args))
    finally:
        torch.set_num_threads(threads)
    return rc, capsys.readouterr().err


def test_training_run_folder(lift, tmp_path):
    run = tmp_path / "run"
    r = _train(str(lift), "--out", str(run), "--steps", "30", "--checkpoint-every", "10", *FAST)
    assert r.returncode == 0, r.stderr
    assert "trained 30 steps" in r.stdout
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["policy"]["horizon"] == 4 and cfg["policy"]["n_obs_steps"] == 2 and cfg["policy"]["num_points"] == 128
    assert cfg["policy"]["state_dim"] == 7 and cfg["train"]["lr"] == 1e-4 and cfg["dataset"]["task"] == "lift"
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [10, 20, 30]
    assert (run / "metrics.csv").read_text().startswith("step,epoch,kind,loss")
    assert (run / "loss.png").stat().st_size > 1000
    ck = load_checkpoint(run / "latest.pt")
    assert ck["step"] == 30 and {"model", "ema", "optimizer", "lr_scheduler", "fingerprint"} <= set(ck)
    assert ck["layout"]["action_dim"] == 7 and ck["crop_box"] and ck["camera"]["width"] == 84
    assert ck["point_cloud_processing"]["num_points"] == 128 and ck["fingerprint"]["episodes"] == 2
    assert cfg["train"]["augment_shift"] == 0.05 and cfg["train"]["state_min_range"] == 0.1  # resolved defaults
    # the deployment API: the history holds the observations it was given, in order, and a chunk is planned
    # every Ta steps
    policy = Policy.load(run / "latest.pt", device="cpu")
    ep = open_dataset(lift).episode(0)
    policy.reset()
    raw = np.random.default_rng(0).uniform([0.3, -0.3, 0.0], [0.8, 0.3, 0.4], (5000, 3))
    plans = []
    for t in range(4):
        obs = {"point_cloud": ep["point_cloud"][t]} if t != 3 else {"points": raw}
        action = policy.step({**obs, "agent_pos": ep["state"][t]})
        assert action.shape == (7,) and np.isfinite(action).all()
        plans.append(policy.chunk_step)
    assert plans == [0, 1, 2, 0]
    assert [h["agent_pos"].tolist() for h in policy.history] == [ep["state"][2].tolist(), ep["state"][3].tolist()]


def _weights(path):
    return load_checkpoint(path)["model"]


@pytest.mark.slow  # two training processes, one killed (~50 s): .ci/run's slow half
def test_resume_after_kill_9_continues_at_the_same_step(lift, tmp_path):
    ref = tmp_path / "ref"
    assert _train(str(lift), "--out", str(ref), "--steps", "36", "--checkpoint-every", "12", *FAST).returncode == 0
    run = tmp_path / "killed"
    proc = subprocess.Popen([str(BIN / "dp3-train"), str(lift), "--out", str(run), "--steps", "36",
                             "--checkpoint-every", "12", *FAST], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not (run / "latest.pt").exists():
        time.sleep(0.05)
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    step = load_checkpoint(run / "latest.pt")["step"]
    assert 12 <= step < 36
    r = _train(str(lift), "--out", str(run), "--resume", *FAST)
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if r["kind"] == "train"]
    assert steps[-1] == 36 and steps == sorted(set(steps))  # continued, no restart from 0
    a, b = _weights(ref / "latest.pt"), _weights(run / "latest.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-4)


def test_refusals(lift, tmp_path, capsys):
    # the console script once, for its exit code; the other refusals through its entry point in this process
    r = _train(str(lift), "--out", str(tmp_path / "h6"), "--horizon", "6", *FAST)
    assert r.returncode == 1 and "horizon must be a positive multiple of 4" in r.stderr
    empty = tmp_path / "empty.zarr"
    DatasetWriter.create(empty, {"robot": "gripper", "task": "lift"})
    rc, err = _train_here(capsys, str(empty), "--out", str(tmp_path / "e"), *FAST)
    assert rc == 1 and "DP3 needs data/point_cloud, data/state and data/action" in err
    nan = tmp_path / "nan.zarr"
    shutil.copytree(lift, nan)
    root = zarr.open_group(str(nan), mode="r+")
    root["data"]["state"][5, 2] = np.nan
    rc, err = _train_here(capsys, str(nan), "--out", str(tmp_path / "n"), *FAST)
    assert rc == 1 and "data/state has NaN or inf at frame 5" in err
    # resuming a run with a dataset of another layout
    run = tmp_path / "run"
    assert _train_here(capsys, str(lift), "--out", str(run), "--steps", "5", *FAST)[0] == 0
    other = tmp_path / "other.zarr"
    ds = open_dataset(lift)
    w = DatasetWriter.create(other, {**ds.attrs, "action_names": ds.attrs["action_names"][:6]})
    ep = ds.episode(0)
    ep["action"] = ep["action"][:, :6]
    w.add_episode(ep)
    rc, err = _train_here(capsys, str(other), "--out", str(run), "--resume", *FAST)
    assert rc == 1 and "different dataset layout" in err
    # resuming on the same layout with other data (an episode more) is refused, with what changed
    grown = tmp_path / "grown.zarr"
    shutil.copytree(lift, grown)
    w = DatasetWriter.open_or_create(grown, ds.attrs)
    w.add_episode(ds.episode(0), seed=7)
    run2 = tmp_path / "run2"
    assert _train_here(capsys, str(lift), "--out", str(run2), "--steps", "5", *FAST)[0] == 0
    before = (run2 / "latest.pt").read_bytes()
    rc, err = _train_here(capsys, str(grown), "--out", str(run2), "--resume", *FAST)
    assert rc == 1 and "changed since" in err and "2 → 3 episodes" in err, err
    assert "another --out" in err and (run2 / "latest.pt").read_bytes() == before
    rc, err = _train_here(capsys, str(lift), "--out", str(run), *FAST)
    assert rc == 1 and "already holds a run" in err
    r = subprocess.run([str(BIN / "dp3-eval"), str(tmp_path / "missing.pt")], capture_output=True, text=True)
    assert r.returncode == 1 and "no such checkpoint" in r.stderr


@pytest.mark.slow  # rollouts in worker processes, a video and an ONNX export (~1 min): .ci/run's slow half
def test_eval_cli_workers_video_and_onnx(lift_run, tmp_path):
    ort = pytest.importorskip("onnxruntime", reason="onnxruntime is in the test extra (.ci/setup.sh --test)")
    run = lift_run[1].parent  # the session's trained checkpoint
    out = tmp_path / "eval.json"
    video = tmp_path / "ep.mp4"
    r = subprocess.run([str(BIN / "dp3-eval"), str(run / "latest.pt"), "--episodes", "2", "--workers", "2",
                        "--json", str(out), "--video", str(video), "--device", "cpu"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["episodes"] == 2 and [e["seed"] for e in res["per_episode"]] == [0, 1]
    from dp3_toolkit.policy.evaluate import wilson_interval

    assert res["ci95"] == list(wilson_interval(res["successes"], 2))
    assert "95 % CI" in r.stdout and video.stat().st_size > 1000
    onnx_path = tmp_path / "denoiser.onnx"
    r = subprocess.run([str(BIN / "dp3-eval"), str(run / "latest.pt"), "--export-onnx", str(onnx_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    policy = Policy.load(run / "latest.pt", device="cpu")
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    x, t, g = np.random.randn(2, 4, 7).astype(np.float32), np.array([10, 90]), np.random.randn(2, 256).astype(
        np.float32)
    got = sess.run(None, {"sample": x, "timestep": t, "global_cond": g})[0]
    with torch.no_grad():
        want = policy.net.model(torch.tensor(x), torch.tensor(t), torch.tensor(g)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=1e-4)


def test_wilson_interval_against_published_values():
    from dp3_toolkit.policy.evaluate import wilson_interval

    # Wilson score intervals at z = 1.96 (e.g. Newcombe 1998, Statistics in Medicine 17:857, table I)
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    assert wilson_interval(15, 148) == pytest.approx((0.0624, 0.1605), abs=1e-4)
    assert wilson_interval(0, 20) == pytest.approx((0.0, 0.1611), abs=1e-4)
    assert wilson_interval(20, 20) == pytest.approx((0.8389, 1.0), abs=1e-4)


def test_ddp_with_two_cpu_processes_on_any_dataset_size(lift, tmp_path):
    """Two gloo ranks on a dataset whose window count is not a multiple of batch × world: every rank takes part in
    every all-reduce (a rank with an empty last batch used to skip it and leave the other waiting forever)."""
    from dp3_toolkit.policy.train import epoch_shard

    ds = open_dataset(lift)
    batch = 16
    # windows per episode: L − H + (To − 1) + (Ta − 1) + 1 = L at the paper's H = 4, To = 2, Ta = 3. Cut the second
    # episode so that the total is 1 more than a multiple of batch × world: one rank's last batch would be empty
    # without the wrap-around.
    first = ds.episode(0)
    n0 = len(first["action"])
    cut = (2 * batch + 1 - n0) % (2 * batch)
    assert 4 <= cut <= len(ds.episode(1)["action"])
    second = {k: v[:cut] for k, v in ds.episode(1).items()}
    data = tmp_path / "odd.zarr"
    w = DatasetWriter.create(data, ds.attrs)
    w.add_episode(first, seed=0)
    w.add_episode(second, seed=1)
    n_windows = n0 + cut
    assert n_windows % (2 * batch) == 1
    shards = [epoch_shard(n_windows, 0, 0, r, 2) for r in (0, 1)]
    assert len(shards[0]) == len(shards[1]) and set(np.concatenate(shards)) == set(range(n_windows))
    run = tmp_path / "ddp"
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                        "29561", str(BIN / "dp3-train"), str(data), "--out", str(run), "--epochs", "2",
                        "--device", "cpu", "--checkpoint-every", "3", *FAST],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "DP3_PROGRESS": "0",
                                                                         "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("trained") == 1  # rank 0 reports
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["world_size"] == 2 and cfg["train"]["steps_per_epoch"] == -(-((n_windows + 1) // 2) // batch)
    ck = load_checkpoint(run / "latest.pt")
    assert ck["step"] == cfg["train"]["total_steps"] == 2 * cfg["train"]["steps_per_epoch"]


def test_translation_augmentation_moves_points_state_and_actions_together(lift, tmp_path):
    from dp3_toolkit.policy.data import TrainingData
    from dp3_toolkit.policy.dp3 import PolicyConfig
    from dp3_toolkit.policy.train import AUTO_SHIFT, recipe_defaults
    from tests.helpers import META, episode

    ds = open_dataset(lift)
    assert recipe_defaults(ds)["augment_shift"] == AUTO_SHIFT
    pc = PolicyConfig(state_dim=7, action_dim=7, num_points=128)
    plain = TrainingData(ds, pc, torch.device("cpu"), shift=0.0)
    auto = TrainingData(ds, pc, torch.device("cpu"), shift=AUTO_SHIFT)
    assert auto.shift_channels == {"point_cloud": [0, 1], "agent_pos": [0, 1], "action": [0, 1]}
    windows = np.arange(0, 40, 3)
    a = plain.batch(windows)
    b = auto.batch(windows, np.random.default_rng(0))
    real = a["point_cloud"].ne(0).any(-1)  # (B, To, N): points that are not zero padding
    assert (~real).any() and real.any()  # 128 points from an 84×84 view: the clouds are padded
    first = real[:, 0].float().argmax(-1)  # a real point of each window's first frame
    d = b["point_cloud"][torch.arange(len(windows)), 0, first, :2] - a["point_cloud"][torch.arange(len(windows)), 0,
                                                                                         first, :2]
    assert d.abs().max() <= AUTO_SHIFT and d.abs().max() > 0.01 and len(set(d[:, 0].tolist())) == len(windows)
    for key in ("point_cloud", "agent_pos", "action"):
        diff = b[key] - a[key]
        want = d.view(-1, *([1] * (diff.dim() - 2)), 2).expand_as(diff[..., :2])
        if key == "point_cloud":
            want = want * real[..., None]  # padding stays at the origin, as deployment leaves it
        assert torch.allclose(diff[..., :2], want, atol=1e-6), key
        assert torch.equal(diff[..., 2:], torch.zeros_like(diff[..., 2:])), key  # z, rotation, gripper untouched
    fit = auto.normalizer_data()["action"]
    assert fit[:, 0].min() == pytest.approx(plain.arrays["action"][:, 0].min() - AUTO_SHIFT)
    # a layout without end-effector channels: automatic means off, an explicit shift is refused
    other = tmp_path / "other.zarr"
    w = DatasetWriter.create(other, META)
    w.add_episode(episode(0), seed=0)
    ods = open_dataset(other)
    assert recipe_defaults(ods)["augment_shift"] == 0.0
    opc = PolicyConfig(state_dim=7, action_dim=7, num_points=64)
    with pytest.raises(TrainingError, match="ee_x/ee_y"):
        TrainingData(ods, opc, torch.device("cpu"), shift=0.05)


def test_recipe_defaults_are_the_papers_on_datasets_without_our_metadata(lift, tmp_path):
    """The official generators' layout gets the paper's recipe exactly (no augmentation, no normalizer floor, 10
    DDIM steps); a dp3-toolkit recording gets the automatic values."""
    from dp3_toolkit.policy.train import AUTO_INFERENCE_STEPS, PAPER_INFERENCE_STEPS, recipe_defaults
    from tests.test_store import _official_store

    path = tmp_path / "official.zarr"
    _official_store(path)
    assert recipe_defaults(open_dataset(path)) == {"augment_shift": 0.0, "augment_rotate": 0.0,
                                                   "state_min_range": 0.0,
                                                   "num_inference_steps": PAPER_INFERENCE_STEPS}
    assert PAPER_INFERENCE_STEPS == 10 and AUTO_INFERENCE_STEPS < PAPER_INFERENCE_STEPS
    assert recipe_defaults(open_dataset(lift))["num_inference_steps"] == AUTO_INFERENCE_STEPS


def test_yaw_augmentation_turns_points_state_and_actions_together(lift):
    """--augment-rotate: one turn per window about the vertical axis through the pivot, applied to the real points,
    the TCP position and the TCP orientation (R ← Rz(θ)·R) of state and actions; z, gripper and padding unchanged."""
    from dp3_toolkit.collect.rotations import matrix_to_rotvec, rotvec_to_matrix
    from dp3_toolkit.policy.data import TrainingData, compose_yaw
    from dp3_toolkit.policy.dp3 import PolicyConfig

    ds = open_dataset(lift)
    pc = PolicyConfig(state_dim=7, action_dim=7, num_points=128)
    plain = TrainingData(ds, pc, torch.device("cpu"))
    turned = TrainingData(ds, pc, torch.device("cpu"), rotate=20.0)
    windows = np.arange(0, 60, 4)
    a, b = plain.batch(windows), turned.batch(windows, np.random.default_rng(3))
    pivot = turned.pivot.numpy()
    theta = np.deg2rad(np.random.default_rng(3).uniform(-20, 20, len(windows)))  # the draws the batch used
    for w in range(len(windows)):
        c, s = np.cos(theta[w]), np.sin(theta[w])
        rz = np.array([[c, -s], [s, c]])
        for key in ("agent_pos", "action"):
            want_xy = (a[key][w, :, :2].numpy() - pivot) @ rz.T + pivot
            np.testing.assert_allclose(b[key][w, :, :2].numpy(), want_xy, atol=1e-5)
            for t in range(a[key].shape[1]):
                r_turn = rotvec_to_matrix([0, 0, theta[w]]) @ rotvec_to_matrix(a[key][w, t, 3:6].numpy())
                np.testing.assert_allclose(rotvec_to_matrix(b[key][w, t, 3:6].numpy()), r_turn, atol=1e-5)
            torch.testing.assert_close(b[key][w, :, [2, 6]], a[key][w, :, [2, 6]])
        pts, got = a["point_cloud"][w].numpy(), b["point_cloud"][w].numpy()
        real = np.abs(pts).sum(-1) > 0
        np.testing.assert_allclose(got[real][:, :2], (pts[real][:, :2] - pivot) @ rz.T + pivot, atol=1e-5)
        assert (got[~real] == 0).all() and (got[..., 2] == pts[..., 2]).all()
    assert np.abs(theta).max() > np.deg2rad(10)
    # the normalizer covers the turned data
    fit = turned.normalizer_data()["agent_pos"]
    assert fit[:, 5].max() >= plain.arrays["agent_pos"][:, 5].max() + np.deg2rad(19)
    # rotation vectors near π keep their angle in [0, π], as matrix_to_rotvec does
    r = torch.tensor([[3.0, 0.0, 0.0]], dtype=torch.float64)
    out = compose_yaw(r, torch.tensor([0.5], dtype=torch.float64)).numpy()[0]
    np.testing.assert_allclose(out, matrix_to_rotvec(rotvec_to_matrix([0, 0, 0.5]) @ rotvec_to_matrix([3.0, 0, 0])),
                               atol=1e-9)


def test_yaw_augmentation_is_on_by_default_only_where_demonstrations_turn_the_tool(lift, tmp_path):
    from dp3_toolkit.collect.rotations import matrix_to_rotvec, rotvec_to_matrix
    from dp3_toolkit.policy.data import demonstrated_yaw_spread
    from dp3_toolkit.policy.train import AUTO_ROTATE, recipe_defaults

    ds = open_dataset(lift)
    base = demonstrated_yaw_spread(ds)
    assert base < 10 and recipe_defaults(ds)["augment_rotate"] == 0.0
    turned = tmp_path / "turned.zarr"
    w = DatasetWriter.create(turned, ds.attrs)
    for e in range(ds.n_episodes):
        ep = ds.episode(e)
        if e == 1:  # the second demonstration ends with the tool turned 25° further about z
            r = rotvec_to_matrix([0, 0, np.deg2rad(25)]) @ rotvec_to_matrix(ep["action"][-1, 3:6])
            ep["action"][-1, 3:6] = matrix_to_rotvec(r)
        w.add_episode(ep, seed=e)
    t = open_dataset(turned)
    assert abs(demonstrated_yaw_spread(t) - 25) < base + 0.1
    assert recipe_defaults(t)["augment_rotate"] == AUTO_ROTATE


def test_mixed_precision_trains_with_fp32_master_weights(lift, tmp_path):
    common = dict(target_steps=1, batch_size=16, eval_episodes=0, device="cpu")
    narrow = {"down_dims": (64, 128, 256)}  # what autocast and the scaler do does not depend on the UNet's width
    first = {}
    for prec in ("fp32", "bf16", "fp16"):
        s = train(str(lift), tmp_path / prec, narrow, cfg=TrainConfig(**common, precision=prec), progress=False)
        first[prec] = s["final_loss"]
        ck = load_checkpoint(tmp_path / prec / "latest.pt")
        assert ck["train_config"]["precision"] == prec
        assert all(v.dtype == torch.float32 for v in ck["model"].values() if v.is_floating_point())
        assert bool(ck["grad_scaler"]) == (prec == "fp16")  # the scaler's state is checkpointed for resume
    for prec in ("bf16", "fp16"):  # autocast is on (the loss moves) and computes the same function
        assert first[prec] != first["fp32"]
        assert first[prec] == pytest.approx(first["fp32"], rel=0.05)
    with pytest.raises(TrainingError, match="--precision fp8"):
        train(str(lift), tmp_path / "bad", narrow, cfg=TrainConfig(**common, precision="fp8"), progress=False)
