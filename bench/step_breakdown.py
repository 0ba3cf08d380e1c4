"""Where one `dp3-train` step's time goes on this machine, beside the machine's own fp32 matrix-product rate.

Run: .venv/bin/python bench/step_breakdown.py --data DATASET.zarr [--variant simple_dp3] [--steps 20]

The step is `Trainer.train_step`'s work split into its parts, each timed around the same calls the trainer makes:
window gathering and augmentation (`data.batch`), the loss's forward pass (the point encoder's gradient-free
winner pass, the encoder as a whole, the UNet), the backward pass, AdamW with the schedule, the EMA update. Medians
over ``--steps`` steps after 5 warm-up steps, in a process that keeps freed memory as `dp3-train` does. The GEMM
probe times the winner pass's largest product (4096 × 128 by 128 × 256) before and after, so step times measured on
different days can be compared through it (this machine's rate moved 2–5× between sessions). Last, the floating-point
work of one step's loss and backward is counted (`torch.utils.flop_counter`, matrix products and convolutions), whole
and the UNet's share, with the time it would take at the probe's faster rate: the step's floor if every product ran
at that rate and nothing else cost anything.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch


def gemm_gflops(repeats: int = 40) -> float:
    """The machine's fp32 rate on the winner pass's largest product, at the process's thread count."""
    x, w, b = torch.randn(4096, 128), torch.randn(256, 128), torch.randn(256)
    for _ in range(3):
        torch.nn.functional.linear(x, w, b)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.nn.functional.linear(x, w, b)
        ts.append(time.perf_counter() - t0)
    return 4096 * 128 * 256 * 2 / float(np.median(ts)) / 1e9


def draw(tr, rng: np.random.Generator) -> tuple[np.ndarray, np.random.Generator | None]:
    """One batch's windows and augmentation generator, shaped like `Trainer.run`'s (a batch-size slice of shuffled
    windows; a generator only when the recipe augments) but drawn from ``rng`` and the step, not the epoch's
    shard. `bench/official_speed.py` times our step on the same draw."""
    windows = rng.permutation(len(tr.data))[: tr.cfg.batch_size]
    aug = np.random.default_rng([0, 0, tr.step]) if tr.data.shift or tr.data.rotate else None
    return windows, aug


def next_batch(tr, rng: np.random.Generator):
    """The training batch of `draw`'s windows, augmented when the recipe augments."""
    return tr.data.batch(*draw(tr, rng))


def step_flops(tr, rng: np.random.Generator) -> tuple[float, float]:
    """Floating-point operations of one step's loss and backward: all of them, and the UNet's."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        tr.model(next_batch(tr, rng), tr.gen).backward()
    tr.opt.zero_grad(set_to_none=True)
    counts = counter.get_flop_counts()
    unet = [k for k in counts if k.endswith(".model")]
    return float(counter.get_total_flops()), float(sum(counts[unet[0]].values())) if unet else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a dp3-toolkit dataset (e.g. 10 scripted lift demos at 512 points)")
    ap.add_argument("--variant", default="simple_dp3", choices=["simple_dp3", "dp3"])
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()

    from dp3_toolkit.policy.train import TrainConfig, Trainer

    before = gemm_gflops()
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(args.data, tmp, {"horizon": 4, "n_obs_steps": 2, "n_action_steps": 3, "variant": args.variant},
                     TrainConfig(target_steps=1500, eval_episodes=0, device="cpu", seed=0), resume=False)
        tr.policy.train()
        extractor, unet = tr.policy.obs_encoder.extractor, tr.policy.model
        parts: dict[str, list[float]] = {}
        starts: dict[str, float] = {}

        def timed(name: str):
            def pre(*_):
                starts[name] = time.perf_counter()

            def post(*_):
                parts.setdefault(name, []).append(time.perf_counter() - starts[name])
            return pre, post

        for module, name in ((extractor, "encoder forward (all of it)"), (unet, "UNet forward")):
            pre, post = timed(name)
            module.register_forward_pre_hook(pre)
            module.register_forward_hook(post)
        winner_pass = extractor._winner_indices

        def timed_winner_pass(points: torch.Tensor) -> torch.Tensor:
            t0 = time.perf_counter()
            out = winner_pass(points)
            parts.setdefault("  of it: gradient-free winner pass", []).append(time.perf_counter() - t0)
            return out

        extractor._winner_indices = timed_winner_pass
        rng = np.random.default_rng(0)

        def lap(name: str, t0: float) -> float:
            t = time.perf_counter()
            parts.setdefault(name, []).append(t - t0)
            return t

        for i in range(5 + args.steps):
            if i == 5:
                parts.clear()
            t_step = t0 = time.perf_counter()
            batch = next_batch(tr, rng)
            t0 = lap("windows and augmentation", t0)
            loss = tr.model(batch, tr.gen)
            t0 = lap("forward (loss)", t0)
            tr.opt.zero_grad(set_to_none=True)
            loss.backward()
            t0 = lap("backward", t0)
            tr.opt.step()
            tr.sched.step()
            t0 = lap("AdamW and schedule", t0)
            tr.ema.update(tr.policy)
            tr.step += 1
            lap("EMA", t0)
            lap("step", t_step)
        flops, unet_flops = step_flops(tr, rng)
    after = gemm_gflops()
    step = float(np.median(parts["step"]))
    print(f"{args.variant}, batch {tr.cfg.batch_size}, {torch.get_num_threads()} threads; GEMM probe "
          f"{before:.0f} / {after:.0f} GFLOPS (before / after)")
    order = ["windows and augmentation", "forward (loss)", "encoder forward (all of it)",
             "  of it: gradient-free winner pass", "UNet forward", "backward", "AdamW and schedule", "EMA", "step"]
    for name in order:
        v = float(np.median(parts[name]))
        print(f"{name:38s} {1e3 * v:8.1f} ms  {100 * v / step:5.1f} %")
    rate = max(before, after) * 1e9
    print(f"products and convolutions: {flops / 1e9:.1f} GFLOP per step (UNet {unet_flops / 1e9:.1f}); at "
          f"{rate / 1e9:.0f} GFLOPS {1e3 * flops / rate:.0f} ms, {100 * flops / rate / step:.0f} % of the step")


if __name__ == "__main__":
    main()
