"""Model internals: variant sizes, exact fast paths (short-sequence kernels, winners-only max-pool backward),
normalizer, configuration refusals."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from dp3_toolkit.policy import model as model_module
from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig
from dp3_toolkit.policy.model import ConditionalUnet1D, PointNetEncoder
from dp3_toolkit.policy.normalizer import Normalizer


def _params(m):
    return sum(p.numel() for n, p in m.named_parameters() if not n.startswith("normalizer"))


def test_simple_dp3_has_the_official_parameter_count():
    assert _params(DP3Policy(PolicyConfig(state_dim=9, action_dim=4, variant="simple_dp3"))) == 7_439_108


def test_dp3_has_the_official_parameter_count():
    with torch.device("meta"):
        unet = ConditionalUnet1D(4, 256, down_dims=(512, 1024, 2048), blocks_per_level=2)
    assert sum(p.numel() for p in unet.parameters()) == 255_074_436


@pytest.mark.parametrize("length", [1, 2, 4, 8])
def test_short_sequence_kernels_compute_the_same_unet(length):
    torch.manual_seed(0)
    unet = ConditionalUnet1D(3, 32, down_dims=(16, 32, 64), blocks_per_level=2).eval()
    x, t, g = torch.randn(2, 4 * length, 3), torch.tensor([5, 70]), torch.randn(2, 32)
    with torch.no_grad():
        model_module.set_short_sequence_kernels(False)
        ref = unet(x, t, g)
        model_module.set_short_sequence_kernels(True)
        fast = unet(x, t, g)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("rows", "points"), [(4096, 200), (450, 200), (4096, 211)])
def test_winners_only_backward_gives_the_same_gradients(rows, points, monkeypatch):
    """The same features and gradients as pooling over every point; the gradient-free pass that finds the
    winners gives exactly the full MLP's arg-max, in one block of clouds or in several (450 rows: 2 clouds of 200
    points a block, the last block short), by chunks of points (200 = 8 × 25) or without them (211, a prime)."""
    torch.manual_seed(0)
    monkeypatch.setattr(PointNetEncoder, "WINNER_ROWS", rows)
    enc = PointNetEncoder()
    pts = torch.rand(7, points, 3)
    pts[:, 150:] = 0.0  # zero padding: tied maxima
    with torch.no_grad():
        assert torch.equal(enc._winner_indices(pts), enc.mlp(pts).argmax(dim=1))
    grads = {}
    for fast in (False, True):
        model_module.set_short_sequence_kernels(fast)
        e = copy.deepcopy(enc)
        out = e(pts)
        (out * torch.linspace(-1, 1, out.shape[1])).sum().backward()
        grads[fast] = (out.detach(), {n: p.grad.clone() for n, p in e.named_parameters()})
    model_module.set_short_sequence_kernels(True)
    torch.testing.assert_close(grads[True][0], grads[False][0], atol=1e-6, rtol=1e-6)
    for n in grads[False][1]:
        torch.testing.assert_close(grads[True][1][n], grads[False][1][n], atol=1e-5, rtol=1e-4)


def test_fast_training_paths_follow_the_plain_training_trajectory():
    """Short-sequence kernels and the winners-only max-pool backward under training: 25 AdamW steps from the same
    weights on the same batches and noise end at the same weights as the plain convolutions and full max-pool."""
    torch.manual_seed(0)
    # a narrower UNet than the default: the fast paths act on the sequence length and the point count, not the width
    base = DP3Policy(PolicyConfig(state_dim=7, action_dim=7, num_points=64, down_dims=(64, 128, 256)))
    rng = np.random.default_rng(0)
    base.normalizer.fit({"action": rng.normal(size=(50, 7)), "agent_pos": rng.normal(size=(50, 7)),
                         "point_cloud": rng.uniform(-1, 1, (50, 3))})
    g = torch.Generator().manual_seed(1)
    batches = [{"point_cloud": torch.rand(16, 2, 64, 3, generator=g), "agent_pos": torch.randn(16, 2, 7, generator=g),
                "action": torch.randn(16, 4, 7, generator=g)} for _ in range(5)]
    for b in batches:
        b["point_cloud"][:, :, 48:] = 0.0  # zero padding, as in real clouds: tied maxima
    final = {}
    for fast in (False, True):
        model_module.set_short_sequence_kernels(fast)
        pol = copy.deepcopy(base).train()
        opt = torch.optim.AdamW(pol.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
        noise = torch.Generator().manual_seed(2)
        losses = []
        for step in range(25):
            loss = pol.compute_loss(batches[step % 5], noise)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        final[fast] = (losses, {n: p.detach().clone() for n, p in pol.named_parameters()})
    model_module.set_short_sequence_kernels(True)
    np.testing.assert_allclose(final[True][0], final[False][0], rtol=1e-4)
    start = dict(base.named_parameters())
    moved = max((p - start[n]).abs().max().item() for n, p in final[False][1].items())
    apart = max((final[True][1][n] - p).abs().max().item() for n, p in final[False][1].items())
    # Float reordering alone separates the runs slightly (Adam turns near-zero gradients into full-size steps):
    # seen 8e-6 after 25 steps against 2e-3 of training movement; a wrong gradient would move them by ~lr per step.
    assert moved > 1e-3 and apart < 0.01 * moved, (apart, moved)


def test_normalizer_limits_mode_and_floor():
    x = np.array([[0.0, 5.0, 1.0], [2.0, 5.0, 1.00001]])
    n = Normalizer().fit({"k": x})
    y = n.normalize("k", torch.tensor(x, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(y[:, 0], [-1, 1], atol=1e-6)
    np.testing.assert_allclose(y[:, 1], [0, 0], atol=1e-6)  # constant channel maps to 0
    back = n.unnormalize("k", torch.tensor(y)).numpy()
    np.testing.assert_allclose(back, x, atol=1e-5)
    f = Normalizer().fit({"k": x}, min_range={"k": 0.1})
    yf = f.normalize("k", torch.tensor(x, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(yf[:, 0], [-1, 1], atol=1e-6)  # wide channels are unchanged
    assert np.abs(yf[:, 2]).max() < 1e-3  # a nearly constant channel no longer blows up


@pytest.mark.parametrize("kwargs, msg", [({"horizon": 6}, "multiple of 4"), ({"horizon": 0}, "multiple of 4"),
                                         ({"n_obs_steps": 5}, "n_obs_steps"), ({"n_action_steps": 4}, "n_action_steps"),
                                         ({"variant": "big"}, "variant"), ({"scheduler": "euler"}, "scheduler")])
def test_bad_configurations_are_refused(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        PolicyConfig(state_dim=7, action_dim=7, **kwargs)


@pytest.mark.parametrize("scheduler", ["ddim", "ddpm", "dpmsolver++"])
def test_schedulers_sample_actions_in_range(scheduler):
    """DDIM and DDPM clip the predicted clean sample to [-1, 1], so even an untrained network's actions stay inside
    the demonstrations' per-channel range; DPM-Solver++ (no thresholding) is only required to be finite."""
    torch.manual_seed(0)
    pol = DP3Policy(PolicyConfig(state_dim=7, action_dim=7, num_points=64, scheduler=scheduler,
                                 num_inference_steps=10 if scheduler != "ddpm" else 100))
    actions = np.random.default_rng(0).uniform([0, -5, 10, 0, 0, 0, 0], [1, 5, 11, 1, 1, 1, 0.08], (50, 7))
    pol.normalizer.fit({"action": actions, "agent_pos": np.random.rand(50, 7), "point_cloud": np.random.rand(50, 3)})
    out = pol.predict_action({"point_cloud": torch.rand(3, 2, 64, 3), "agent_pos": torch.rand(3, 2, 7)})
    assert out["action"].shape == (3, 3, 7) and out["action_pred"].shape == (3, 4, 7)
    a = out["action_pred"].numpy()
    assert np.isfinite(a).all()
    if scheduler != "dpmsolver++":
        lo, hi = actions.min(0), actions.max(0)
        assert (a >= lo - 1e-5).all() and (a <= hi + 1e-5).all()
        assert (a.max(axis=(0, 1)) - a.min(axis=(0, 1)) > 0.05 * (hi - lo)).all()  # not collapsed to one value


@pytest.mark.parametrize("points", [512, 200, 211, 16])
def test_chunked_arg_max_is_the_first_maximum(points):
    """`_first_argmax` finds each column's first maximum, as `argmax`, with ties inside a chunk, across chunks
    and in a column of zeros."""
    torch.manual_seed(1)
    x = torch.randn(3, points, 40).relu_()
    x[:, points // 2 - 3:points // 2 - 1] = x[:, 1:3]  # two late rows tied with early ones
    x[:, points // 2:] = 0.0  # ties in every later chunk
    x[0, :, 5] = 0.0  # a column with all rows tied
    assert torch.equal(model_module._first_argmax(x), x.argmax(dim=1))
