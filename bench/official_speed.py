"""Simple DP3 (or DP3) speed, ours against the official code, alternating in one run on this machine.

Run (ours in .venv, the official code in its own environment, see bench/official_env.sh):
    .venv/bin/python bench/official_speed.py --official DIR/src/3D-Diffusion-Policy --official-python DIR/venv/bin/python

``--variants simple_dp3 dp3`` also times DP3 (the paper's widths) the same way, with half the training and a third
of the inference repeats (its steps take seconds on both sides). Ours is timed as `dp3-train` runs it: `Trainer.train_step` (window gathering and augmentation, loss, backward,
fused AdamW, the schedule, the EMA) on a real dataset (``--data``, default 10 scripted lift demos at 512 points
recorded now), in a process where the Trainer has set `retain_freed_memory`. The official code builds the model
from its own config (simple_dp3.yaml or dp3.yaml) with the same shapes (H = 4, To = 2, 512 points, the dataset's state and action sizes) and
times its train.py's per-batch work on a batch of the same size (128), once as it ships (glibc's default
allocator) and once with the same allocator settings given from outside (GLIBC_TUNABLES), so the ratio that is
only the allocator shows. Inference: batch 1, 10 DDIM steps, normalization included. Medians after warm-up.
Rounds alternate: ours in a fresh subprocess, then the official code in fresh subprocesses of its environment
(start-up not timed), so that drift of this noisy machine hits both alike; each round's ratios are printed, then
the range over rounds.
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


#: glibc settings equal to `dp3_toolkit.policy.allocator.retain_freed_memory`, given from outside a process.
RETAIN_TUNABLES = "glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647"


def batches(torch, state_dim: int = 9, action_dim: int = 4):
    g = torch.Generator().manual_seed(1)
    train = {"point_cloud": torch.rand(128, 4, 512, 3, generator=g),
             "agent_pos": torch.randn(128, 4, state_dim, generator=g),
             "action": torch.randn(128, 4, action_dim, generator=g)}
    infer = {"point_cloud": torch.rand(1, 2, 512, 3, generator=g), "agent_pos": torch.randn(1, 2, state_dim, generator=g)}
    return train, infer


def time_ours(data: str, train_repeats: int, infer_repeats: int, variant: str = "simple_dp3") -> dict[str, float]:
    """`dp3-train`'s own step on DATA (runs inside ``--worker ours``)."""
    import tempfile

    import torch
    from dp3_toolkit.policy.train import TrainConfig, Trainer
    from step_breakdown import draw  # this script's folder is on sys.path: it runs as a script

    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(target_steps=1500, eval_episodes=0, device="cpu", seed=0)
        tr = Trainer(data, tmp, {"horizon": 4, "n_obs_steps": 2, "n_action_steps": 3, "num_inference_steps": 10,
                                   "variant": variant},
                     cfg, resume=False)
        rng = np.random.default_rng(0)
        tr.policy.train()

        def step():  # one batch of Trainer.run: a shuffled slice of windows, its augmentation, train_step
            tr.train_step(*draw(tr, rng))

        t_train = median_time(step, train_repeats, 1)
        net = tr.ema.model
        _, infer = batches(torch, tr.pconf.state_dim, tr.pconf.action_dim)
        gen = torch.Generator().manual_seed(0)
        t_infer = median_time(lambda: net.predict_action(infer, generator=gen), infer_repeats, 3)
    return {"train_step_s": t_train, "inference_s": t_infer, "state_dim": tr.pconf.state_dim,
            "action_dim": tr.pconf.action_dim, "batch_size": tr.cfg.batch_size}


def time_official(official: str, train_repeats: int, infer_repeats: int, state_dim: int,
                  action_dim: int, variant: str = "simple_dp3") -> dict[str, float]:
    """Runs inside the official environment (``--worker official``)."""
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
        cfg = compose(config_name=variant, overrides=["horizon=4", "n_obs_steps=2", "n_action_steps=3"])
    OmegaConf.set_struct(cfg, False)
    cfg.task.shape_meta = {"obs": {"point_cloud": {"shape": [512, 3], "type": "point_cloud"},
                                   "agent_pos": {"shape": [state_dim], "type": "low_dim"}},
                           "action": {"shape": [action_dim]}}
    from diffusion_policy_3d.model.common.normalizer import LinearNormalizer

    torch.manual_seed(0)
    policy = hydra.utils.instantiate(cfg.policy)
    ema_model = hydra.utils.instantiate(cfg.policy)
    train, infer = batches(torch, state_dim, action_dim)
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


def worker(args: list[str], env: dict[str, str] | None = None, python: str = sys.executable) -> dict:
    out = subprocess.run([python, __file__, *args], capture_output=True, text=True, env=env)
    if out.returncode:
        raise SystemExit(f"{' '.join(args[:2])} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--official", required=True, help="the official checkout's 3D-Diffusion-Policy folder")
    ap.add_argument("--official-python", help="python of the official environment (needed unless --worker)")
    ap.add_argument("--variants", nargs="+", choices=("simple_dp3", "dp3"), default=["simple_dp3"])
    ap.add_argument("--variant", choices=("simple_dp3", "dp3"), default="simple_dp3", help=argparse.SUPPRESS)
    ap.add_argument("--data", help="the dataset our step trains on (default: 10 scripted lift demos recorded now)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--train-repeats", type=int, default=5)
    ap.add_argument("--infer-repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--worker", choices=("ours", "official"), help=argparse.SUPPRESS)
    ap.add_argument("--dims", type=int, nargs=2, default=(9, 4), help=argparse.SUPPRESS)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    if args.worker == "official":
        print(json.dumps(time_official(args.official, args.train_repeats, args.infer_repeats, *args.dims,
                                       variant=args.variant)))
        return
    if args.worker == "ours":
        print(json.dumps(time_ours(args.data, args.train_repeats, args.infer_repeats, args.variant)))
        return
    import os
    import tempfile

    commit = subprocess.run(["git", "-C", args.official, "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    print(f"official code at {args.official} (commit {commit or 'unknown'}), {args.threads} threads")
    tuned = {**os.environ, "GLIBC_TUNABLES": RETAIN_TUNABLES}
    names = {"simple_dp3": "Simple DP3", "dp3": "DP3"}
    summary = []
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = str(Path(tmp) / "lift.zarr")
            subprocess.run([str(Path(sys.executable).parent / "dp3-collect"), "--source", "scripted", "--episodes",
                            "10", "--num-points", "512", "--out", data, "--no-mcap"], check=True, capture_output=True)
        for variant in args.variants:
            train_reps, infer_reps = args.train_repeats, args.infer_repeats
            if variant == "dp3":  # seconds per training step on both sides
                train_reps, infer_reps = max(2, train_reps // 2), max(5, infer_reps // 3)
            reps = ["--train-repeats", str(train_reps), "--infer-repeats", str(infer_reps),
                    "--threads", str(args.threads), "--official", args.official, "--variant", variant]
            ratios: dict[str, list[float]] = {"train": [], "train_tuned": [], "infer": []}
            for r in range(args.rounds):
                ours = worker(["--worker", "ours", "--data", data, *reps])
                dims = ["--dims", str(ours["state_dim"]), str(ours["action_dim"])]
                theirs = worker(["--worker", "official", *reps, *dims], python=args.official_python)
                tuned_t = worker(["--worker", "official", *reps, *dims], env=tuned, python=args.official_python)
                ratios["train"].append(theirs["train_step_s"] / ours["train_step_s"])
                ratios["train_tuned"].append(tuned_t["train_step_s"] / ours["train_step_s"])
                ratios["infer"].append(theirs["inference_s"] / ours["inference_s"])
                print(f"{names[variant]} round {r + 1}: train step ours {ours['train_step_s']:.3f} s, official "
                      f"{theirs['train_step_s']:.3f} s -> {ratios['train'][-1]:.2f}x (official with our allocator "
                      f"settings {tuned_t['train_step_s']:.3f} s -> {ratios['train_tuned'][-1]:.2f}x); inference ours "
                      f"{1e3 * ours['inference_s']:.1f} ms, official {1e3 * theirs['inference_s']:.1f} ms -> "
                      f"{ratios['infer'][-1]:.2f}x", flush=True)
            summary.append(f"{names[variant]} vs official over {args.rounds} rounds: training step "
                           f"{span(ratios['train'])}; against the official code with our allocator settings "
                           f"{span(ratios['train_tuned'])}; inference {span(ratios['infer'])}")
    print("\n".join(summary))


def span(v: list[float]) -> str:
    return f"{min(v):.2f}-{max(v):.2f}x (median {np.median(v):.2f}x)"

if __name__ == "__main__":
    main()
