"""Simple DP3 speed, ours against the official code, alternating in one run on this machine.

Run (ours in .venv, the official code in its own environment, see bench/official_env.sh):
    .venv/bin/python bench/official_speed.py --official DIR/src/3D-Diffusion-Policy --official-python DIR/venv/bin/python

Both sides build Simple DP3 with the paper's shapes (H = 4, To = 2, 512 points, Ds = 9, Da = 4) and time, after
warm-up, the median of (a) one training step at batch 128 — loss, backward, AdamW, EMA — and (b) one inference,
batch 1, 10 DDIM steps, normalization included. Rounds alternate: ours in this process, then the official code in a
fresh subprocess of its environment (its start-up is not timed), so that drift of this noisy machine hits both
alike; each round's ratios are printed, then the range over rounds.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def median_time(fn, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def batches(torch):
    g = torch.Generator().manual_seed(1)
    train = {"point_cloud": torch.rand(128, 4, 512, 3, generator=g), "agent_pos": torch.randn(128, 4, 9, generator=g),
             "action": torch.randn(128, 4, 4, generator=g)}
    infer = {"point_cloud": torch.rand(1, 2, 512, 3, generator=g), "agent_pos": torch.randn(1, 2, 9, generator=g)}
    return train, infer


def time_ours(train_repeats: int, infer_repeats: int) -> dict[str, float]:
    import torch

    from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig
    from dp3_toolkit.policy.train import EMA

    torch.manual_seed(0)
    pol = DP3Policy(PolicyConfig(state_dim=9, action_dim=4, num_points=512))
    train, infer = batches(torch)
    pol.normalizer.fit({"action": train["action"].numpy(), "agent_pos": train["agent_pos"].numpy(),
                        "point_cloud": train["point_cloud"].numpy()})
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6, fused=True)
    ema = EMA(pol)
    gen = torch.Generator().manual_seed(0)
    batch = {**train, "point_cloud": train["point_cloud"][:, :2], "agent_pos": train["agent_pos"][:, :2]}

    def step():  # what dp3-train does per batch (it gathers only the To observation frames)
        loss = pol.compute_loss(batch, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.update(pol)

    pol.train()
    t_train = median_time(step, train_repeats, 1)
    net = ema.model
    t_infer = median_time(lambda: net.predict_action(infer, generator=gen), infer_repeats, 3)
    return {"train_step_s": t_train, "inference_s": t_infer}


def time_official(official: str, train_repeats: int, infer_repeats: int) -> dict[str, float]:
    """Runs inside the official environment (``--worker``)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from official_dp3 import _stub_modules

    _stub_modules()
    sys.path.insert(0, official)
    import hydra
    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("eval", eval, replace=True)
    with initialize_config_dir(config_dir=str(Path(official) / "diffusion_policy_3d" / "config"), version_base=None):
        cfg = compose(config_name="simple_dp3", overrides=["horizon=4", "n_obs_steps=2", "n_action_steps=3"])
    OmegaConf.set_struct(cfg, False)
    cfg.task.shape_meta = {"obs": {"point_cloud": {"shape": [512, 3], "type": "point_cloud"},
                                   "agent_pos": {"shape": [9], "type": "low_dim"}}, "action": {"shape": [4]}}
    from diffusion_policy_3d.model.common.normalizer import LinearNormalizer

    torch.manual_seed(0)
    policy = hydra.utils.instantiate(cfg.policy)
    ema_model = hydra.utils.instantiate(cfg.policy)
    train, infer = batches(torch)
    normalizer = LinearNormalizer()
    normalizer.fit(data={"action": train["action"], "agent_pos": train["agent_pos"],
                         "point_cloud": train["point_cloud"]}, last_n_dims=1, mode="limits")
    policy.set_normalizer(normalizer)
    ema_model.set_normalizer(normalizer)
    opt = hydra.utils.instantiate(cfg.optimizer, params=policy.parameters())
    ema = hydra.utils.instantiate(cfg.ema, model=ema_model)
    batch = {"obs": {"point_cloud": train["point_cloud"], "agent_pos": train["agent_pos"]}, "action": train["action"]}

    def step():  # the official train.py's per-batch work
        loss, _ = policy.compute_loss(batch)
        loss.backward()
        opt.step()
        opt.zero_grad()
        ema.step(policy)

    policy.train()
    t_train = median_time(step, train_repeats, 1)
    ema_model.eval()
    with torch.no_grad():
        t_infer = median_time(lambda: ema_model.predict_action(infer), infer_repeats, 3)
    return {"train_step_s": t_train, "inference_s": t_infer}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--official", required=True, help="the official checkout's 3D-Diffusion-Policy folder")
    ap.add_argument("--official-python", help="python of the official environment (needed unless --worker)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--train-repeats", type=int, default=5)
    ap.add_argument("--infer-repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    if args.worker:
        print(json.dumps(time_official(args.official, args.train_repeats, args.infer_repeats)))
        return
    commit = subprocess.run(["git", "-C", args.official, "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    print(f"official code at {args.official} (commit {commit or 'unknown'}), {args.threads} threads")
    train_r, infer_r = [], []
    for r in range(args.rounds):
        ours = time_ours(args.train_repeats, args.infer_repeats)
        out = subprocess.run([args.official_python, __file__, "--worker", "--official", args.official,
                              "--train-repeats", str(args.train_repeats), "--infer-repeats", str(args.infer_repeats),
                              "--threads", str(args.threads)], capture_output=True, text=True, check=True)
        theirs = json.loads(out.stdout.strip().splitlines()[-1])
        train_r.append(theirs["train_step_s"] / ours["train_step_s"])
        infer_r.append(theirs["inference_s"] / ours["inference_s"])
        print(f"round {r + 1}: train step ours {ours['train_step_s']:.3f} s, official {theirs['train_step_s']:.3f} s "
              f"-> {train_r[-1]:.2f}x; inference ours {1e3 * ours['inference_s']:.1f} ms, official "
              f"{1e3 * theirs['inference_s']:.1f} ms -> {infer_r[-1]:.2f}x", flush=True)
    print(f"Simple DP3 vs official: training step {min(train_r):.2f}-{max(train_r):.2f}x (median "
          f"{np.median(train_r):.2f}x), inference {min(infer_r):.2f}-{max(infer_r):.2f}x (median "
          f"{np.median(infer_r):.2f}x) over {args.rounds} rounds")


if __name__ == "__main__":
    main()
