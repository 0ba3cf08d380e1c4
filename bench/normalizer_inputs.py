"""How far outside [-1, 1] a checkpoint's state normalizer puts the states of recorded rollouts, against the demos.

Usage: python bench/normalizer_inputs.py CHECKPOINT DEMOS.zarr ROLLOUTS.zarr
CHECKPOINT is a dp3-toolkit checkpoint or an official DP3 EMA state dict (bench/official_dp3.py writes
ema_state_dict.pt); ROLLOUTS.zarr comes from `dp3-eval --record`. Prints, per state channel, the normalizer scale and
the largest |normalized| value in the demos and in the rollouts, and per rollout the first frame with a channel
beyond ±1.5. A channel that barely moves in the demos gets a huge scale (bench/RESULTS.md, the normalizer floor).
"""
from __future__ import annotations

import sys

import numpy as np
import torch

from dp3_toolkit.dataset.store import open_dataset


def state_affine(path: str) -> tuple[np.ndarray, np.ndarray]:
    sd = torch.load(path, map_location="cpu", weights_only=False)
    if "format" in sd:  # a dp3-toolkit checkpoint: the EMA weights are what dp3-eval runs
        sd = sd["ema"]["model"]
    return (sd["normalizer.params_dict.agent_pos.scale"].numpy(),
            sd["normalizer.params_dict.agent_pos.offset"].numpy())


def main() -> None:
    ckpt, demos, rollouts = sys.argv[1:4]
    scale, offset = state_affine(ckpt)
    ds = open_dataset(demos)
    names = ds.attrs.get("state_names") or [f"s{i}" for i in range(len(scale))]
    norm = {}
    for label, path in (("demos", demos), ("rollouts", rollouts)):
        d = open_dataset(path)
        norm[label] = (d.load(["state"])["state"] * scale + offset, d.episode_ends)
    print(f"{'channel':>10} {'scale':>10} {'max|x| demos':>13} {'max|x| rollouts':>16}")
    for i, name in enumerate(names):
        print(f"{name:>10} {scale[i]:10.1f} {np.abs(norm['demos'][0][:, i]).max():13.1f} "
              f"{np.abs(norm['rollouts'][0][:, i]).max():16.1f}")
    x, ends = norm["rollouts"]
    firsts = []
    for a, b in zip(np.r_[0, ends[:-1]], ends):
        beyond = (np.abs(x[a:b]) > 1.5).any(1)
        firsts.append(int(np.argmax(beyond)) if beyond.any() else None)
    print("first frame beyond ±1.5, per rollout:", firsts)


if __name__ == "__main__":
    main()
