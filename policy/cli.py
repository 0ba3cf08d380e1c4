"""Console entry points: ``dp3-train DATASET`` and ``dp3-eval CHECKPOINT``."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from dp3_toolkit.collect.sim.gl import choose_gl_backend

choose_gl_backend()

from dp3_toolkit.dataset.errors import DatasetError  # noqa: E402
from dp3_toolkit.policy.errors import PolicyError  # noqa: E402
from dp3_toolkit.policy.train import TrainConfig, train  # noqa: E402


def _default_out(dataset: str, variant: str) -> str:
    name = Path(dataset.rstrip("/")).name
    name = name[:-5] if name.endswith(".zarr") else name
    return str(Path("runs") / f"{name}-{variant}")


def _in_training_evaluator(episodes_seed: int = 1000):
    """Rollouts of the EMA policy in the dataset's task (None when the dataset names no built-in task)."""
    cache: dict = {}

    def evaluate(net, meta, episodes: int) -> float:
        import torch

        from dp3_toolkit.policy.deploy import Policy
        from dp3_toolkit.policy.evaluate import evaluate_policy, make_eval_task

        if "task" not in cache:
            cache["task"] = make_eval_task(meta)
        policy = Policy(net, meta, next(net.parameters()).device)
        with torch.no_grad():
            results = evaluate_policy(policy, cache["task"], list(range(episodes_seed, episodes_seed + episodes)))
        return sum(results) / max(1, len(results))

    return evaluate


def train_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dp3-train", description="Train DP3 or Simple DP3 on a dataset. Shapes, "
                                 "layouts, crop and point count come from the dataset; the recipe is the paper's.")
    ap.add_argument("dataset", nargs="+", help="dataset path(s) or fsspec URL(s): demonstrations and corrected rollouts "
                                               "(dp3-deploy --takeover --record) of one task train as one")
    ap.add_argument("--train-on", choices=("all", "human"), default="all",
                    help="all windows (default), or only those whose actions a human produced: every frame of a "
                         "demonstration, the takeovers of a corrected rollout (HG-DAgger); stored in the run")
    ap.add_argument("--variant", choices=("simple_dp3", "dp3"), default="simple_dp3")
    ap.add_argument("--out", help="run folder (default runs/<dataset>-<variant>)")
    ap.add_argument("--epochs", type=int, help="epochs (default: enough for --steps optimizer steps)")
    ap.add_argument("--steps", type=int, default=3000, help="optimizer steps when --epochs is not given")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1 ...")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--horizon", type=int, default=4, help="action chunk length H (a multiple of 4)")
    ap.add_argument("--n-obs-steps", type=int, default=2)
    ap.add_argument("--n-action-steps", type=int, default=3)
    ap.add_argument("--scheduler", choices=("ddim", "ddpm", "dpmsolver++"), default="ddim")
    ap.add_argument("--inference-steps", type=int, default=None,
                    help="denoising steps per plan. Default: 5 with DDIM on dp3-toolkit datasets, else the paper's 10")
    ap.add_argument("--eval-every", type=int, help="epochs between simulated rollouts (default: ~5 per run)")
    ap.add_argument("--eval-episodes", type=int, default=10, help="rollouts per evaluation (0: none)")
    ap.add_argument("--checkpoint-every", type=int, default=200, help="optimizer steps between checkpoints")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    ap.add_argument("--tensorboard", action="store_true")
    ap.add_argument("--wandb", action="store_true")
    ap.add_argument("--augment-shift", type=float, default=None, metavar="M",
                    help="translate each training window's scene by a random x/y offset up to M metres (points, "
                         "end-effector state and actions together). Default: 0.05 on dp3-toolkit datasets whose "
                         "state and action name ee_x/ee_y, else 0; 0 = the official recipe")
    ap.add_argument("--augment-rotate", type=float, default=None, metavar="DEG",
                    help="turn each training window's scene by a random angle up to DEG degrees about a vertical "
                         "axis (points, end-effector positions and orientations together); 0 = the official recipe")
    ap.add_argument("--state-min-range", type=float, default=None, metavar="R",
                    help="normalize agent_pos channels whose range in the demos is below R as if it were R. "
                         "Default: 0.1 on dp3-toolkit datasets, 0 (the official recipe) on others")
    ap.add_argument("--precision", choices=("fp32", "bf16", "fp16"), default="fp32",
                    help="mixed precision for forward and loss (weights, optimizer and EMA stay fp32; fp16 adds "
                         "gradient scaling); for GPUs with tensor cores")
    ap.add_argument("--threads", type=int, help="CPU threads for torch (default: all cores)")
    args = ap.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    out = args.out or _default_out(args.dataset[0], args.variant)
    cfg = TrainConfig(epochs=args.epochs, target_steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                      seed=args.seed, device=args.device, checkpoint_every=args.checkpoint_every,
                      eval_every=args.eval_every, eval_episodes=args.eval_episodes, tensorboard=args.tensorboard,
                      wandb=args.wandb, augment_shift=args.augment_shift, augment_rotate=args.augment_rotate,
                      state_min_range=args.state_min_range,
                      precision=args.precision, train_on=args.train_on)
    policy_cfg = {"variant": args.variant, "horizon": args.horizon, "n_obs_steps": args.n_obs_steps,
                  "n_action_steps": args.n_action_steps, "scheduler": args.scheduler,
                  "num_inference_steps": args.inference_steps}
    try:
        from dp3_toolkit.dataset.store import open_dataset
        from dp3_toolkit.collect.sim.tasks import TASKS

        ds = open_dataset(args.dataset[0])
        evaluate = _in_training_evaluator() if ds.attrs.get("task") in TASKS and args.eval_episodes > 0 else None
        summary = train(args.dataset if len(args.dataset) > 1 else args.dataset[0], out, policy_cfg, cfg,
                        resume=args.resume, evaluate=evaluate,
                        progress=sys.stderr.isatty() or os.environ.get("DP3_PROGRESS") == "1")
    except (PolicyError, DatasetError, ValueError) as exc:
        print(f"dp3-train: error: {exc}", file=sys.stderr)
        return 1
    if int(os.environ.get("RANK", 0)) == 0:
        sr = summary["success_rate"]
        print(f"trained {summary['steps']} steps ({summary['epochs']} epochs) in {summary['wall_s']:.0f} s; "
              f"final loss {summary['final_loss']:.4f}"
              + (f"; last success rate {100 * sr:.0f} %" if sr is not None else "")
              + f"\ncheckpoint: {summary['checkpoint']}")
    return 0


def eval_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dp3-eval", description="Roll a checkpoint out in its dataset's simulated task.")
    ap.add_argument("checkpoint")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="first scene seed")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--video", help="write the first episode as an MP4")
    ap.add_argument("--record", metavar="OUT.zarr",
                    help="write every rollout as an episode of a new dataset (observations, actions, planned "
                         "chunks) to browse with dp3-view")
    ap.add_argument("--json", help="also write the results as JSON")
    ap.add_argument("--export-onnx", help="write the denoiser as ONNX and exit")
    ap.add_argument("--inference-steps", type=int,
                    help="DDIM steps per plan (default: the checkpoint's — 5 on dp3-toolkit datasets, the paper's 10 "
                         "otherwise); fewer plan faster — measure success")
    args = ap.parse_args(argv)
    try:
        if args.export_onnx:
            from dp3_toolkit.policy.deploy import Policy

            print(f"wrote {Policy.load(args.checkpoint, device='cpu').export_onnx(args.export_onnx)}")
            return 0
        if args.episodes <= 0 or args.workers <= 0:
            raise ValueError("--episodes and --workers must be positive")
        from dp3_toolkit.policy.evaluate import evaluate_checkpoint

        r = evaluate_checkpoint(args.checkpoint, args.episodes, args.seed, args.workers, args.device, args.video,
                                args.record, inference_steps=args.inference_steps)
    except (PolicyError, DatasetError, ValueError) as exc:
        print(f"dp3-eval: error: {exc}", file=sys.stderr)
        return 1
    lo, hi = r["ci95"]
    print(f"{r['task']} ({r['robot']}): {r['successes']}/{r['episodes']} successful = {100 * r['success_rate']:.0f} % "
          f"(95 % CI {100 * lo:.0f}-{100 * hi:.0f} %), seeds {args.seed}-{args.seed + args.episodes - 1}")
    if args.record:
        print(f"recorded {r['episodes']} rollouts in {args.record} (dp3-view {args.record})")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))
    return 0
