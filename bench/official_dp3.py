"""Train the official Simple DP3 code on one of our datasets, and turn its EMA weights into a dp3-toolkit checkpoint
that `dp3-eval` rolls out exactly as it rolls out ours (same scenes, same observation stream).

The official repository is not part of dp3-toolkit and nothing of it is copied here: this script imports it from a
checkout you point it at, in its own Python environment (`bench/official_env.sh` makes one), and records its commit.

    # 1. in the official environment: train (writes RUN/official.json and RUN/ema_state_dict.pt)
    OFFICIAL_PY bench/official_dp3.py train --official DIR/3D-Diffusion-Policy --dataset D.zarr --out RUN \\
        --epochs 500 --seed 0
    # 2. in ours: convert, then evaluate like any checkpoint
    .venv/bin/python bench/official_dp3.py convert RUN --dataset D.zarr
    .venv/bin/dp3-eval RUN/dp3_toolkit.pt --episodes 20 --seed 1000

Settings are the official `simple_dp3.yaml` apart from what a CPU run and our data need: the task block points its
`MetaworldDataset` (keys state, action, point_cloud) at our zarr with no env runner; horizon / n_obs_steps /
n_action_steps are set to ours (the paper's 4 / 2 / 3 unless given); `val_ratio` 0 so that it trains on the same
episodes as we do (its default holds one of ten out); device cpu, no DataLoader workers, wandb off. Modules the
official code imports but never calls on this path (pytorch3d, torchvision, wandb) are replaced by empty stand-ins,
and three typing names it imports through `diffusers.optimization` (re-exported by its pinned diffusers 0.11 only)
are put back there.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import types
from pathlib import Path


def _stub_modules() -> None:
    """Empty stand-ins for imports the official training path never uses (pytorch3d, torchvision) or that we turn
    off (wandb), and the names its scheduler helper expects from diffusers."""
    from importlib.machinery import ModuleSpec

    def stub(name: str) -> types.ModuleType:
        m = types.ModuleType(name)
        m.__spec__ = ModuleSpec(name, None)
        sys.modules[name] = m
        return m

    for name in ("pytorch3d", "pytorch3d.ops", "torchvision"):
        stub(name)
    sys.modules["pytorch3d"].ops = sys.modules["pytorch3d.ops"]

    class _Run:
        def log(self, *a, **k):
            pass

        def finish(self, *a, **k):
            pass

    wandb = stub("wandb")
    wandb.init = lambda *a, **k: _Run()
    wandb.config = types.SimpleNamespace(update=lambda *a, **k: None)
    wandb.log = lambda *a, **k: None
    # The official lr_scheduler.py imports typing names through diffusers.optimization, which diffusers 0.11 (its
    # pin) re-exported and current releases do not.
    import typing

    import diffusers.optimization as opt
    import torch

    opt.Union, opt.Optional, opt.Optimizer = typing.Union, typing.Optional, torch.optim.Optimizer


def train(args: argparse.Namespace) -> None:
    import numpy as np
    import zarr

    official = Path(args.official).resolve()
    _stub_modules()
    sys.path.insert(0, str(official))
    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    torch.set_num_threads(args.threads)
    root = zarr.open(str(args.dataset), "r")
    n_points = int(root["data"]["point_cloud"].shape[1])
    ds, da = int(root["data"]["state"].shape[1]), int(root["data"]["action"].shape[1])
    with initialize_config_dir(config_dir=str(official / "diffusion_policy_3d" / "config"), version_base=None):
        cfg = compose(config_name="simple_dp3", overrides=[
            f"horizon={args.horizon}", f"n_obs_steps={args.n_obs_steps}", f"n_action_steps={args.n_action_steps}",
            f"training.num_epochs={args.epochs}", f"training.seed={args.seed}", "training.device=cpu",
            "dataloader.num_workers=0", "dataloader.pin_memory=False", "val_dataloader.num_workers=0",
            "val_dataloader.pin_memory=False", "checkpoint.save_ckpt=True",
            f"training.checkpoint_every={max(1, args.epochs - 1)}", "logging.mode=disabled",
        ])
    OmegaConf.set_struct(cfg, False)
    cfg.task = OmegaConf.create({
        "name": "dp3_toolkit", "task_name": "dp3_toolkit", "env_runner": None,
        "shape_meta": {"obs": {"point_cloud": {"shape": [n_points, 3], "type": "point_cloud"},
                               "agent_pos": {"shape": [ds], "type": "low_dim"}}, "action": {"shape": [da]}},
        "dataset": {"_target_": "diffusion_policy_3d.dataset.metaworld_dataset.MetaworldDataset",
                    "zarr_path": str(Path(args.dataset).resolve()), "horizon": args.horizon,
                    "pad_before": args.n_obs_steps - 1, "pad_after": args.n_action_steps - 1, "seed": 42,
                    "val_ratio": args.val_ratio, "max_train_episodes": 90},
    })
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    sys.argv = [sys.argv[0]]
    import train as official_train  # the official 3D-Diffusion-Policy/train.py

    workspace = official_train.TrainDP3Workspace(cfg, output_dir=str(out))
    t0 = time.perf_counter()
    workspace.run()
    wall = time.perf_counter() - t0
    ckpt = torch.load(out / "checkpoints" / "latest.ckpt", map_location="cpu", weights_only=False)
    torch.save(ckpt["state_dicts"]["ema_model"], out / "ema_state_dict.pt")
    # a checkout's HEAD; a copy extracted with `git archive` has none, so OFFICIAL_COMMIT can say which it was
    commit = (subprocess.run(["git", "-C", str(official), "rev-parse", "HEAD"], capture_output=True,
                             text=True).stdout.strip() or os.environ.get("OFFICIAL_COMMIT")
              or "unknown (not a git checkout; set OFFICIAL_COMMIT)")
    info = {"official_commit": commit, "dataset": str(args.dataset), "epochs": args.epochs, "seed": args.seed,
            "horizon": args.horizon, "n_obs_steps": args.n_obs_steps, "n_action_steps": args.n_action_steps,
            "val_ratio": args.val_ratio, "global_step": int(workspace.global_step), "train_wall_s": round(wall, 1),
            "s_per_step": round(wall / max(1, workspace.global_step), 3), "num_points": n_points,
            "state_dim": ds, "action_dim": da, "numpy": np.__version__, "torch": torch.__version__}
    (out / "official.json").write_text(json.dumps(info, indent=2))
    print(json.dumps(info))


def convert(args: argparse.Namespace) -> None:
    import torch

    from dp3_toolkit.dataset.store import open_dataset
    from dp3_toolkit.policy.checkpoint import dataset_layout, dataset_meta, fingerprint, save_checkpoint
    from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig, load_official_state_dict

    run = Path(args.run)
    info = json.loads((run / "official.json").read_text())
    ds = open_dataset(args.dataset)
    layout = dataset_layout(ds)
    arrays = ds.load(["point_cloud", "state", "action"])
    pc = PolicyConfig(state_dim=layout["state_dim"], action_dim=layout["action_dim"],
                      num_points=layout["num_points"], horizon=info["horizon"], n_obs_steps=info["n_obs_steps"],
                      n_action_steps=info["n_action_steps"], state_names=layout["state_names"],
                      action_names=layout["action_names"])
    net = DP3Policy(pc)
    load_official_state_dict(net, torch.load(run / "ema_state_dict.pt", map_location="cpu"))
    sd = net.state_dict()
    save_checkpoint(run / "dp3_toolkit.pt", {
        "policy_config": pc.to_dict(), "train_config": {"official": info}, "model": sd,
        "ema": {"step": info["global_step"], "model": sd}, "step": info["global_step"], "epoch": info["epochs"],
        "dataset": str(args.dataset), "layout": layout,
        "fingerprint": fingerprint(ds.episode_ends, {"point_cloud": arrays["point_cloud"][..., :3],
                                                     "agent_pos": arrays["state"], "action": arrays["action"]}),
        **dataset_meta(ds), "saved_at": time.time(),
    })
    print(f"wrote {run / 'dp3_toolkit.pt'} (official commit {info['official_commit'][:7]}, "
          f"{info['global_step']} steps)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train the official code (run with the official environment's python)")
    t.add_argument("--official", required=True, help="the official checkout's 3D-Diffusion-Policy folder")
    t.add_argument("--dataset", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--epochs", type=int, required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--horizon", type=int, default=4)
    t.add_argument("--n-obs-steps", type=int, default=2)
    t.add_argument("--n-action-steps", type=int, default=3)
    t.add_argument("--val-ratio", type=float, default=0.0)
    t.add_argument("--threads", type=int, default=2)
    c = sub.add_parser("convert", help="the official EMA weights as a dp3-toolkit checkpoint (run with ours)")
    c.add_argument("run")
    c.add_argument("--dataset", required=True)
    args = ap.parse_args()
    train(args) if args.cmd == "train" else convert(args)


if __name__ == "__main__":
    main()
