"""`Normalizer`: DP3's per-channel min/max ("limits") normalization to [−1, 1], fitted on a dataset.

For each key, over all frames (and points): ``scale = 2 / (max − min)``, ``offset = −1 − scale · min``; channels with
a range below 1e-4 get ``scale = 1`` and map to 0. Normalize is ``x · scale + offset``, unnormalize its inverse; no
clipping. The state-dict layout (``params_dict.<key>.scale|offset|input_stats.{min,max,mean,std}``) is the official
one, so normalizers in official checkpoints load as they are.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

RANGE_EPS = 1e-4


def _param(x: np.ndarray | torch.Tensor) -> nn.Parameter:
    return nn.Parameter(torch.as_tensor(np.asarray(x, dtype=np.float32)), requires_grad=False)


class Normalizer(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.params_dict = nn.ModuleDict()

    def fit(self, data: Mapping[str, np.ndarray], min_range: Mapping[str, float] | None = None) -> Normalizer:
        """Fit every key on (…, D) arrays; statistics pool all leading dimensions.

        ``min_range`` (per key) widens any channel whose range is below it, symmetrically about its centre. The
        official code has no such floor; without one, a state channel that barely moves in the demonstrations
        (e.g. a tool that stays level) gets a huge scale, and the small deviations of closed-loop execution
        become huge normalized inputs.
        """
        for key, value in data.items():
            x = np.asarray(value, dtype=np.float64).reshape(-1, np.asarray(value).shape[-1])
            lo, hi = x.min(0), x.max(0)
            floor = (min_range or {}).get(key, 0.0)
            if floor > 0:
                mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, floor / 2)
                lo, hi = mid - half, mid + half
            rng = hi - lo
            small = rng < RANGE_EPS
            rng = np.where(small, 2.0, rng)
            scale = 2.0 / rng
            offset = np.where(small, -lo, -1.0 - scale * lo)
            self._set(key, scale, offset, lo, hi, x.mean(0), x.std(0))
        return self

    def _set(self, key, scale, offset, lo, hi, mean, std) -> None:
        self.params_dict[key] = nn.ParameterDict({
            "scale": _param(scale),
            "offset": _param(offset),
            "input_stats": nn.ParameterDict({"min": _param(lo), "max": _param(hi), "mean": _param(mean),
                                             "std": _param(std)}),
        })

    def keys(self) -> list[str]:
        return list(self.params_dict.keys())

    def empty_like(self, shapes: Mapping[str, int]) -> Normalizer:
        """Placeholders with the right shapes, to be filled by ``load_state_dict``."""
        for key, d in shapes.items():
            z = np.zeros(d)
            self._set(key, np.ones(d), z, z, z, z, z)
        return self

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        p = self.params_dict[key]
        return x * p["scale"] + p["offset"]

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        p = self.params_dict[key]
        return (x - p["offset"]) / p["scale"]
