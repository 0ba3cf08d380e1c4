"""`RunLog`: a run folder's metrics (``metrics.jsonl``, ``metrics.csv``), optional TensorBoard / Weights & Biases
mirrors, and the ``loss.png`` / ``success.png`` plots."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any


class RunLog:
    """metrics.jsonl + metrics.csv, optional TensorBoard / Weights & Biases, and PNG plots."""

    def __init__(self, run_dir: Path, cfg: Any, resume: bool) -> None:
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
