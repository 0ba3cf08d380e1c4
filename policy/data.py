"""`TrainingData`: a dataset's arrays in memory and DP3's training windows over them, gathered as batches.

Windows are `dataset.windows.window_index` rows (DP3's `SequenceSampler`: H frames, To − 1 frames of edge padding
before each episode and Ta − 1 after) and a batch reads exactly `dataset.windows.window_frames` of them, so the
tested window code is the training code. Only the To observation frames the encoder uses are gathered.

Translation augmentation (``shift`` metres): each window's scene moves by one random x/y offset — its real points
(not the zero rows that pad clouds to N points, which deployment never moves either), its end-effector state and
its absolute end-effector actions alike.
"""

from __future__ import annotations

import numpy as np
import torch

from dp3_toolkit.dataset.store import Dataset
from dp3_toolkit.dataset.windows import window_frames, window_index
from dp3_toolkit.policy.checkpoint import fingerprint
from dp3_toolkit.policy.dp3 import PolicyConfig
from dp3_toolkit.policy.errors import TrainingError


class TrainingData:
    """Point clouds (xyz), ``agent_pos`` (from data/state) and actions in memory — on the training device."""

    def __init__(self, ds: Dataset, cfg: PolicyConfig, device: torch.device, shift: float = 0.0) -> None:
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
        self.arrays = {"point_cloud": np.ascontiguousarray(arrays["point_cloud"][..., :3], dtype=np.float32),
                       "agent_pos": arrays["state"].astype(np.float32),
                       "action": arrays["action"].astype(np.float32)}
        self.fingerprint = fingerprint(ds.episode_ends, self.arrays)
        self.index = window_index(ds.episode_ends, cfg.horizon, cfg.n_obs_steps - 1, cfg.n_action_steps - 1)
        self.horizon, self.n_obs = cfg.horizon, cfg.n_obs_steps
        self.device = device
        self.tensors = {k: torch.from_numpy(v).to(device) for k, v in self.arrays.items()}
        self.shift = float(shift)
        self.shift_channels = shift_channels(ds) if self.shift > 0 else {}

    def __len__(self) -> int:
        return len(self.index)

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

    def frames(self, windows: np.ndarray) -> np.ndarray:
        """(B, H) frame indices of the given window numbers."""
        return window_frames(self.index[np.asarray(windows)], self.horizon)

    def batch(self, windows: np.ndarray, rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """Windows as tensors: ``point_cloud`` (B, To, N, 3), ``agent_pos`` (B, To, Ds), ``action`` (B, H, Da).
        With ``shift`` set and an ``rng``, each window is translated (see the module docstring)."""
        idx = torch.from_numpy(self.frames(windows)).to(self.device)
        obs_idx = idx[:, : self.n_obs]
        out = {"point_cloud": self.tensors["point_cloud"][obs_idx], "agent_pos": self.tensors["agent_pos"][obs_idx],
               "action": self.tensors["action"][idx]}
        if self.shift and rng is not None:
            n = len(idx)
            d = torch.from_numpy(rng.uniform(-self.shift, self.shift, (n, 2)).astype(np.float32)).to(self.device)
            for key, ch in self.shift_channels.items():  # gathered tensors are fresh copies: shift in place
                x = out[key]
                offset = d.view(n, *([1] * (x.dim() - 2)), 2)
                if key == "point_cloud":  # padding rows stay at the origin, as at deployment
                    offset = offset * x.ne(0).any(-1, keepdim=True)
                x[..., ch] += offset
        return out


def shift_channels(ds: Dataset) -> dict[str, list[int]]:
    """Which channels hold world x/y, per key, for translation augmentation (refused when the layout has none)."""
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
