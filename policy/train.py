"""The trainer behind ``dp3-train``: optimisation, EMA, checkpoints and resume, periodic rollouts, DDP.

Everything the model needs is read from the dataset: shapes, state/action layouts, point count, crop, camera and
point-cloud processing (stored in the checkpoint, so deployment processes clouds the same way). The recipe is the
paper's: AdamW lr 1e-4, betas (0.95, 0.999), weight decay 1e-6, cosine schedule with 500 warm-up steps stepped per
batch, EMA with power 0.75 (max 0.9999) whose weights are evaluated and deployed, batch 128, MSE on x0. On
datasets recorded by dp3-toolkit two additions are on by default (`recipe_defaults`): a floor on the normalizer's
range for ``agent_pos`` channels and translation augmentation of each window; on datasets without our metadata
(the official generators') the defaults are the paper's recipe exactly.

The shuffling order is a function of (seed, epoch) and the noise generator is checkpointed, so a run killed at any
point resumes from its last checkpoint and continues exactly as if it had not stopped. With ``torchrun`` every rank
reads an equal share of each epoch (the order is wrapped to a multiple of the world size, as PyTorch's
DistributedSampler does), so every rank takes part in every gradient all-reduce whatever the dataset size.
"""

from __future__ import annotations

import copy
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
from dp3_toolkit.policy.allocator import retain_freed_memory
from dp3_toolkit.policy.checkpoint import (
    CHECKPOINT_FORMAT,
    dataset_layout,
    dataset_meta,
    fingerprint_change,
    load_checkpoint,
    resolve_device,
    save_checkpoint,
)
from dp3_toolkit.policy.data import TrainingData, demonstrated_yaw_spread, rotate_channels, shift_channels
from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig
from dp3_toolkit.policy.errors import TrainingError
from dp3_toolkit.policy.runlog import RunLog

#: The translation augmentation (m) used by default on datasets whose layout names ee_x/ee_y.
AUTO_SHIFT = 0.05
#: The yaw augmentation (degrees) used by default when the demonstrations end at yaws spread over more than
#: YAW_SPREAD_FOR_ROTATE degrees (the demonstrator turns the tool to each scene).
AUTO_ROTATE = 15.0
YAW_SPREAD_FOR_ROTATE = 10.0
#: The normalizer floor (range) for agent_pos channels used by default on dp3-toolkit datasets.
AUTO_STATE_MIN_RANGE = 0.1
#: Denoising steps per plan: the paper's (PolicyConfig's default, 10) on datasets without dp3-toolkit metadata and
#: with other schedulers, 5 with DDIM on ours (the same success on the four built-in tasks, three seeds each, and
#: half the plan's latency; bench/RESULTS.md "Deploy loop").
PAPER_INFERENCE_STEPS = PolicyConfig.num_inference_steps
AUTO_INFERENCE_STEPS = 5
#: --precision: the autocast dtype of forward and loss (None: plain fp32).
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
#: Settings a resumed run takes from the command line instead of from its checkpoint.
RESUME_OVERRIDES = ("device", "eval_every", "eval_episodes", "tensorboard", "wandb", "log_every")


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
    # normalizer floor for agent_pos channels (0 = the official behaviour); None = automatic (`recipe_defaults`)
    state_min_range: float | None = None
    # metres: random x/y translation of each training window; None = automatic (`recipe_defaults`); 0 = official
    augment_shift: float | None = None
    # degrees: random turn of each window about a vertical axis; None = automatic (`recipe_defaults`); 0 = official
    augment_rotate: float | None = None
    # fp32 (the official recipe), bf16 or fp16: autocast for forward and loss; weights, optimizer and EMA stay fp32;
    # fp16 adds a gradient scaler. Meant for GPUs (tensor cores); bf16 also runs on CPUs with bf16 support.
    precision: str = "fp32"
    # which windows train: "all", or "human" — only those whose actions a human produced (HG-DAgger on corrections)
    train_on: str = "all"
    tensorboard: bool = False
    wandb: bool = False


def recipe_defaults(ds: Dataset, scheduler: str = "ddim") -> dict[str, float | int]:
    """The automatic values of the settings left at None, chosen from the dataset (and, for the step count, the
    sampler) alone (no per-task flags)."""
    if not ds.attrs.get("schema_version"):  # no dp3-toolkit metadata (the official generators'): the paper's recipe
        return {"augment_shift": 0.0, "augment_rotate": 0.0, "state_min_range": 0.0,
                "num_inference_steps": PAPER_INFERENCE_STEPS}
    try:
        shift_channels(ds)
        shift = AUTO_SHIFT
    except TrainingError:
        shift = 0.0
    rotate = 0.0
    if demonstrated_yaw_spread(ds) > YAW_SPREAD_FOR_ROTATE:
        try:
            rotate_channels(ds)
            rotate = AUTO_ROTATE
        except TrainingError:
            pass
    return {"augment_shift": shift, "augment_rotate": rotate, "state_min_range": AUTO_STATE_MIN_RANGE,
            "num_inference_steps": AUTO_INFERENCE_STEPS if scheduler == "ddim" else PAPER_INFERENCE_STEPS}


class EMA:
    """Exponential moving average of the weights with DP3's warm-up: at its n-th update the decay is 0 for n ≤ 2 and
    1 − (n − 1)^−power after that, at most 0.9999 — the official EMAModel's (update_after_step 0, inv_gamma 1)."""

    def __init__(self, model: torch.nn.Module, power: float = 0.75, max_value: float = 0.9999,
                 foreach: bool = True) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power = power
        self.max_value = max_value
        self.step = 0
        self.foreach = foreach

    def decay(self) -> float:
        k = self.step - 2  # the official code computes the decay from the count of updates before this one, less one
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


def epoch_shard(n: int, seed: int, epoch: int, rank: int, world: int) -> np.ndarray:
    """This rank's windows for an epoch: a (seed, epoch) permutation wrapped to a multiple of ``world`` so that every
    rank gets the same number (and so the same number of batches)."""
    order = np.random.default_rng([seed, epoch]).permutation(n)
    order = np.concatenate([order, order[: (-n) % world]])
    return order[rank::world]


def _distributed(cfg: TrainConfig) -> tuple[int, int, torch.device]:
    rank, world, local_rank = (int(os.environ.get(k, d)) for k, d in (("RANK", 0), ("WORLD_SIZE", 1),
                                                                       ("LOCAL_RANK", 0)))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() and cfg.device != "cpu" else "gloo")
    device = resolve_device(cfg.device)
    if device.type == "cuda" and world > 1:
        device = torch.device(f"cuda:{local_rank}")
        torch.cuda.set_device(device)
    return rank, world, device


class Trainer:
    """One training run: `Trainer(...).run()`. Construction resolves the settings (new run or resume), loads the
    data and builds the policy, optimizer, schedule and EMA; `run` is the loop."""

    def __init__(self, dataset_path: str | list[str], run_dir: str | os.PathLike,
                 policy_config: dict[str, Any] | None, cfg: TrainConfig, resume: bool) -> None:
        self.rank, self.world, self.device = _distributed(cfg)
        if self.device.type == "cpu":  # CPU steps otherwise re-fault their activations' pages every step
            retain_freed_memory()
        self.run_dir = Path(run_dir)
        self.ckpt_path = self.run_dir / "latest.pt"
        paths = [dataset_path] if isinstance(dataset_path, (str, os.PathLike)) else list(dataset_path)
        datasets = [open_dataset(p) for p in paths]
        ds = datasets[0]
        layout = dataset_layout(ds)
        _check_compatible(datasets, layout)
        dataset_path = str(paths[0])
        start = self._resume_state(dataset_path, layout) if resume else None
        if start is None and self.ckpt_path.exists():
            raise TrainingError(f"{self.run_dir} already holds a run (latest.pt); use --resume to continue it or "
                                f"choose another --out")
        if start:  # the run's own settings, apart from how it is run
            tc = {**start["train_config"], **{k: getattr(cfg, k) for k in RESUME_OVERRIDES}}
            cfg = TrainConfig(**{**tc, "betas": tuple(tc["betas"])})
            pc = start["policy_config"]
        else:
            auto = recipe_defaults(ds, (policy_config or {}).get("scheduler", PolicyConfig.scheduler))
            steps = auto.pop("num_inference_steps")
            cfg = replace(cfg, **{k: v for k, v in auto.items() if getattr(cfg, k) is None})
            pc = {"state_dim": layout["state_dim"], "action_dim": layout["action_dim"],
                  "num_points": layout["num_points"], "state_names": layout["state_names"],
                  "action_names": layout["action_names"], **(policy_config or {})}
            if pc.get("num_inference_steps") is None:
                pc["num_inference_steps"] = steps
        if cfg.precision not in PRECISIONS:
            raise TrainingError(f"--precision {cfg.precision}: choose one of {', '.join(PRECISIONS)}")
        try:
            self.pconf = PolicyConfig(**pc)
        except (TypeError, ValueError) as exc:
            raise TrainingError(str(exc)) from exc
        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        self.policy = DP3Policy(self.pconf).to(self.device)
        self.data = TrainingData(datasets, self.pconf, self.device, shift=cfg.augment_shift,
                                 rotate=cfg.augment_rotate, train_on=cfg.train_on)
        if start:
            change = fingerprint_change(start.get("fingerprint"), self.data.fingerprint)
            if change:
                raise TrainingError(f"{dataset_path} changed since {self.run_dir} started ({change}); resuming "
                                    f"would keep the old normalizer and window count. Start a new run on it "
                                    f"(another --out, without --resume)")
        else:
            self.policy.normalizer.fit(self.data.normalizer_data(), min_range={"agent_pos": cfg.state_min_range})
        self.steps_per_epoch = max(1, math.ceil(math.ceil(len(self.data) / self.world) / cfg.batch_size))
        self.epochs = cfg.epochs or max(1, math.ceil(cfg.target_steps / self.steps_per_epoch))
        self.total_steps = self.epochs * self.steps_per_epoch
        self.eval_every = cfg.eval_every or max(1, self.epochs // 5)
        self.opt = torch.optim.AdamW(self.policy.parameters(), lr=cfg.lr, betas=cfg.betas,
                                     weight_decay=cfg.weight_decay, fused=self.device.type in ("cpu", "cuda"))
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.opt, lambda s: cosine_lr(s, cfg.warmup_steps, self.total_steps))
        self.ema = EMA(self.policy, power=cfg.ema_power)
        self.amp_dtype = PRECISIONS[cfg.precision]
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=cfg.precision == "fp16")
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed * 1000 + self.rank)
        self.step, self.epoch0, self.batch0 = 0, 0, 0
        if start:
            self._restore(start)
        self.model: torch.nn.Module = self.policy
        if self.world > 1:
            self.model = torch.nn.parallel.DistributedDataParallel(
                self.policy, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.meta = {"dataset": str(dataset_path), "fingerprint": self.data.fingerprint, "layout": layout,
                     **dataset_meta(ds)}
        if len(paths) > 1:
            self.meta["datasets"] = [str(p) for p in paths]
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log = RunLog(self.run_dir, cfg, resume) if self.rank == 0 else None
        if self.rank == 0:
            resolved = {"dataset": self.meta, "policy": self.pconf.to_dict(),
                        "train": {**asdict(cfg), "epochs": self.epochs, "steps_per_epoch": self.steps_per_epoch,
                                  "total_steps": self.total_steps, "eval_every": self.eval_every,
                                  "windows": len(self.data), "windows_available": self.data.windows_available,
                                  "human_frames": int(self.data.human.sum()), "frames": int(len(self.data.human))},
                        "world_size": self.world, "device": str(self.device)}
            (self.run_dir / "config.json").write_text(json.dumps(resolved, indent=2, default=str))

    def _resume_state(self, dataset_path: str, layout: dict[str, Any]) -> dict[str, Any]:
        if not self.ckpt_path.exists():
            raise TrainingError(f"{self.run_dir}: nothing to resume (no latest.pt); start without --resume")
        start = load_checkpoint(self.ckpt_path, self.device)
        if start["format"] != CHECKPOINT_FORMAT:
            raise TrainingError(f"{self.ckpt_path} was written by an older dp3-toolkit ({start['format']}); it can "
                                f"be deployed but not resumed: start a new run (another --out)")
        if start["layout"] != layout:
            raise TrainingError(f"{self.ckpt_path} was trained on a different dataset layout ({start['layout']}); "
                                f"{dataset_path} has {layout}")
        return start

    def _restore(self, start: dict[str, Any]) -> None:
        self.policy.load_state_dict(start["model"])
        self.ema.load_state_dict(start["ema"])
        self.opt.load_state_dict(start["optimizer"])
        self.sched.load_state_dict(start["lr_scheduler"])
        self.gen.set_state(start["generator"].cpu() if self.device.type == "cpu" else start["generator"])
        if start.get("grad_scaler"):
            self.scaler.load_state_dict(start["grad_scaler"])
        self.step, self.epoch0, self.batch0 = start["step"], start["epoch"], start["batch_in_epoch"]

    def checkpoint(self, epoch: int, batch_in_epoch: int) -> None:
        if self.rank != 0:
            return
        save_checkpoint(self.ckpt_path, {
            "policy_config": self.pconf.to_dict(), "train_config": asdict(self.cfg),
            "model": self.policy.state_dict(), "ema": self.ema.state_dict(), "optimizer": self.opt.state_dict(),
            "lr_scheduler": self.sched.state_dict(), "generator": self.gen.get_state(),
            "grad_scaler": self.scaler.state_dict(), "step": self.step, "epoch": epoch,
            "batch_in_epoch": batch_in_epoch, **self.meta, "saved_at": time.time(),
        })

    def train_step(self, windows: np.ndarray, aug: np.random.Generator | None, noise: torch.Tensor | None = None,
                   timesteps: torch.Tensor | None = None) -> float:
        """One optimizer step on the given windows: loss, backward, AdamW, the schedule, the EMA. The noise and
        timesteps come from the run's generator unless given (tests/test_train_parity.py gives the official run's)."""
        with torch.autocast(self.device.type, dtype=self.amp_dtype, enabled=self.amp_dtype is not None):
            loss = self.model(self.data.batch(windows, aug), self.gen, noise, timesteps)
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.opt)
        self.scaler.update()
        self.sched.step()
        self.ema.update(self.policy)
        self.step += 1
        return loss.detach().item()

    def run(self, evaluate: Callable[[DP3Policy, dict[str, Any], int], float] | None = None,
            progress: bool = True) -> dict[str, Any]:
        from tqdm import tqdm

        cfg = self.cfg
        bar = tqdm(total=self.total_steps, initial=self.step, desc="dp3-train", unit="step",
                   disable=not progress or self.rank != 0, dynamic_ncols=True)
        t_start = time.perf_counter()
        losses: list[float] = []
        best = last_eval = None
        self.policy.train()
        for epoch in range(self.epoch0, self.epochs):
            shard = epoch_shard(len(self.data), cfg.seed, epoch, self.rank, self.world)
            for b in range(self.batch0 if epoch == self.epoch0 else 0, self.steps_per_epoch):
                windows = shard[b * cfg.batch_size : (b + 1) * cfg.batch_size]
                augmented = self.data.shift or self.data.rotate
                aug = np.random.default_rng([cfg.seed, epoch, b, self.rank]) if augmented else None
                losses.append(self.train_step(windows, aug))
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == self.total_steps:
                    lr = self.sched.get_last_lr()[0]
                    mean = float(np.mean(losses[-cfg.log_every:]))
                    bar.set_postfix(loss=f"{mean:.4f}", lr=f"{lr:.1e}", epoch=epoch)
                    if self.log:
                        self.log.write({"kind": "train", "step": self.step, "epoch": epoch, "loss": mean, "lr": lr,
                                        "wall_s": round(time.perf_counter() - t_start, 2)})
                if self.step % cfg.checkpoint_every == 0:
                    self.checkpoint(epoch, b + 1)
            done = epoch + 1
            due = done % self.eval_every == 0 or done == self.epochs
            if evaluate is not None and self.rank == 0 and due:
                t0 = time.perf_counter()
                last_eval = evaluate(self.ema.model, self.meta, cfg.eval_episodes)
                best = last_eval if best is None else max(best, last_eval)
                self.log.write({"kind": "eval", "step": self.step, "epoch": epoch, "success_rate": last_eval,
                                "wall_s": round(time.perf_counter() - t_start, 2),
                                "eval_s": round(time.perf_counter() - t0, 1)})
                bar.write(f"epoch {done}/{self.epochs} step {self.step}: success rate {100 * last_eval:.0f} % "
                          f"({cfg.eval_episodes} episodes)")
                self.policy.train()
            if self.log and due:
                self.log.plot()
        self.checkpoint(self.epochs, 0)
        bar.close()
        if self.log:
            self.log.plot()
            self.log.close()
        if self.world > 1:
            dist.barrier()
        return {"steps": self.step, "epochs": self.epochs,
                "final_loss": float(np.mean(losses[-10:])) if losses else None, "success_rate": last_eval,
                "best_success_rate": best, "wall_s": time.perf_counter() - t_start, "checkpoint": str(self.ckpt_path)}


#: What every dataset of one run must share with the first (the layout is checked separately).
SHARED_META = ("control_hz", "action_mode", "crop_box", "home_rotation", "point_cloud_processing")


def _same(a: Any, b: Any) -> bool:
    """Equal metadata values (numbers and arrays of numbers within float tolerance)."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        try:
            return np.shape(a) == np.shape(b) and bool(np.allclose(np.asarray(a, float), np.asarray(b, float)))
        except (TypeError, ValueError):
            return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return bool(np.isclose(a, b))
    return a == b


def _check_compatible(datasets: list[Dataset], layout: dict[str, Any]) -> None:
    """Several datasets train as one only when they were recorded alike: the same layout and cloud processing."""
    first = datasets[0]
    ref = dataset_meta(first)
    for d in datasets[1:]:
        other = dataset_layout(d)
        if other != layout:
            diff = [k for k in layout if layout[k] != other.get(k)]
            raise TrainingError(f"{d.path} has another layout than {first.path} ({', '.join(diff)}: "
                                f"{[other[k] for k in diff]} vs {[layout[k] for k in diff]}); train on datasets of "
                                f"one robot and task")
        m = dataset_meta(d)
        diff = [k for k in SHARED_META if m.get(k) is not None and ref.get(k) is not None and not _same(m[k], ref[k])]
        if diff:
            raise TrainingError(f"{d.path} was recorded differently from {first.path} ({', '.join(diff)} differ): "
                                f"a policy must see at deployment what every dataset showed it; re-record, or "
                                f"rewrite the clouds with dp3-dataset reprocess")


def train(
    dataset_path: str | list[str],
    run_dir: str | os.PathLike,
    policy_config: dict[str, Any] | None = None,
    cfg: TrainConfig | None = None,
    resume: bool = False,
    evaluate: Callable[[DP3Policy, dict[str, Any], int], float] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train on a dataset; returns a summary. ``evaluate(policy, checkpoint_meta, episodes)`` gives a success rate."""
    return Trainer(dataset_path, run_dir, policy_config, cfg or TrainConfig(), resume).run(evaluate, progress)
