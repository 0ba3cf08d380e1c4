"""The trainer behind ``dp3-train``: data, optimisation, EMA, logging, checkpoints, resume, periodic rollouts, DDP.

Everything the model needs is read from the dataset: shapes, state/action layouts, point count, crop and camera
(stored in the checkpoint so deployment processes clouds the same way). Recipe (the paper's): AdamW lr 1e-4,
betas (0.95, 0.999), weight decay 1e-6, cosine schedule with 500 warm-up steps stepped per batch, EMA with power
0.75 (max 0.9999) whose weights are evaluated and deployed, batch 128, MSE on x0. One addition, on by default
and off with ``augment_shift=0``: each training window is translated in x/y by a random offset of up to 5 cm (its
points, its TCP state and its absolute TCP actions alike), which teaches the policy that moving the object moves the
grasp; with 10 demonstrations it is what generalizes to unseen cube positions on lift (40 % → 85 %, three seeds);
on pour the official recipe is better (70 % against 47 %: bench/RESULTS.md).

Batches are gathered straight from in-memory arrays with DP3's window semantics (edge padding, To − 1 frames before
and Ta − 1 after each episode), loading only the To observation frames the encoder uses. The shuffling order is a
function of (seed, epoch) and the noise generator is checkpointed, so a run killed at any point resumes from its last
checkpoint and continues exactly as if it had not stopped.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from dp3_toolkit.dataset.store import Dataset, open_dataset
from dp3_toolkit.dataset.windows import window_index
from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig

CHECKPOINT_FORMAT = "dp3-toolkit/checkpoint-1"
#: The default translation augmentation (m). With 10 demos it lifts lift from 40 % to 85 % (mean of 3 seeds); on
#: hand_lift and drill its 3-seed means (67 %, 55 %) match the official recipe's first seed; on pour the official
#: recipe is better (70 % against 47 %; bench/RESULTS.md).
AUTO_SHIFT = 0.05


#: --precision: the autocast dtype of forward and loss (None: plain fp32).
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


class TrainingError(Exception):
    """A dataset, checkpoint or setting the trainer refuses, with the reason and the fix."""


@dataclass
class TrainConfig:
    epochs: int | None = None  # None: enough epochs for `target_steps` optimizer steps
    target_steps: int = 3000
    batch_size: int = 128
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    ema_power: float = 0.75
    seed: int = 0
    device: str = "auto"
    checkpoint_every: int = 200  # optimizer steps
    eval_every: int | None = None  # epochs; None: about 5 evaluations per run
    eval_episodes: int = 10
    log_every: int = 10  # optimizer steps
    state_min_range: float = 0.1  # normalizer floor for agent_pos channels (0 = the official behaviour)
    # metres: random x/y translation of each training window; None = 0.05 when the state and action carry the TCP's
    # ee_x/ee_y (else 0); 0 = the official recipe
    augment_shift: float | None = None
    # fp32 (the official recipe), bf16 or fp16: autocast for forward and loss; weights, optimizer and EMA stay fp32;
    # fp16 adds a gradient scaler. Meant for GPUs (tensor cores); bf16 also runs on CPUs with bf16 support.
    precision: str = "fp32"
    tensorboard: bool = False
    wandb: bool = False


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainingError(f"--device {device}: CUDA is not available on this machine; use --device cpu")
    return torch.device(device)


class EMA:
    """Exponential moving average of the weights with DP3's warm-up: decay(k) = 1 − (1 + k)^−power, ≤ 0.9999."""

    def __init__(self, model: torch.nn.Module, power: float = 0.75, max_value: float = 0.9999,
                 foreach: bool = True) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power = power
        self.max_value = max_value
        self.step = 0
        self.foreach = foreach

    def decay(self) -> float:
        k = self.step - 1
        if k <= 0:
            return 0.0
        return float(min(max(1 - (1 + k) ** -self.power, 0.0), self.max_value))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.step += 1
        d = self.decay()
        src = dict(model.named_parameters())
        ema, cur, copy_ = [], [], []
        for name, p in self.model.named_parameters():
            s = src[name]
            (ema if s.requires_grad else copy_).append(p)
            (cur if s.requires_grad else copy_).append(s)
        if self.foreach and ema:
            torch._foreach_lerp_(ema, cur, 1.0 - d)
        else:
            for e, c in zip(ema, cur):
                e.mul_(d).add_(c, alpha=1.0 - d)
        for e, c in zip(copy_[0::2], copy_[1::2]):
            e.copy_(c)

    def state_dict(self) -> dict[str, Any]:
        return {"step": self.step, "model": self.model.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.step = int(state["step"])
        self.model.load_state_dict(state["model"])


def cosine_lr(step: int, warmup: int, total: int) -> float:
    """diffusers' cosine schedule with warm-up, as a multiplier of the base learning rate."""
    if step < warmup:
        return step / max(1, warmup)
    progress = (step - warmup) / max(1, total - warmup)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))


# ---- data -------------------------------------------------------------------------------------------------


def dataset_fingerprint(ds: Dataset) -> str:
    h = hashlib.sha256()
    h.update(np.asarray(ds.episode_ends, np.int64).tobytes())
    for k in ("state", "action"):
        if k in ds.keys:
            h.update(np.ascontiguousarray(ds.load([k])[k]).tobytes())
    return h.hexdigest()[:16]


def dataset_layout(ds: Dataset) -> dict[str, Any]:
    """What a checkpoint must agree with to be used on (or resumed with) a dataset."""
    a = ds.attrs
    return {
        "state_dim": int(ds.data["state"].shape[1]),
        "action_dim": int(ds.data["action"].shape[1]),
        "num_points": int(ds.data["point_cloud"].shape[1]),
        "point_channels": int(ds.data["point_cloud"].shape[2]),
        "state_names": list(a.get("state_names") or []),
        "action_names": list(a.get("action_names") or []),
    }


class TrainingData:
    """The dataset's arrays in memory (on the training device when they fit) and DP3's window index."""

    def __init__(self, ds: Dataset, cfg: PolicyConfig, device: torch.device, shift: float | None = 0.0) -> None:
        for key in ("point_cloud", "state", "action"):
            if key not in ds.keys:
                raise TrainingError(f"{ds.path}: no data/{key}; DP3 needs point_cloud, state and action")
        if ds.n_episodes == 0:
            raise TrainingError(f"{ds.path}: the dataset has no episodes; record some with dp3-collect first")
        arrays = ds.load(["point_cloud", "state", "action"])
        for key, a in arrays.items():
            bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
            if bad.any():
                raise TrainingError(f"{ds.path}: data/{key} has NaN or inf at frame {int(np.argmax(bad))}; "
                                    f"fix or delete that episode (dp3-dataset validate / delete)")
        self.arrays = {"point_cloud": arrays["point_cloud"][..., :3].astype(np.float32),
                       "agent_pos": arrays["state"].astype(np.float32),
                       "action": arrays["action"].astype(np.float32)}
        self.index = window_index(ds.episode_ends, cfg.horizon, cfg.n_obs_steps - 1, cfg.n_action_steps - 1)
        self.horizon, self.n_obs = cfg.horizon, cfg.n_obs_steps
        self.device = device
        self.tensors = {k: torch.from_numpy(v).to(device) for k, v in self.arrays.items()}
        if shift is None:  # automatic: translate when the layout says where x and y are
            try:
                self.shift_channels = self._shift_channels(ds)
                self.shift = AUTO_SHIFT
            except TrainingError:
                self.shift_channels, self.shift = {}, 0.0
        else:
            self.shift = float(shift)
            self.shift_channels = self._shift_channels(ds) if self.shift > 0 else {}

    @staticmethod
    def _shift_channels(ds: Dataset) -> dict[str, list[int]]:
        """Which channels hold world x/y, per key, for translation augmentation (refused when unknown)."""
        names = {"agent_pos": list(ds.attrs.get("state_names") or []),
                 "action": list(ds.attrs.get("action_names") or [])}
        out = {"point_cloud": [0, 1]}
        for key, n in names.items():
            if key == "action" and ds.attrs.get("action_mode", "absolute") != "absolute":
                continue  # delta actions do not change under a translation of the scene
            if "ee_x" not in n or "ee_y" not in n:
                raise TrainingError(f"{ds.path}: --augment-shift needs end-effector channels ee_x/ee_y in the "
                                    f"{'state' if key == 'agent_pos' else 'action'} names ({n}); train without it")
            out[key] = [n.index("ee_x"), n.index("ee_y")]
        return out

    def normalizer_data(self) -> dict[str, np.ndarray]:
        """The arrays the normalizer is fitted on: widened by ±shift on the translated channels."""
        if not self.shift:
            return self.arrays
        out = {}
        for key, a in self.arrays.items():
            flat = a.reshape(-1, a.shape[-1])
            lo, hi = flat.min(0).copy(), flat.max(0).copy()
            for c in self.shift_channels.get(key, []):
                lo[c] -= self.shift
                hi[c] += self.shift
            out[key] = np.concatenate([flat, lo[None], hi[None]])
        return out

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, windows: np.ndarray, rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """Windows as tensors; with ``shift`` set, each window's scene is translated in x/y by a random offset
        (points, end-effector state and absolute end-effector actions alike), drawn from ``rng``."""
        b0, b1, s0 = (self.index[windows, i][:, None] for i in range(3))
        frames = np.clip(b0 + np.arange(self.horizon)[None] - s0, b0, b1 - 1)
        idx = torch.from_numpy(frames).to(self.device)
        obs_idx = idx[:, : self.n_obs]
        out = {"point_cloud": self.tensors["point_cloud"][obs_idx], "agent_pos": self.tensors["agent_pos"][obs_idx],
               "action": self.tensors["action"][idx]}
        if self.shift and rng is not None:
            d = torch.from_numpy(rng.uniform(-self.shift, self.shift, (len(windows), 2)).astype(np.float32))
            d = d.to(self.device)
            for key, ch in self.shift_channels.items():  # gathered tensors are fresh copies: shift in place
                x = out[key]
                x[..., ch] += d.view(len(windows), *([1] * (x.dim() - 2)), 2)
        return out


# ---- logging ----------------------------------------------------------------------------------------------


class RunLog:
    """metrics.jsonl + metrics.csv, optional TensorBoard / Weights & Biases, and PNG plots."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, resume: bool) -> None:
        self.dir = run_dir
        self.jsonl = run_dir / "metrics.jsonl"
        self.csv = run_dir / "metrics.csv"
        if not resume:
            for p in (self.jsonl, self.csv):
                p.unlink(missing_ok=True)
        self.tb = None
        self.wandb = None
        if cfg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tensorboard"))
            except ImportError:
                print("dp3-train: --tensorboard needs the tensorboard package; continuing without it")
        if cfg.wandb:
            try:
                import wandb

                self.wandb = wandb.init(project="dp3-toolkit", dir=str(run_dir), config=asdict(cfg), resume="allow")
            except ImportError:
                print("dp3-train: --wandb needs the wandb package; continuing without it")

    def write(self, row: dict[str, Any]) -> None:
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
        new = not self.csv.exists()
        with open(self.csv, "a") as f:
            if new:
                f.write("step,epoch,kind,loss,lr,success_rate,wall_s\n")
            f.write(",".join(str(row.get(k, "")) for k in ("step", "epoch", "kind", "loss", "lr", "success_rate",
                                                           "wall_s")) + "\n")
        for k in ("loss", "lr", "success_rate"):
            if k in row and row[k] is not None:
                if self.tb is not None:
                    self.tb.add_scalar(k, row[k], row["step"])
                if self.wandb is not None:
                    self.wandb.log({k: row[k]}, step=row["step"])

    def rows(self) -> list[dict[str, Any]]:
        if not self.jsonl.exists():
            return []
        return [json.loads(line) for line in self.jsonl.read_text().splitlines() if line.strip()]

    def plot(self) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = self.rows()
        train = [r for r in rows if r["kind"] == "train"]
        evals = [r for r in rows if r["kind"] == "eval"]
        for series, key, label, name, scale in ((train, "loss", "training loss (MSE)", "loss.png", 1.0),
                                                (evals, "success_rate", "success rate (%)", "success.png", 100.0)):
            if not series:
                continue
            fig, ax = plt.subplots(figsize=(6, 3.5))
            ax.plot([r["step"] for r in series], [scale * r[key] for r in series], marker="o" if scale != 1 else None)
            if key == "loss":
                ax.set_yscale("log")
            else:
                ax.set_ylim(-5, 105)
            ax.set_xlabel("optimizer step")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            fig.tight_layout()
            fig.savefig(self.dir / name, dpi=100)
            plt.close(fig)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


# ---- checkpoints ------------------------------------------------------------------------------------------


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise TrainingError(f"{p}: no such checkpoint file")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=False)
    except Exception as exc:
        raise TrainingError(f"{p}: cannot be read as a checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise TrainingError(f"{p}: not a dp3-toolkit checkpoint (official state dicts load with "
                            f"dp3_toolkit.policy.dp3.load_official_state_dict)")
    return ckpt


# ---- the run ----------------------------------------------------------------------------------------------


def _dist_info() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def train(
    dataset_path: str,
    run_dir: str | os.PathLike,
    policy_config: dict[str, Any] | None = None,
    cfg: TrainConfig | None = None,
    resume: bool = False,
    evaluate: Callable[[DP3Policy, dict[str, Any], int], float] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train on a dataset; returns a summary. ``evaluate(policy, checkpoint_meta, episodes)`` gives a success rate."""
    cfg = cfg or TrainConfig()
    rank, world, local_rank = _dist_info()
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and cfg.device != "cpu" else "gloo"
        dist.init_process_group(backend)
    device = resolve_device(cfg.device)
    if device.type == "cuda" and world > 1:
        device = torch.device(f"cuda:{local_rank}")
        torch.cuda.set_device(device)
    run_dir = Path(run_dir)
    ckpt_path = run_dir / "latest.pt"
    ds = open_dataset(dataset_path)
    layout = dataset_layout(ds) if {"state", "action", "point_cloud"} <= set(ds.keys) else None
    if layout is None:
        raise TrainingError(f"{dataset_path}: DP3 needs data/point_cloud, data/state and data/action")
    start: dict[str, Any] | None = None
    if resume:
        if not ckpt_path.exists():
            raise TrainingError(f"{run_dir}: nothing to resume (no latest.pt); start without --resume")
        start = load_checkpoint(ckpt_path, device)
        if start["layout"] != layout:
            raise TrainingError(f"{ckpt_path} was trained on a different dataset layout ({start['layout']}); "
                                f"{dataset_path} has {layout}")
        pc = start["policy_config"]
        tc = dict(start["train_config"])
        tc.update({k: v for k, v in asdict(cfg).items() if k in ("device", "eval_every", "eval_episodes",
                                                                  "tensorboard", "wandb", "log_every")})
        cfg = TrainConfig(**{**tc, "betas": tuple(tc["betas"])})
    else:
        if ckpt_path.exists():
            raise TrainingError(f"{run_dir} already holds a run (latest.pt); use --resume to continue it or "
                                f"choose another --out")
        pc = {"state_dim": layout["state_dim"], "action_dim": layout["action_dim"],
              "num_points": layout["num_points"], "state_names": layout["state_names"],
              "action_names": layout["action_names"], **(policy_config or {})}
    try:
        pconf = PolicyConfig(**pc)
    except (TypeError, ValueError) as exc:
        raise TrainingError(str(exc)) from exc
    if cfg.precision not in PRECISIONS:
        raise TrainingError(f"--precision {cfg.precision}: choose one of {', '.join(PRECISIONS)}")
    torch.manual_seed(cfg.seed)
    policy = DP3Policy(pconf).to(device)
    data = TrainingData(ds, pconf, device, shift=cfg.augment_shift)
    cfg = replace(cfg, augment_shift=data.shift)  # the resolved value goes into config.json and the checkpoint
    if not start:
        policy.normalizer.fit(data.normalizer_data(),
                              min_range={"agent_pos": cfg.state_min_range})
    steps_per_epoch = max(1, math.ceil(len(data) / (cfg.batch_size * world)))
    epochs = cfg.epochs or max(1, math.ceil(cfg.target_steps / steps_per_epoch))
    total_steps = epochs * steps_per_epoch
    eval_every = cfg.eval_every or max(1, epochs // 5)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay,
                            fused=device.type in ("cpu", "cuda"))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: cosine_lr(s, cfg.warmup_steps, total_steps))
    ema = EMA(policy, power=cfg.ema_power)
    amp_dtype = PRECISIONS[cfg.precision]
    scaler = torch.amp.GradScaler(device.type, enabled=cfg.precision == "fp16")
    gen = torch.Generator(device=device).manual_seed(cfg.seed * 1000 + rank)
    step, epoch0, batch0 = 0, 0, 0
    if start:
        policy.load_state_dict(start["model"])
        ema.load_state_dict(start["ema"])
        opt.load_state_dict(start["optimizer"])
        sched.load_state_dict(start["lr_scheduler"])
        gen.set_state(start["generator"].cpu() if device.type == "cpu" else start["generator"])
        if start.get("grad_scaler"):
            scaler.load_state_dict(start["grad_scaler"])
        step, epoch0, batch0 = start["step"], start["epoch"], start["batch_in_epoch"]
    model = policy
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(policy, device_ids=[device.index] if device.type == "cuda"
                                                          else None)
    meta = {
        "dataset": str(dataset_path),
        "fingerprint": dataset_fingerprint(ds),
        "layout": layout,
        "task": ds.attrs.get("task"),
        "robot": ds.attrs.get("robot"),
        "control_hz": ds.attrs.get("control_hz"),
        "camera": ds.attrs.get("camera"),
        "crop_box": ds.attrs.get("crop_box"),
        "action_mode": ds.attrs.get("action_mode", "absolute"),
        "mujoco_version": ds.attrs.get("mujoco_version"),
    }
    run_dir.mkdir(parents=True, exist_ok=True)
    log = RunLog(run_dir, cfg, resume) if rank == 0 else None
    if rank == 0:
        resolved = {"dataset": meta, "policy": pconf.to_dict(), "train": {**asdict(cfg), "epochs": epochs,
                    "steps_per_epoch": steps_per_epoch, "total_steps": total_steps, "eval_every": eval_every},
                    "world_size": world, "device": str(device)}
        (run_dir / "config.json").write_text(json.dumps(resolved, indent=2, default=str))

    def checkpoint(epoch: int, batch_in_epoch: int) -> None:
        if rank != 0:
            return
        save_checkpoint(ckpt_path, {
            "format": CHECKPOINT_FORMAT, "policy_config": pconf.to_dict(), "train_config": asdict(cfg),
            "model": policy.state_dict(), "ema": ema.state_dict(), "optimizer": opt.state_dict(),
            "lr_scheduler": sched.state_dict(), "generator": gen.get_state(), "grad_scaler": scaler.state_dict(),
            "step": step, "epoch": epoch,
            "batch_in_epoch": batch_in_epoch, "layout": layout, **meta, "saved_at": time.time(),
        })

    from tqdm import tqdm

    bar = tqdm(total=total_steps, initial=step, desc="dp3-train", unit="step",
               disable=not progress or rank != 0, dynamic_ncols=True)
    t_start = time.perf_counter()
    losses: list[float] = []
    best = None
    last_eval = None
    policy.train()
    for epoch in range(epoch0, epochs):
        order = np.random.default_rng([cfg.seed, epoch]).permutation(len(data))
        shard = order[rank::world]
        for b in range(batch0 if epoch == epoch0 else 0, steps_per_epoch):
            windows = shard[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            if len(windows) == 0:
                continue
            aug = np.random.default_rng([cfg.seed, epoch, b, rank]) if data.shift else None
            with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                loss = model(data.batch(windows, aug), gen)
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            sched.step()
            ema.update(policy)
            step += 1
            losses.append(loss.detach().item())
            bar.update(1)
            if step % cfg.log_every == 0 or step == total_steps:
                lr = sched.get_last_lr()[0]
                mean = float(np.mean(losses[-cfg.log_every:]))
                bar.set_postfix(loss=f"{mean:.4f}", lr=f"{lr:.1e}", epoch=epoch)
                if log:
                    log.write({"kind": "train", "step": step, "epoch": epoch, "loss": mean, "lr": lr,
                               "wall_s": round(time.perf_counter() - t_start, 2)})
            if step % cfg.checkpoint_every == 0:
                checkpoint(epoch, b + 1)
        done_epoch = epoch + 1
        is_last = done_epoch == epochs
        if evaluate is not None and rank == 0 and (done_epoch % eval_every == 0 or is_last):
            t0 = time.perf_counter()
            rate = evaluate(ema.model, meta, cfg.eval_episodes)
            last_eval = rate
            best = rate if best is None else max(best, rate)
            log.write({"kind": "eval", "step": step, "epoch": epoch, "success_rate": rate,
                       "wall_s": round(time.perf_counter() - t_start, 2), "eval_s": round(time.perf_counter() - t0, 1)})
            bar.write(f"epoch {done_epoch}/{epochs} step {step}: success rate {100 * rate:.0f} % "
                      f"({cfg.eval_episodes} episodes)")
            policy.train()
        if log and (is_last or done_epoch % eval_every == 0):
            log.plot()
    checkpoint(epochs, 0)
    bar.close()
    if log:
        log.plot()
        log.close()
    if world > 1:
        dist.barrier()
    return {"steps": step, "epochs": epochs, "final_loss": float(np.mean(losses[-10:])) if losses else None,
            "success_rate": last_eval, "best_success_rate": best, "wall_s": time.perf_counter() - t_start,
            "checkpoint": str(ckpt_path)}
