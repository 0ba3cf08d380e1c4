"""The flat DDIM sampler: dense convolution matrices, DDIM coefficients read off diffusers, and `predict_action`
through it against the module-by-module path (rebuilt when weights change, skipped where it does not apply)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from dp3_toolkit.policy import model as model_module
from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig, make_scheduler
from dp3_toolkit.policy.sampler import FlatSampler, _conv, ddim_coefficients


@pytest.mark.parametrize("length", [1, 2, 4, 8])
@pytest.mark.parametrize("layer", [nn.Conv1d(6, 5, 5, padding=2), nn.Conv1d(6, 5, 1), nn.Conv1d(6, 6, 3, 2, 1),
                                   nn.ConvTranspose1d(6, 6, 4, 2, 1)], ids=["k5", "k1", "down", "up"])
def test_conv_matrices_compute_the_convolution(layer, length):
    torch.manual_seed(0)
    x = torch.randn(3, 6, length)
    with torch.no_grad():
        want = layer(x)  # (B, C_out, L_out)
        (m, b), out_len = _conv(layer, length)
        assert out_len == want.shape[-1]
        torch.testing.assert_close(F.linear(x.flatten(1), m, b), want.flatten(1), atol=1e-6, rtol=1e-6)
        (m, b), _ = _conv(layer, length, time_major_input=True, time_major_output=True)
        got = F.linear(x.transpose(1, 2).flatten(1), m, b)
        torch.testing.assert_close(got, want.transpose(1, 2).flatten(1), atol=1e-6, rtol=1e-6)


def test_ddim_coefficients_reproduce_the_scheduler_step():
    sched = make_scheduler("ddim")
    sched.set_timesteps(10)
    steps = [int(t) for t in sched.timesteps]
    coeffs = ddim_coefficients(sched, steps)
    g = torch.Generator().manual_seed(3)
    for t, (a, c, b) in zip(steps, coeffs):
        x0, x = 2 * torch.randn(5, 4, generator=g), torch.randn(5, 4, generator=g)
        want = sched.step(x0, t, x).prev_sample
        torch.testing.assert_close(a * x0.clamp(-1, 1) + c * x0 + b * x, want, atol=1e-6, rtol=1e-6)
    assert coeffs[-1] == pytest.approx((1.0, 0.0, 0.0), abs=1e-6)  # alpha_bar_prev = 1 after the last step


def test_a_stochastic_scheduler_is_refused():
    sched = make_scheduler("ddpm")
    sched.set_timesteps(10)
    with pytest.raises(ValueError, match="not affine"):
        ddim_coefficients(sched, [int(t) for t in sched.timesteps])


def _policy(variant="simple_dp3", dims=None, horizon=4, scheduler="ddim"):
    torch.manual_seed(0)
    pol = DP3Policy(PolicyConfig(state_dim=7, action_dim=5, num_points=64, variant=variant, down_dims=dims,
                                 horizon=horizon, scheduler=scheduler))
    rng = np.random.default_rng(0)
    pol.normalizer.fit({"action": rng.normal(size=(50, 5)), "agent_pos": rng.normal(size=(50, 7)),
                        "point_cloud": rng.uniform(-1, 1, (50, 3))})
    return pol.eval()


def _obs(b, seed=1):
    g = torch.Generator().manual_seed(seed)
    return ({"point_cloud": torch.rand(b, 2, 64, 3, generator=g), "agent_pos": torch.randn(b, 2, 7, generator=g)},
            torch.randn(b, 4, 5, generator=g))


def _both(pol, obs, noise):
    fast = pol.predict_action(obs, noise=noise[:, : pol.config.horizon])["action_pred"]
    pol.fast_sampling = False
    ref = pol.predict_action(obs, noise=noise[:, : pol.config.horizon])["action_pred"]
    pol.fast_sampling = True
    return fast, ref


@pytest.mark.parametrize("variant,dims", [("simple_dp3", None), ("dp3", (32, 64, 128))], ids=["simple", "dp3"])
@pytest.mark.parametrize("batch", [1, 3])
def test_predict_action_through_the_flat_sampler_matches_the_modules(variant, dims, batch):
    pol = _policy(variant, dims)
    obs, noise = _obs(batch)
    fast, ref = _both(pol, obs, noise)
    assert pol._fast, "the flat sampler was not used"
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)


def test_horizon_eight_is_served_and_twelve_falls_back():
    pol = _policy(horizon=8)
    obs, _ = _obs(1)
    noise = torch.randn(1, 8, 5)
    fast, ref = _both(pol, obs, noise)
    assert pol._fast
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)
    pol = _policy(horizon=12)
    out = pol.predict_action(obs, noise=torch.randn(1, 12, 5))["action_pred"]
    assert not pol._fast and out.shape == (1, 12, 5)


def test_other_schedulers_and_the_plain_kernels_use_the_module_path():
    obs, noise = _obs(1)
    pol = _policy(scheduler="dpmsolver++")
    pol.predict_action(obs, noise=noise)
    assert not pol._fast
    pol = _policy()
    model_module.set_short_sequence_kernels(False)
    try:
        pol.predict_action(obs, noise=noise)
    finally:
        model_module.set_short_sequence_kernels(True)
    assert not pol._fast


def test_the_sampler_is_rebuilt_when_the_weights_change():
    pol = _policy()
    obs, noise = _obs(1)
    before = pol.predict_action(obs, noise=noise)["action_pred"]
    with torch.no_grad():  # an in-place update, as the optimizer and the EMA do
        torch._foreach_mul_(list(pol.model.parameters()), 1.1)
    fast, ref = _both(pol, obs, noise)
    assert not torch.allclose(fast, before)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)
    other = _policy()
    other.load_state_dict(pol.state_dict())
    torch.testing.assert_close(other.predict_action(obs, noise=noise)["action_pred"], fast, atol=1e-6, rtol=1e-6)


def test_a_policy_with_a_built_sampler_deep_copies():
    pol = _policy()
    obs, noise = _obs(1)
    out = pol.predict_action(obs, noise=noise)["action_pred"]
    twin = copy.deepcopy(pol)
    assert not twin._fast
    torch.testing.assert_close(twin.predict_action(obs, noise=noise)["action_pred"], out)


def test_flat_sampler_alone_equals_the_unet_loop():
    pol = _policy("dp3", (32, 64, 128))
    sched = pol.noise_scheduler
    sched.set_timesteps(10)
    steps = [int(t) for t in sched.timesteps]
    sampler = FlatSampler(pol.model, sched, steps, 4)
    g = torch.Generator().manual_seed(5)
    x, cond = torch.randn(2, 4, 5, generator=g), torch.randn(2, pol.obs_encoder.output_dim * 2, generator=g)
    with torch.no_grad():
        ref = x.clone()
        for t in steps:
            ref = sched.step(pol.model(ref, torch.full((2,), t), cond), t, ref).prev_sample
        torch.testing.assert_close(sampler(x, cond), ref, atol=1e-5, rtol=1e-5)
