"""The deployment API feeds the network exactly what training fed it: one observation per control step, the same
frames, the same padding at the episode start, the same normalizer, and raw clouds processed as the recording did.
Also: layout, processing and camera refusals, and `dp3-eval` using the same stream."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from dp3_toolkit.dataset.pointcloud import PROCESSING_KEY, backproject
from dp3_toolkit.dataset.store import open_dataset
from dp3_toolkit.policy.checkpoint import load_checkpoint
from dp3_toolkit.policy.data import TrainingData
from dp3_toolkit.policy.deploy import Policy
from dp3_toolkit.policy.errors import DeploymentError
from dp3_toolkit.policy.normalizer import Normalizer

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def run(lift_run):
    """Two recorded lift demos (with depth) and a short training run on them, with the default recipe (conftest)."""
    return lift_run


class Spy:
    """Records the observation tensors each call of the network's `predict_action` receives (the call goes on)."""

    def __init__(self, policy: Policy) -> None:
        self.calls: list[dict[str, torch.Tensor]] = []
        real = policy.net.predict_action

        def predict_action(obs, *args, **kwargs):
            self.calls.append({k: v.clone() for k, v in obs.items()})
            return real(obs, *args, **kwargs)

        policy.net.predict_action = predict_action


@pytest.mark.parametrize("raw", [False, True], ids=["stored-clouds", "raw-points-from-depth"])
def test_replayed_episode_reaches_the_network_as_the_training_batch(run, raw):
    data, ckpt = run
    ds = open_dataset(data)
    policy = Policy.load(ckpt, device="cpu")
    spy = Spy(policy)
    training = TrainingData(ds, policy.config, torch.device("cpu"))
    cam = ds.attrs["camera"]
    for e in range(ds.n_episodes):
        ep = ds.episode(e)
        start = int(ds.episode_ends[e - 1]) if e else 0
        first_window = int(np.flatnonzero(training.index[:, 0] >= start)[0]) if e else 0
        policy.reset()
        planned_at = []
        for t in range(len(ep["action"])):
            if raw:  # what a sensor gives: the world points of the stored depth image, unprocessed
                pts, valid = backproject(ep["depth"][t], np.asarray(cam["intrinsics"]), np.asarray(cam["extrinsics"]))
                obs = {"points": pts[valid], "agent_pos": ep["state"][t]}
            else:
                obs = {"point_cloud": ep["point_cloud"][t], "agent_pos": ep["state"][t]}
            n = len(spy.calls)
            policy.step(obs)
            if len(spy.calls) > n:
                planned_at.append(t)
        assert planned_at == list(range(0, len(ep["action"]), policy.config.n_action_steps))
        calls = spy.calls[-len(planned_at):]
        for t, got in zip(planned_at, calls):
            # the training window whose last observation frame is t (window k of an episode ends its observations
            # at frame k: To − 1 frames of padding come first)
            want = training.batch(np.array([first_window + t]))
            for key in ("point_cloud", "agent_pos"):
                assert got[key].shape == want[key].shape, key
                torch.testing.assert_close(got[key], want[key], rtol=0, atol=0, msg=f"{key} at frame {t}")
        first = calls[0]["agent_pos"][0]
        assert torch.equal(first[0], first[1])  # episode start: the first frame repeated, as the edge padding does
    # the deployed normalizer is the one the trainer fitted on this data with the run's recipe
    tc = load_checkpoint(ckpt)["train_config"]
    fitted = TrainingData(ds, policy.config, torch.device("cpu"), shift=tc["augment_shift"]).normalizer_data()
    want = Normalizer().fit(fitted, min_range={"agent_pos": tc["state_min_range"]})
    for k, v in want.state_dict().items():
        torch.testing.assert_close(policy.net.normalizer.state_dict()[k], v, msg=k)


def test_observe_and_plan_schedule_like_step(run):
    data, ckpt = run
    ep = open_dataset(data).episode(0)
    a, b = Policy.load(ckpt, device="cpu"), Policy.load(ckpt, device="cpu")
    a.reset(), b.reset()
    a.seed(3), b.seed(3)
    chunk = []
    for t in range(7):
        obs = {"point_cloud": ep["point_cloud"][t], "agent_pos": ep["state"][t]}
        got = a.step(obs)
        b.observe(obs)
        if not chunk:
            chunk = list(b.plan())
        np.testing.assert_array_equal(got, chunk.pop(0))
    assert [h["agent_pos"].tolist() for h in a.history] == [ep["state"][5].tolist(), ep["state"][6].tolist()]
    # observations that are not one control period apart are reported
    c = Policy.load(ckpt, device="cpu")
    c.reset()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        for t in (0.0, 0.1, 0.4):
            c.observe({"point_cloud": ep["point_cloud"][0], "agent_pos": ep["state"][0], "timestamp": t})
    assert len(w) == 1 and "0.300 s apart" in str(w[0].message)


def test_refusals(run):
    data, ckpt = run
    policy = Policy.load(ckpt, device="cpu")
    ep = open_dataset(data).episode(0)
    names = list(policy.state_names)
    policy.check_layout(names, policy.action_names)
    with pytest.raises(DeploymentError, match="trained on state"):
        policy.check_layout(names[::-1], policy.action_names)
    with pytest.raises(DeploymentError, match="trained on action"):
        policy.check_layout(names, policy.action_names[:-1])
    with pytest.raises(DeploymentError, match="agent_pos has 3 values"):
        policy.step({"point_cloud": ep["point_cloud"][0], "agent_pos": np.zeros(3)})
    with pytest.raises(DeploymentError, match=r"shape \(64, 3\)"):
        policy.step({"point_cloud": ep["point_cloud"][0][:64], "agent_pos": ep["state"][0]})
    with pytest.raises(DeploymentError, match="no observation yet"):
        policy.reset()
        policy.plan()
    # a checkpoint whose dataset recorded no processing takes processed clouds only
    policy.meta[PROCESSING_KEY] = None
    bare = Policy(policy.net, policy.meta, policy.device)
    with pytest.raises(DeploymentError, match="does not record how its clouds were processed"):
        bare.step({"points": np.zeros((10, 3)), "agent_pos": ep["state"][0]})


def test_eval_refuses_a_task_that_processes_clouds_differently(run):
    from dp3_toolkit.policy.evaluate import check_task, make_eval_task

    _, ckpt = run
    policy = Policy.load(ckpt, device="cpu")
    task = make_eval_task(policy.meta)
    check_task(policy, task)  # the task rebuilt from the checkpoint matches it
    policy.meta[PROCESSING_KEY] = {**policy.meta[PROCESSING_KEY], "voxel_size": 0.01}
    with pytest.raises(DeploymentError, match="processes clouds as"):
        check_task(policy, task)
    task.close()


def test_inference_steps_override_at_load_and_in_dp3_eval(run):
    """Fewer DDIM steps per plan (a latency lever): the network samples with them, the same noise gives another
    plan, and an impossible count is refused with the valid range."""
    import subprocess

    from dp3_toolkit.policy.train import AUTO_INFERENCE_STEPS

    data, ckpt = run
    ds = open_dataset(data)
    ep = ds.episode(0)
    obs = {"point_cloud": ep["point_cloud"][0], "agent_pos": ep["state"][0]}
    plans = {}
    for steps in (None, 3):
        policy = Policy.load(ckpt, device="cpu", inference_steps=steps)
        assert policy.config.num_inference_steps == (steps or AUTO_INFERENCE_STEPS)  # the dataset's default
        policy.reset()
        policy.seed(0)
        policy.observe(obs)
        plans[steps] = policy.plan()
    assert plans[None].shape == plans[3].shape and not np.allclose(plans[None], plans[3])
    with pytest.raises(DeploymentError, match="inference_steps must be in 1…100"):
        Policy.load(ckpt, device="cpu", inference_steps=0)
    r = subprocess.run([str(BIN / "dp3-eval"), str(ckpt), "--episodes", "1", "--inference-steps", "500"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "inference_steps must be in 1…100" in r.stderr and "Traceback" not in r.stderr
