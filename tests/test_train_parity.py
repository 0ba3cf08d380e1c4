"""`dp3-train`'s own training step against thirty optimizer steps of the official DP3 training code
(`../shared/data/dp3_parity/train_steps_*.npz`): the same initial weights and normalizer, windows, noise and
timesteps; the losses, gradient norms, learning rates and the fingerprints of the final weights and EMA weights.

The step is `Trainer.train_step`, the code `Trainer.run` calls: the dataset is an official-layout zarr store (the
official generators' layout, no dp3-toolkit metadata, so the recipe is the paper's: no augmentation, no normalizer
floor), the trainer is built from it as `dp3-train` builds it, and only the fixture's noise and timesteps are handed
to the step in place of its own generator's draws.
"""

from __future__ import annotations

import numcodecs
import numpy as np
import pytest
import torch
import zarr

from dp3_toolkit.policy.dp3 import load_official_state_dict
from dp3_toolkit.policy.train import Trainer, TrainConfig

MODELS = [("simple_dp3", {"variant": "simple_dp3"}), ("dp3_small", {"variant": "dp3", "down_dims": (32, 64, 128)})]
#: The fixture's batches hold 16 of the 64 windows; a batch size of 22 makes 3 steps per epoch, so 10 epochs give the
#: official run's 30-step cosine schedule (10 warm-up steps). The trainer is never run by epochs here: every step
#: gets the fixture's own 16 windows.
BATCH_FOR_30_STEPS = 22


def _official_layout_store(path, synthetic) -> None:
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")
    comp = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=1)
    for key, src in (("point_cloud", "point_cloud"), ("state", "agent_pos"), ("action", "action")):
        v = synthetic[src]
        a = data.create_array(key, shape=v.shape, chunks=(100, *v.shape[1:]), dtype=v.dtype, compressors=comp)
        a[:] = v
    ends = meta.create_array("episode_ends", shape=(1,), chunks=(100,), dtype="int64", compressors=None)
    ends[:] = synthetic["episode_ends"]


def _fingerprint(tensor: torch.Tensor) -> np.ndarray:
    x = tensor.detach().double().flatten().cpu()
    g = torch.randn(x.numel(), generator=torch.Generator().manual_seed(1234), dtype=torch.float64)
    return np.array([x.sum().item(), x.norm().item(), (x @ g).item()])


def _assert_fingerprints(ours: dict[str, torch.Tensor], names, reference: np.ndarray, what: str) -> None:
    """≤ 1e-3 relative per tensor: the sum and the random projection relative to the tensor's own scale (its L2
    norm times √numel bounds either), the L2 norm relative to itself."""
    worst = 0.0
    for name, ref in zip(names, reference):
        t = ours[name]
        got = _fingerprint(t)
        scale = max(ref[1], 1e-12)
        err = np.abs(got - ref) / np.array([scale * np.sqrt(t.numel()), scale, scale * np.sqrt(t.numel())])
        worst = max(worst, float(err.max()))
        assert err.max() <= 1e-3, f"{what} {name}: ours {got}, official {ref}"
    return worst


@pytest.fixture(params=MODELS, ids=[m[0] for m in MODELS])
def official_run(request, shared, tmp_path):
    name, variant = request.param
    root = shared / "data" / "dp3_parity"
    steps_file = root / f"train_steps_{name}.npz"
    if not steps_file.exists():
        pytest.skip(f"{steps_file.name} not present")
    synthetic = np.load(root / "synthetic_dataset.npz")
    path = tmp_path / "synthetic.zarr"
    _official_layout_store(path, synthetic)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the fixture's thread count
    cfg = TrainConfig(target_steps=30, batch_size=BATCH_FOR_30_STEPS, warmup_steps=10, device="cpu",
                      eval_episodes=0, checkpoint_every=10**6)
    policy = {"num_inference_steps": 10, **variant}
    trainer = Trainer(str(path), tmp_path / "run", policy, cfg, resume=False)
    official = torch.load(root / f"{name}_state_dict.pt", weights_only=True)
    load_official_state_dict(trainer.policy, official)
    load_official_state_dict(trainer.ema.model, official)
    yield name, trainer, np.load(steps_file), official
    torch.set_num_threads(threads)


def test_training_step_matches_the_official_code(official_run):
    name, trainer, ref, official = official_run
    # the dataset's recipe is the paper's, the normalizer fitted on it is the official one, the windows are the
    # official SequenceSampler's in its order, and the schedule is the official one's length
    assert (trainer.data.shift, trainer.data.rotate, trainer.cfg.state_min_range) == (0.0, 0.0, 0.0)
    for key, value in trainer.policy.state_dict().items():
        if key.startswith("normalizer."):
            torch.testing.assert_close(value, official[key], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(trainer.data.index, ref["window_rows"])
    assert trainer.total_steps == len(ref["losses"]) == 30

    losses, grads, lrs = [], [], []
    for k in range(len(ref["losses"])):
        lrs.append(trainer.sched.get_last_lr()[0])
        losses.append(trainer.train_step(ref["windows"][k], None, noise=torch.from_numpy(ref["noise"][k]),
                                         timesteps=torch.from_numpy(ref["timesteps"][k])))
        sq = sum(p.grad.double().pow(2).sum() for p in trainer.policy.parameters() if p.grad is not None)
        grads.append(float(sq.sqrt()))
    np.testing.assert_allclose(losses, ref["losses"], rtol=1e-5)
    np.testing.assert_allclose(grads, ref["grad_norms"], rtol=1e-3)
    np.testing.assert_allclose(lrs, ref["lr"], rtol=1e-6, atol=1e-12)
    names = [str(n) for n in ref["tensor_names"]]
    _assert_fingerprints(trainer.policy.state_dict(), names, ref["final_fingerprint"], "weights")
    _assert_fingerprints(trainer.ema.model.state_dict(), names, ref["final_ema_fingerprint"], "EMA weights")


def test_the_ema_warm_up_is_the_official_one():
    """The official EMAModel's decay at its n-th update: 0 for n ≤ 2, then 1 − (n − 1)^−0.75 (≤ 0.9999)."""
    from dp3_toolkit.policy.train import EMA

    ema = EMA(torch.nn.Linear(2, 2))
    decays = []
    for _ in range(6):
        ema.step += 1
        decays.append(ema.decay())
    np.testing.assert_allclose(decays, [0, 0, 1 - 2 ** -0.75, 1 - 3 ** -0.75, 1 - 4 ** -0.75, 1 - 5 ** -0.75])
    ema.step = 10**9
    assert ema.decay() == 0.9999
