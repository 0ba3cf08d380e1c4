"""Numerical parity with the official DP3 implementation (weights, inputs and outputs in ../shared)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dp3_toolkit.policy import model as model_module
from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig, load_official_state_dict

# The largest difference measured is 1.1e-6 (UNet outputs); README.md states the same bound.
ATOL, RTOL = 2e-6, 1e-6
MODELS = [("simple_dp3", "simple_dp3", None), ("dp3_small", "dp3", (32, 64, 128))]


@pytest.fixture(params=MODELS, ids=[m[0] for m in MODELS])
def official(request, shared):
    name, variant, dims = request.param
    root = shared / "data" / "dp3_parity"
    if not (root / f"{name}_state_dict.pt").exists():
        pytest.skip("parity fixture not present")
    pol = DP3Policy(PolicyConfig(state_dim=9, action_dim=4, num_points=512, variant=variant, down_dims=dims))
    load_official_state_dict(pol, torch.load(root / f"{name}_state_dict.pt", weights_only=True))
    return name, root, pol.eval()


@pytest.fixture(params=[True, False], ids=["fast-kernels", "plain-kernels"])
def kernels(request):
    model_module.set_short_sequence_kernels(request.param)
    yield request.param
    model_module.set_short_sequence_kernels(True)


def test_unet_matches(official, kernels):
    name, root, pol = official
    u = np.load(root / f"{name}_unet_cases.npz")
    with torch.no_grad():
        for i in range(len(u["sample"])):
            out = pol.model(torch.tensor(u["sample"][i]), torch.tensor(u["timestep"][i]),
                            torch.tensor(u["global_cond"][i]))
            np.testing.assert_allclose(out.numpy(), u["output"][i], atol=ATOL, rtol=RTOL)


def test_normalizer_and_encoder_match(official):
    name, root, pol = official
    e = np.load(root / f"{name}_encoder_cases.npz")
    with torch.no_grad():
        for i in range(len(e["raw_point_cloud"])):
            pc, st = torch.tensor(e["raw_point_cloud"][i]), torch.tensor(e["raw_agent_pos"][i])
            np.testing.assert_allclose(pol.normalizer.normalize("point_cloud", pc).numpy(), e["norm_point_cloud"][i],
                                       atol=1e-6)
            np.testing.assert_allclose(pol.normalizer.normalize("agent_pos", st).numpy(), e["norm_agent_pos"][i],
                                       atol=1e-6)
            np.testing.assert_allclose(pol.encode(pc, st).numpy(), e["global_cond"][i], atol=ATOL, rtol=RTOL)


def test_predict_action_matches(official, kernels):
    name, root, pol = official
    p = np.load(root / f"{name}_predict_cases.npz")
    np.testing.assert_array_equal(p["scheduler_timesteps"], [90, 80, 70, 60, 50, 40, 30, 20, 10, 0])
    np.testing.assert_allclose(pol.noise_scheduler.alphas_cumprod.numpy(), p["scheduler_alphas_cumprod"], atol=1e-7)
    for i in range(len(p["initial_noise"])):
        obs = {"point_cloud": torch.tensor(p["point_cloud"][i]), "agent_pos": torch.tensor(p["agent_pos"][i])}
        r = pol.predict_action(obs, noise=torch.tensor(p["initial_noise"][i]))
        np.testing.assert_allclose(r["action_pred"].numpy(), p["action_pred"][i], atol=ATOL, rtol=RTOL)
        np.testing.assert_allclose(r["action"].numpy(), p["action"][i], atol=ATOL, rtol=RTOL)


def test_normalizer_fit_reproduces_official_parameters(official, shared):
    name, root, pol = official
    d = np.load(root / "synthetic_dataset.npz")
    from dp3_toolkit.policy.normalizer import Normalizer

    ours = Normalizer().fit({"action": d["action"], "agent_pos": d["agent_pos"], "point_cloud": d["point_cloud"]})
    for key in ("action", "agent_pos", "point_cloud"):
        for p in ("scale", "offset"):
            np.testing.assert_allclose(ours.params_dict[key][p].numpy(), pol.normalizer.params_dict[key][p].numpy(),
                                       rtol=1e-5, atol=1e-6)
