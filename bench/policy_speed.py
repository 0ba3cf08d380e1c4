"""DP3 / Simple DP3 speed on this machine: inference (batch 1, H=4, 512 points, 10 DDIM steps) and one training
step (batch 128), our optimized path against an eager fp32 baseline of our own model in the same run.

Run: python bench/policy_speed.py [--variants simple_dp3 dp3] [--threads 2] [--repeats 20] [--bf16]
The baseline is the same network with the short-sequence kernel trimming off, FiLM computed inside every UNet call,
the diffusers scheduler stepping in Python and plain (per-parameter) AdamW/EMA loops — what the official
implementation does. The optimized inference is `predict_action` as shipped (`policy/sampler.py`: dense per-horizon
matrices, cached FiLM, DDIM as per-step coefficients, traced for small models); the optimized training step trims
kernels on length-1/2 sequences (exact), uses the winners-only max-pool backward, fused AdamW and foreach EMA.
Both run in one process with `retain_freed_memory` set, as `dp3-train` sets it on CPU (``--glibc-default`` leaves
glibc's allocator as it is). Inference is timed in alternating rounds (baseline, optimized, baseline, ...) and each round's ratio printed, since
this machine's speed drifts. Outputs of the two paths are compared. Official figures on a 2-core CPU
(`dp3-official.md` §11.3): Simple DP3 ≈ 49 ms per inference and ≈ 1.15 s per training step; DP3 ≈ 0.63 s.
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from dp3_toolkit.policy import model as model_module
from dp3_toolkit.policy.allocator import retain_freed_memory
from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig
from dp3_toolkit.policy.train import EMA


def build(variant: str) -> DP3Policy:
    torch.manual_seed(0)
    pol = DP3Policy(PolicyConfig(state_dim=9, action_dim=4, num_points=512, variant=variant))
    rng = np.random.default_rng(0)
    pol.normalizer.fit({"action": rng.normal(size=(100, 4)), "agent_pos": rng.normal(size=(100, 9)),
                        "point_cloud": rng.uniform(-1, 1, (100, 3))})
    return pol.eval()


def time_it(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def baseline_predict(pol: DP3Policy, obs, noise):
    """Eager reference: FiLM inside each UNet call, one scheduler step per timestep."""
    with torch.no_grad():
        cond = pol.encode(obs["point_cloud"], obs["agent_pos"])
        x = noise.clone()
        sched = pol.noise_scheduler
        sched.set_timesteps(pol.config.num_inference_steps)
        for t in sched.timesteps:
            x0 = pol.model(x, torch.full((1,), int(t)), cond)
            x = sched.step(x0, t, x).prev_sample
        return pol.normalizer.unnormalize("action", x)


def train_step_fn(pol: DP3Policy, batch, optimized: bool, amp: torch.dtype | None = None):
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6,
                            fused=optimized, foreach=False if not optimized else None)
    ema = EMA(pol, foreach=optimized)
    pol.train()

    def step():
        with torch.autocast("cpu", dtype=amp or torch.bfloat16, enabled=amp is not None):
            loss = pol.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.update(pol)

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="*", default=["simple_dp3", "dp3"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--train-repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3, help="alternating baseline/optimized inference rounds")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--bf16", action="store_true", help="also time the training step under bf16 autocast")
    ap.add_argument("--glibc-default", action="store_true",
                    help="leave glibc's allocator as it is (dp3-train sets retain_freed_memory on CPU)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if not args.glibc_default:
        print(f"retain_freed_memory: {retain_freed_memory()}")
    official = {"simple_dp3": (0.049, 1.15), "dp3": (0.63, 13.3)}
    for variant in args.variants:
        pol = build(variant)
        g = torch.Generator().manual_seed(1)
        obs = {"point_cloud": torch.rand(1, 2, 512, 3, generator=g), "agent_pos": torch.randn(1, 2, 9, generator=g)}
        noise = torch.randn(1, 4, 4, generator=g)
        reps = args.repeats if variant == "simple_dp3" else max(3, args.repeats // 4)
        o_inf, o_train = official[variant]
        model_module.set_short_sequence_kernels(False)
        ref = baseline_predict(pol, obs, noise)
        model_module.set_short_sequence_kernels(True)
        out = pol.predict_action(obs, noise=noise)["action_pred"]
        diff = float((out - ref).abs().max())
        ratios = []
        for r in range(args.rounds):
            model_module.set_short_sequence_kernels(False)
            t_base = time_it(lambda: baseline_predict(pol, obs, noise), reps)
            model_module.set_short_sequence_kernels(True)
            t_fast = time_it(lambda: pol.predict_action(obs, noise=noise), reps)
            ratios.append(t_base / t_fast)
            print(f"{variant}: inference round {r + 1}: baseline {1e3 * t_base:.1f} ms, optimized "
                  f"{1e3 * t_fast:.2f} ms -> {t_base / t_fast:.2f}x (official ≈ {1e3 * o_inf:.0f} ms: "
                  f"{o_inf / t_fast:.1f}x)")
        print(f"{variant}: inference {min(ratios):.2f}-{max(ratios):.2f}x (median {np.median(ratios):.2f}x) over "
              f"{args.rounds} rounds; max |Δ action| {diff:.1e}")
        if args.skip_train or (variant == "dp3" and args.train_repeats < 2):
            continue
        batch = {"point_cloud": torch.rand(128, 2, 512, 3, generator=g), "agent_pos": torch.randn(128, 2, 9, generator=g),
                 "action": torch.randn(128, 4, 4, generator=g)}
        model_module.set_short_sequence_kernels(False)
        p_base = copy.deepcopy(pol)
        tb = time_it(train_step_fn(p_base, batch, optimized=False), args.train_repeats, warmup=1)
        model_module.set_short_sequence_kernels(True)
        p_fast = copy.deepcopy(pol)
        tf = time_it(train_step_fn(p_fast, batch, optimized=True), args.train_repeats, warmup=1)
        print(f"{variant}: train step (B=128) baseline {tb:.3f} s, optimized {tf:.3f} s -> {tb / tf:.2f}x "
              f"(official ≈ {o_train:.2f} s: {o_train / tf:.1f}x)")
        if args.bf16:  # dp3-train --precision bf16: autocast, fp32 master weights (AMX tiles on recent Xeons)
            p_bf = copy.deepcopy(pol)
            tbf = time_it(train_step_fn(p_bf, batch, optimized=True, amp=torch.bfloat16), args.train_repeats,
                          warmup=1)
            print(f"{variant}: train step (B=128) bf16 autocast {tbf:.3f} s -> {tb / tbf:.2f}x baseline, "
                  f"{tf / tbf:.2f}x fp32 optimized")


if __name__ == "__main__":
    main()
